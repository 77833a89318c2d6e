//! Which instruction set the engine's own loops run on, chosen at run time.
//!
//! The release build targets baseline x86-64 (SSE2), so loops the compiler vectorises on its
//! own would use 4-lane SSE and no fused multiply-add on every CPU. The engine's hot loops of
//! its own (the Winograd input and output transforms, a quarter to a third of a VGG forward)
//! are therefore compiled three times, and [`Kernels::detect`] picks the best the CPU reports:
//!
//! | kernels | needs | Winograd transforms |
//! |---|---|---|
//! | [`Kernels::Avx512`] | AVX-512 F + VL, AVX2, FMA | 16 channels a vector where the channels come in 16s, else 8; FMA |
//! | [`Kernels::Avx2Fma`] | AVX2, FMA | 8 channels a vector; FMA |
//! | [`Kernels::Portable`] | nothing | plain Rust (SSE2 on x86-64) |
//!
//! The GEMMs are faer's, which makes the same kind of choice itself (faer 0.24: AVX-512
//! micro-kernels where `avx512f` is detected, else AVX2+FMA ones, else portable ones);
//! [`Kernels::faer_gemm`] reports it. Every choice computes the same convolution up to
//! rounding (FMA rounds once where mul + add rounds twice); the tests run each choice the CPU
//! supports against the textbook sum.

use std::fmt;

/// The instruction set of the engine's own loops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Kernels {
    /// Plain Rust, vectorised by the compiler for the build's baseline.
    #[default]
    Portable,
    /// AVX2 with fused multiply-add (x86-64-v3).
    Avx2Fma,
    /// AVX-512 F and VL with AVX2 and fused multiply-add (x86-64-v4).
    Avx512,
}

impl Kernels {
    /// Every choice, from the most portable.
    pub const ALL: [Kernels; 3] = [Kernels::Portable, Kernels::Avx2Fma, Kernels::Avx512];

    /// The best choice this CPU supports.
    pub fn detect() -> Self {
        Self::ALL
            .into_iter()
            .rev()
            .find(|k| k.is_supported())
            .unwrap_or(Kernels::Portable)
    }

    /// Whether this CPU runs these kernels.
    pub fn is_supported(self) -> bool {
        match self {
            Kernels::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx512 => {
                Kernels::Avx2Fma.is_supported()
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
            Kernels::Portable => "portable",
            Kernels::Avx2Fma => "avx2-fma",
            Kernels::Avx512 => "avx512",
        }
    }

    /// Parses [`Kernels::name`].
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The micro-kernels faer's f32 GEMM runs on this CPU (its own run-time choice, which
    /// the engine's GEMMs inherit): `avx512`, `avx2-fma` or `portable`.
    pub fn faer_gemm() -> &'static str {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return "avx512";
            }
            if Kernels::Avx2Fma.is_supported() {
                return "avx2-fma";
            }
        }
        "portable"
    }
}

impl fmt::Display for Kernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detection_picks_a_supported_choice_and_names_round_trip() {
        let best = Kernels::detect();
        assert!(best.is_supported());
        assert!(Kernels::Portable.is_supported());
        // Nothing supported ranks above the detected choice.
        let rank = |k: Kernels| Kernels::ALL.iter().position(|&a| a == k);
        assert!(Kernels::supported().iter().all(|&k| rank(k) <= rank(best)));
        for k in Kernels::ALL {
            assert_eq!(Kernels::parse(k.name()), Some(k));
        }
        assert_eq!(Kernels::parse("sse9"), None);
    }
}
