//! The CPU a figure was measured on: its model and the vector extensions it reports.
//!
//! Speed figures from different CPUs are not comparable (the same build ran twice as long on
//! one Intel Xeon as on an AMD EPYC), so every benchmark command prints [`CpuInfo::line`]
//! beside its figures and records [`CpuInfo`] in its machine-readable output.
//!
//! It also holds pvmap's one policy on vector instructions:
//!
//! - **Detection once, proof by token.** [`isa`] detects the instruction sets once per process.
//!   Hand-written kernels take a token ([`Avx2`], or any [`Simd`]): a zero-sized value that only
//!   detection makes ([`Avx2::detect`]), so a safe function that holds one may run AVX2 code,
//!   and no safe function can reach an instruction the CPU lacks. Code generic over `S: Simd`
//!   is compiled once per token type (`Portable` and `Avx2`), each copy specialised as a
//!   `const` flag would be.
//! - **Loops the compiler vectorises** go through [`multiversion!`](crate::multiversion), which
//!   dispatches on [`isa`] the same way.
//! - **Fused multiply-add.** Rust never contracts `a · b + c`. The semantic map's arithmetic
//!   (observation, fusion, the colour-to-depth registration) never uses FMA on any path, so maps
//!   are bit-identical across CPUs (tested in `pvmap-map`). The inference engines' float GEMMs
//!   (faer) and `multiversion!` loops may use FMA where the CPU has it: their results agree
//!   across CPUs to rounding, not to the bit; the engine's integer arithmetic
//!   (`pvmap-onnx`'s int8 path) is exact and identical on every path.
//! - [`clear_upper_vector_state`]: code that calls hand-written AVX kernels runs it
//!   afterwards (see there).
//!
//! ```
//! let cpu = pvmap_core::cpu::CpuInfo::detect();
//! assert!(cpu.logical_cpus >= 1);
//! println!("{}", cpu.line());
//! ```

use serde::Serialize;

/// The extensions looked for, in the order they are listed (x86-64; other architectures
/// list none).
#[cfg(target_arch = "x86_64")]
const X86_EXTENSIONS: [&str; 13] = [
    "sse4.2",
    "avx",
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512bw",
    "avx512cd",
    "avx512dq",
    "avx512vl",
    "avx512vnni",
    "avx512bf16",
    "avx512fp16",
];

/// A description of the CPU this process runs on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct CpuInfo {
    /// The model name the operating system reports (`/proc/cpuinfo`'s `model name` on
    /// Linux), `"unknown"` where none is found.
    pub model: String,
    /// The vendor's family and model numbers (`"6/167"`), where the operating system gives
    /// them: under a hypervisor the model name is often generic ("Intel Xeon Processor").
    pub family_model: Option<String>,
    /// The architecture (`x86_64`, `aarch64`, …).
    pub arch: &'static str,
    /// The vector extensions detected at run time, of those pvmap's kernels use or that
    /// distinguish CPU generations.
    pub extensions: Vec<&'static str>,
    /// Logical CPUs available to this process.
    pub logical_cpus: usize,
}

impl CpuInfo {
    /// Detects the CPU (reads `/proc/cpuinfo` where it exists; never fails).
    pub fn detect() -> Self {
        let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let (model, family_model) = parse_cpuinfo(&text);
        Self {
            model: model.unwrap_or_else(|| "unknown".to_owned()),
            family_model,
            arch: std::env::consts::ARCH,
            extensions: detected_extensions(),
            logical_cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }

    /// One line: `cpu: MODEL (family/model F/M), N logical CPUs, x86_64 with avx2 fma …`.
    pub fn line(&self) -> String {
        let fm = self
            .family_model
            .as_deref()
            .map(|f| format!(" (family/model {f})"))
            .unwrap_or_default();
        let ext = if self.extensions.is_empty() {
            "no vector extensions detected".to_owned()
        } else {
            self.extensions.join(" ")
        };
        format!(
            "cpu: {}{fm}, {} logical CPUs, {} with {ext}",
            self.model, self.logical_cpus, self.arch
        )
    }
}

/// Marks the upper halves of this thread's vector registers clean (`vzeroupper`) where the
/// CPU has AVX; nothing elsewhere.
///
/// Code that leaves them dirty (AVX or AVX-512 instructions without a `vzeroupper` before
/// returning) slows every later legacy-SSE instruction on that thread on Intel CPUs, until
/// something clears them: each such instruction then carries a false dependency and a
/// merge. pvmap's release build targets baseline x86-64, so all of its plain Rust code is
/// legacy SSE. faer's x86 GEMM micro-kernels (the `private-gemm-x86` crate, 0.1, generated
/// assembly) return dirty: after the engine's GEMMs, the segmenter's softmax over
/// 224×288×38 scores took 230–265 ms on an Intel Xeon, and a `segment` call 295 ms; with the
/// state cleared the call takes 56–65 ms (AMD's CPUs pay nothing). pvmap therefore
/// calls this after faer's GEMMs and factorisations; [`clear_upper_vector_state_everywhere`]
/// does it on every thread of rayon's pool too, for calls that ran in parallel.
#[allow(unsafe_code)]
pub fn clear_upper_vector_state() {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: `vzeroupper` needs AVX, which the CPU reports; it changes no value a
        // compiled Rust function relies on (the ABI keeps no live vector values in the
        // upper halves across this call).
        unsafe { std::arch::x86_64::_mm256_zeroupper() };
    }
}

/// [`clear_upper_vector_state`] on this thread and on every thread of rayon's current pool
/// (for code that ran there, such as a parallel GEMM).
pub fn clear_upper_vector_state_everywhere() {
    clear_upper_vector_state();
    rayon::broadcast(|_| clear_upper_vector_state());
}

/// The first `model name`, and `cpu family`/`model`, of a `/proc/cpuinfo` text.
fn parse_cpuinfo(text: &str) -> (Option<String>, Option<String>) {
    let field = |key: &str| {
        text.lines().find_map(|line| {
            let (k, v) = line.split_once(':')?;
            (k.trim() == key).then(|| v.trim().to_owned())
        })
    };
    let model = field("model name").filter(|m| !m.is_empty());
    let family_model = match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => Some(format!("{f}/{m}")),
        _ => None,
    };
    (model, family_model)
}

#[cfg(target_arch = "x86_64")]
fn detected_extensions() -> Vec<&'static str> {
    use std::arch::is_x86_feature_detected as has;
    let flags = [
        has!("sse4.2"),
        has!("avx"),
        has!("avx2"),
        has!("fma"),
        has!("f16c"),
        has!("avx512f"),
        has!("avx512bw"),
        has!("avx512cd"),
        has!("avx512dq"),
        has!("avx512vl"),
        has!("avx512vnni"),
        has!("avx512bf16"),
        has!("avx512fp16"),
    ];
    X86_EXTENSIONS
        .iter()
        .zip(flags)
        .filter_map(|(&name, on)| on.then_some(name))
        .collect()
}

#[cfg(not(target_arch = "x86_64"))]
fn detected_extensions() -> Vec<&'static str> {
    Vec::new()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpuinfo_fields_are_read_from_the_first_processor() {
        // Expect: the first processor's model name and family/model; absent fields give None.
        let text = "processor\t: 0\nvendor_id\t: GenuineIntel\ncpu family\t: 6\nmodel\t\t: 167\n\
                    model name\t: Intel(R) Xeon(R) Processor\nflags\t\t: fpu avx2\n\n\
                    processor\t: 1\nmodel name\t: Other\n";
        let (model, fm) = parse_cpuinfo(text);
        assert_eq!(model.as_deref(), Some("Intel(R) Xeon(R) Processor"));
        assert_eq!(fm.as_deref(), Some("6/167"));
        assert_eq!(parse_cpuinfo("flags: sse2\n"), (None, None));
    }

    #[test]
    fn the_line_names_model_and_extensions() {
        // Expect: the line carries the model, the CPU count and every detected extension.
        let cpu = CpuInfo {
            model: "Test CPU".into(),
            family_model: Some("23/1".into()),
            arch: "x86_64",
            extensions: vec!["avx2", "fma"],
            logical_cpus: 2,
        };
        assert_eq!(
            cpu.line(),
            "cpu: Test CPU (family/model 23/1), 2 logical CPUs, x86_64 with avx2 fma"
        );
        let here = CpuInfo::detect();
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            here.extensions.contains(&"avx2"),
            is_x86_feature_detected!("avx2")
        );
        assert!(here.line().contains(&here.model));
    }
}

/// This machine's memory in bytes (Linux's `MemTotal`), or `None` where it cannot be read; what
/// memory budgets default to a share of.
pub fn total_memory_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// A vector instruction set as a value: the proof that this CPU has it (see the module doc).
/// Kernels generic over `S: Simd` take the token and ask it for the instructions it proves.
pub trait Simd: Copy + Send + Sync + std::fmt::Debug + 'static {
    /// The AVX2 token this one includes, or `None` (on [`Portable`]); a constant for each
    /// type, so generic code keeps one path per type.
    fn avx2(self) -> Option<Avx2>;
}

/// No vector instructions beyond the build's baseline: every CPU has it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Portable;

impl Simd for Portable {
    #[inline(always)]
    fn avx2(self) -> Option<Avx2> {
        None
    }
}

/// Proof that this CPU runs AVX2: only [`Avx2::detect`] makes one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx2 {
    _detected: (),
}

impl Avx2 {
    /// The token, where this CPU has AVX2 (detected once per process).
    pub fn detect() -> Option<Self> {
        static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        let has = *AVX2.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                std::arch::is_x86_feature_detected!("avx2")
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                false
            }
        });
        has.then_some(Self { _detected: () })
    }
}

impl Simd for Avx2 {
    #[inline(always)]
    fn avx2(self) -> Option<Avx2> {
        Some(self)
    }
}

/// Proof that this CPU runs AVX-512 F and BW with VNNI (`vpdpwssd`, the fused 16-bit dot
/// product the int8 engine's GEMM uses), and AVX2: only [`Avx512Vnni::detect`] makes one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx512Vnni {
    _detected: (),
}

impl Avx512Vnni {
    /// The token, where this CPU has AVX-512 F, BW, VNNI and AVX2 (detected once per process).
    pub fn detect() -> Option<Self> {
        static VNNI: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        let has = *VNNI.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                Avx2::detect().is_some()
                    && std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vnni")
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                false
            }
        });
        has.then_some(Self { _detected: () })
    }
}

impl Simd for Avx512Vnni {
    #[inline(always)]
    fn avx2(self) -> Option<Avx2> {
        // Detection required AVX2 too.
        Some(Avx2 { _detected: () })
    }
}

/// An instruction set the hand-tuned loops of pvmap's engines are compiled for: the one
/// [`isa`] detects runs, and tests and benchmarks may ask for any the CPU supports (the
/// release build targets baseline x86-64, whose SSE2 the compiler would otherwise be limited
/// to).
///
/// | choice | needs |
/// |---|---|
/// | [`Isa::Portable`] | nothing: plain Rust (SSE2 on x86-64) |
/// | [`Isa::Avx2Fma`] | AVX2 and FMA (x86-64-v3) |
/// | [`Isa::Avx512`] | AVX-512 F and VL, with AVX2 and FMA (x86-64-v4) |
///
/// ```
/// use pvmap_core::cpu::{isa, Isa};
/// assert!(isa().is_supported());
/// assert_eq!(Isa::parse(Isa::Avx2Fma.name()), Some(Isa::Avx2Fma));
/// assert!(Isa::supported().contains(&Isa::Portable));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Isa {
    /// Plain Rust (SSE2 on x86-64).
    #[default]
    Portable,
    /// AVX2 with fused multiply-add.
    Avx2Fma,
    /// AVX-512 F + VL, with AVX2 and FMA.
    Avx512,
}

impl Isa {
    /// Every choice, from the most portable.
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2Fma, Isa::Avx512];

    /// The best choice this CPU supports (what [`isa`] returns).
    pub fn detect() -> Self {
        isa()
    }

    /// Whether this CPU runs code compiled for this choice.
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                Isa::Avx2Fma.is_supported()
                    && std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The choices this CPU supports, from the most portable.
    pub fn supported() -> Vec<Self> {
        Self::ALL.into_iter().filter(|k| k.is_supported()).collect()
    }

    /// A short name: `portable`, `avx2-fma`, `avx512`.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2Fma => "avx2-fma",
            Isa::Avx512 => "avx512",
        }
    }

    /// Parses [`Isa::name`].
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The micro-kernels faer's f32 GEMM runs on this CPU (its own run-time choice, which
    /// every GEMM of the engines inherits): `avx512`, `avx2-fma` or `portable`.
    pub fn faer_gemm() -> &'static str {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return "avx512";
            }
            if Isa::Avx2Fma.is_supported() {
                return "avx2-fma";
            }
        }
        "portable"
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The best [`Isa`] this CPU reports, detected once.
pub fn isa() -> Isa {
    static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| {
        Isa::ALL
            .into_iter()
            .rev()
            .find(|k| k.is_supported())
            .unwrap_or(Isa::Portable)
    })
}

/// Compiles a function body three times (AVX-512, AVX2 + FMA, portable) and runs the copy the
/// CPU supports ([`cpu::isa`](crate::cpu::isa)), for hot loops the compiler vectorises on its
/// own (pvmap's release build targets baseline x86-64). The body is plain Rust the compiler vectorises; only the instruction set
/// differs, so every copy computes the same values up to FMA rounding.
#[macro_export]
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $crate::multiversion! { $(#[$meta])* $vis fn $name($($arg: $ty),*) -> () $body }
    };
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        $(#[$meta])*
        #[allow(unsafe_code)]
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[inline(always)]
            fn portable($($arg: $ty),*) -> $ret $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
            fn avx512($($arg: $ty),*) -> $ret { portable($($arg),*) }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn avx2($($arg: $ty),*) -> $ret { portable($($arg),*) }
            match $crate::cpu::isa() {
                // SAFETY: `isa()` returns these only where `is_x86_feature_detected!` reported
                // every feature the copy is compiled with.
                #[cfg(target_arch = "x86_64")]
                $crate::cpu::Isa::Avx512 => unsafe { avx512($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                $crate::cpu::Isa::Avx2Fma => unsafe { avx2($($arg),*) },
                _ => portable($($arg),*),
            }
        }
    };
}
