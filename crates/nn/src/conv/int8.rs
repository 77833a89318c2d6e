//! Integer arithmetic for dense convolutions whose weights are int8 (`DequantizeLinear` of an
//! int8 tensor with zero point 0, as TFLite's dynamic-range models and most ONNX
//! weight-only quantisations are).
//!
//! As TFLite's hybrid kernels do, the weights stay integers and the activations are quantised
//! on the fly: each GEMM row (an output pixel's input values) gets its own symmetric scale,
//! `scale_r = max|a_r| / qmax`, and codes `round(a / scale_r)`. The products are summed
//! exactly in `i32`, then `out = Σ · scale_r · scale_c + bias`. Where TFLite quantises the
//! activations to 8 bits, this keeps the widest codes the `i32` sums cannot overflow
//! (`qmax = min(32767, ⌊(2³¹ − 1) / (128 · depth)⌋)`, 15 bits at 960 inputs, 13 at 2 880), since
//! the arithmetic costs the same: AVX2 has no 8-bit product that cannot saturate
//! (`vpmaddubsw` sums pairs of u8 · i8 into a saturating i16), so both operands are widened to
//! 16 bits for `vpmaddwd`, two products summed into each `i32` lane. The error against the float
//! path is then that of the activation rounding alone, `≤ scale_r / 2 · Σ_k |w_kc| · scale_c`
//! (tested), about 2⁻¹⁵ of the float path's values.
//!
//! Results do not depend on the instruction set: the sums are exact integers and the final
//! multiplications run in the same order (no fused multiply-add) on the AVX2 and portable paths,
//! which are compared bit for bit in the tests.

use pvmap_core::cpu::{Avx2, Avx512Vnni};
use rayon::prelude::*;

use crate::conv::dense::{epilogue, im2col, BLOCK_PIXELS};
use crate::workspace::fit;
use crate::{Activation, Window};

/// Columns per packed weight panel: two AVX2 vectors of eight `i32` sums.
const PANEL: usize = 16;
/// GEMM rows per register tile of the AVX2 path (two vectors of sums a row).
const TILE_ROWS: usize = 6;
/// GEMM rows per register tile of the AVX-512 VNNI path (one vector of sums a row: twelve
/// accumulators, the panel's weights and the broadcast codes in 14 of 32 registers).
const VNNI_TILE_ROWS: usize = 12;
/// Whether a dense convolution of weight matrix `depth × cout` (`depth = kh · kw · cin`) runs
/// in integer arithmetic: below a depth or a width the per-row quantisation, the tile set-up and
/// the panel's padding cost more than the integer products save. Measured per layer on the
/// ADE20K model at 513×513: on AVX2 (AMD Zen 3) depth 16–64 or 24–32 outputs were up to 1.7×
/// slower in integers, depth ≥ 96 with ≥ 48 outputs 1.1–1.5× faster; on AVX-512 VNNI (Zen 5)
/// depth 16–64 with wide outputs 1.9–2.5× slower, depth ≥ 384 0.66–0.98× the float time, and
/// moving the bounds to depth ≥ 128 with any width changed the whole forward by less than the
/// noise (81–90 ms either way), so one rule serves both.
pub fn pays(depth: usize, cout: usize) -> bool {
    depth >= MIN_DEPTH && cout >= MIN_COLUMNS
}

/// The shallowest weight matrix that runs in integers ([`pays`]).
pub const MIN_DEPTH: usize = 96;
/// The narrowest (output channels) that runs in integers ([`pays`]).
pub const MIN_COLUMNS: usize = 48;
/// GEMM rows per cache tile: a tile's codes (rows × depth × 2 bytes) stay in L2 while every
/// panel of weights passes over them.
const CACHE_ROWS: usize = 96;

/// A dense convolution's int8 weights, packed for the integer GEMM.
#[derive(Debug, Clone)]
pub struct QuantisedDense {
    /// Rows of the weight matrix: `kh · kw · cin`.
    depth: usize,
    /// Output channels.
    cout: usize,
    /// Per panel of 16 columns, per pair of rows `(2p, 2p + 1)`: the 16 columns' two weights
    /// interleaved (`[w(2p, c), w(2p + 1, c)]`), widened to `i16`; padded with zeros.
    packed: Vec<i16>,
    /// Each output channel's weight scale.
    scale: Vec<f32>,
    /// The largest activation code (see the module doc).
    qmax: f32,
}

impl QuantisedDense {
    /// `matrix` is `depth × cout` row-major int8 codes; `scale` one per column, or one for all.
    pub fn new(depth: usize, cout: usize, matrix: &[i8], scale: &[f32]) -> Option<Self> {
        if depth == 0 || cout == 0 || matrix.len() != depth * cout {
            return None;
        }
        let scale: Vec<f32> = match scale.len() {
            1 => vec![scale[0]; cout],
            n if n == cout => scale.to_vec(),
            _ => return None,
        };
        let pairs = depth.div_ceil(2);
        let panels = cout.div_ceil(PANEL);
        let mut packed = vec![0i16; panels * pairs * 2 * PANEL];
        for (k, row) in matrix.chunks_exact(cout).enumerate() {
            let (p, half) = (k / 2, k % 2);
            for (c, &w) in row.iter().enumerate() {
                let (panel, j) = (c / PANEL, c % PANEL);
                packed[((panel * pairs + p) * PANEL + j) * 2 + half] = i16::from(w);
            }
        }
        let qmax = (i32::MAX as f64 / (128.0 * (2 * pairs) as f64))
            .floor()
            .min(32767.0) as f32;
        Some(Self {
            depth,
            cout,
            packed,
            scale,
            qmax,
        })
    }

    /// Folds a per-output-channel factor (a batch norm after the convolution) into the scales.
    pub fn scale_columns(&mut self, factor: impl Fn(usize) -> f64) {
        for (c, s) in self.scale.iter_mut().enumerate() {
            *s = (f64::from(*s) * factor(c)) as f32;
        }
    }

    /// `f32`-sized values it holds (for memory budgets).
    pub fn values(&self) -> usize {
        self.packed.len() / 2 + self.scale.len()
    }

    fn pairs(&self) -> usize {
        self.depth.div_ceil(2)
    }
}

/// Quantises rows of `depth` values into codes (`2 · pairs` a row, zero-padded) and returns
/// each row's scale: `max|a| / qmax`, 0 for a row of zeros, NaN for a row with a non-finite value
/// (so its outputs are NaN, as the float path's would be, and the softmax reports them).
// Unsafe: calls the AVX2 copy only where an `Avx2` token proves the CPU has it.
#[allow(unsafe_code)]
fn quantise_rows(
    lhs: &[f32],
    depth: usize,
    pairs: usize,
    qmax: f32,
    codes: &mut [i16],
) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if Avx2::detect().is_some() {
        // SAFETY: an `Avx2` token exists only where detection found AVX2.
        return unsafe { quantise_rows_avx2(lhs, depth, pairs, qmax, codes) };
    }
    quantise_rows_portable(lhs, depth, pairs, qmax, codes)
}

/// One row's scale from its largest magnitude and whether every value was finite.
fn row_scale(m: f32, finite: bool, qmax: f32) -> f32 {
    if !finite {
        f32::NAN
    } else if m == 0.0 {
        0.0
    } else {
        m / qmax
    }
}

fn quantise_rows_portable(
    lhs: &[f32],
    depth: usize,
    pairs: usize,
    qmax: f32,
    codes: &mut [i16],
) -> Vec<f32> {
    lhs.chunks_exact(depth)
        .zip(codes.chunks_exact_mut(2 * pairs))
        .map(|(row, code)| {
            let finite = row.iter().all(|v| v.is_finite());
            let m = row.iter().fold(0.0f32, |m, &v| m.max(v.abs()));
            let scale = row_scale(m, finite, qmax);
            if scale == 0.0 || scale.is_nan() {
                code.fill(0);
                return scale;
            }
            let inv = qmax / m;
            for (q, &v) in code.iter_mut().zip(row) {
                *q = (v * inv).round_ties_even() as i16;
            }
            code[depth..].fill(0);
            scale
        })
        .collect()
}

/// [`quantise_rows_portable`] eight values at a time: the same maximum (exact), the same
/// products and round-to-nearest-even conversion, so the same codes.
// Unsafe: AVX2 intrinsics on loads and stores within each row's slice.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(unsafe_code)]
unsafe fn quantise_rows_avx2(
    lhs: &[f32],
    depth: usize,
    pairs: usize,
    qmax: f32,
    codes: &mut [i16],
) -> Vec<f32> {
    use std::arch::x86_64::*;
    let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
    let inf = _mm256_set1_ps(f32::INFINITY);
    let vectors = depth / 8;
    lhs.chunks_exact(depth)
        .zip(codes.chunks_exact_mut(2 * pairs))
        .map(|(row, code)| {
            let mut mv = _mm256_setzero_ps();
            // Lanes that held a NaN or an infinity (|v| ≥ ∞ or unordered).
            let mut bad = _mm256_setzero_ps();
            for i in 0..vectors {
                // SAFETY: `i · 8 + 8 ≤ depth`, within the row.
                let v = _mm256_and_ps(_mm256_loadu_ps(row.as_ptr().add(8 * i)), abs_mask);
                bad = _mm256_or_ps(bad, _mm256_cmp_ps::<_CMP_NLT_UQ>(v, inf));
                mv = _mm256_max_ps(mv, v);
            }
            let mut lanes = [0.0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), mv);
            let mut m = lanes.iter().fold(0.0f32, |m, &v| m.max(v));
            let mut finite = _mm256_movemask_ps(bad) == 0;
            for &v in &row[8 * vectors..] {
                finite &= v.is_finite();
                m = m.max(v.abs());
            }
            let scale = row_scale(m, finite, qmax);
            if scale == 0.0 || scale.is_nan() {
                code.fill(0);
                return scale;
            }
            let inv = qmax / m;
            let iv = _mm256_set1_ps(inv);
            let sixteens = depth / 16;
            for i in 0..sixteens {
                // SAFETY: 16 values from `16 i`, within the row and the codes.
                let a = _mm256_cvtps_epi32(_mm256_mul_ps(
                    _mm256_loadu_ps(row.as_ptr().add(16 * i)),
                    iv,
                ));
                let b = _mm256_cvtps_epi32(_mm256_mul_ps(
                    _mm256_loadu_ps(row.as_ptr().add(16 * i + 8)),
                    iv,
                ));
                // `packs` interleaves 128-bit halves; the permute puts them back in order.
                let packed = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(a, b));
                _mm256_storeu_si256(code.as_mut_ptr().add(16 * i).cast(), packed);
            }
            for (q, &v) in code[16 * sixteens..depth]
                .iter_mut()
                .zip(&row[16 * sixteens..])
            {
                *q = (v * inv).round_ties_even() as i16;
            }
            code[depth..].fill(0);
            scale
        })
        .collect()
}

/// `out[r][c] = (Σ_k code[r][k] · w[k][c]) · (row_scale[r] · scale[c])` for the rows of a block:
/// on AVX-512 VNNI where the CPU has it, else AVX2, else the portable loop (the same sums and
/// products on each, bit for bit).
// Unsafe: calls the vector tiles only where a token proves the CPU has their instructions.
#[allow(unsafe_code)]
fn gemm(q: &QuantisedDense, codes: &[i16], row_scale: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if Avx512Vnni::detect().is_some() {
        // SAFETY: an `Avx512Vnni` token exists only where detection found AVX-512 F, BW, VNNI.
        unsafe { gemm_vnni(q, codes, row_scale, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if Avx2::detect().is_some() {
        // SAFETY: an `Avx2` token exists only where detection found AVX2.
        unsafe { gemm_avx2(q, codes, row_scale, out) };
        return;
    }
    gemm_portable(q, codes, row_scale, out);
}

/// The integer GEMM without vector intrinsics: the same sums, the same final products.
fn gemm_portable(q: &QuantisedDense, codes: &[i16], row_scale: &[f32], out: &mut [f32]) {
    let pairs = q.pairs();
    for ((code, &rs), dst) in codes
        .chunks_exact(2 * pairs)
        .zip(row_scale)
        .zip(out.chunks_exact_mut(q.cout))
    {
        for (c, d) in dst.iter_mut().enumerate() {
            let (panel, j) = (c / PANEL, c % PANEL);
            let mut acc = 0i32;
            for p in 0..pairs {
                let w = &q.packed[((panel * pairs + p) * PANEL + j) * 2..][..2];
                acc += i32::from(code[2 * p]) * i32::from(w[0])
                    + i32::from(code[2 * p + 1]) * i32::from(w[1]);
            }
            *d = acc as f32 * (rs * q.scale[c]);
        }
    }
}

/// The GEMM over a block's rows for one instruction set: cache tiles of [`CACHE_ROWS`] rows, in
/// each every panel of 16 columns, in each register tiles of up to `$max` rows by `$tile`.
macro_rules! driver {
    ($(#[$meta:meta])* $name:ident, $features:literal, $tile:ident, $max:expr, [$($rows:literal)*]) => {
        $(#[$meta])*
        // Unsafe: vector intrinsics; callers check the CPU has the features. Every read and
        // write is within the slices' bounds (panels are padded to 16 columns, codes to an
        // even depth).
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[allow(unsafe_code)]
        unsafe fn $name(q: &QuantisedDense, codes: &[i16], row_scale: &[f32], out: &mut [f32]) {
            let pairs = q.pairs();
            let rows = row_scale.len();
            let line = 2 * pairs;
            for start in (0..rows).step_by(CACHE_ROWS) {
                let end = (start + CACHE_ROWS).min(rows);
                for panel in 0..q.cout.div_ceil(PANEL) {
                    let weights = &q.packed[panel * pairs * 2 * PANEL..][..pairs * 2 * PANEL];
                    let mut r = start;
                    while r < end {
                        let n = (end - r).min($max);
                        let codes = &codes[r * line..(r + n) * line];
                        let scales = &row_scale[r..r + n];
                        let out = &mut out[r * q.cout..(r + n) * q.cout];
                        // SAFETY: the features are enabled for this function; the slices hold
                        // `n` rows.
                        unsafe {
                            match n {
                                $($rows => $tile::<$rows>(q, panel, weights, codes, scales, out),)*
                                _ => $tile::<1>(q, panel, weights, codes, scales, out),
                            }
                        }
                        r += n;
                    }
                }
            }
        }
    };
}

driver!(gemm_avx2, "avx2", tile_avx2, TILE_ROWS, [6 5 4 3 2]);

/// `R` rows × one panel of 16 columns: `2R` vectors of eight `i32` sums, one `vpmaddwd` per
/// vector and pair of rows of the weights.
// Unsafe: AVX2 intrinsics and raw pointer reads within the panel and the tile's rows (see the
// SAFETY notes).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(unsafe_code)]
unsafe fn tile_avx2<const R: usize>(
    q: &QuantisedDense,
    panel: usize,
    weights: &[i16],
    codes: &[i16],
    row_scale: &[f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let pairs = q.pairs();
    let line = 2 * pairs;
    let mut acc = [[_mm256_setzero_si256(); 2]; R];
    for p in 0..pairs {
        let w = weights.as_ptr().add(p * 2 * PANEL);
        // SAFETY: each panel holds `pairs · 32` values (padded), 32 read here.
        let w0 = _mm256_loadu_si256(w.cast());
        let w1 = _mm256_loadu_si256(w.add(PANEL).cast());
        for (r, a) in acc.iter_mut().enumerate() {
            // The row's two codes of this pair as one i32, in every lane.
            let pair = codes
                .as_ptr()
                .add(r * line + 2 * p)
                .cast::<i32>()
                .read_unaligned();
            let x = _mm256_set1_epi32(pair);
            a[0] = _mm256_add_epi32(a[0], _mm256_madd_epi16(x, w0));
            a[1] = _mm256_add_epi32(a[1], _mm256_madd_epi16(x, w1));
        }
    }
    let first = panel * PANEL;
    let width = (q.cout - first).min(PANEL);
    let mut ws = [0.0f32; PANEL];
    ws[..width].copy_from_slice(&q.scale[first..first + width]);
    let ws = [
        _mm256_loadu_ps(ws.as_ptr()),
        _mm256_loadu_ps(ws.as_ptr().add(8)),
    ];
    for (r, a) in acc.iter().enumerate() {
        let rs = _mm256_set1_ps(row_scale[r]);
        let mut vals = [0.0f32; PANEL];
        for h in 0..2 {
            let v = _mm256_mul_ps(_mm256_cvtepi32_ps(a[h]), _mm256_mul_ps(rs, ws[h]));
            _mm256_storeu_ps(vals.as_mut_ptr().add(8 * h), v);
        }
        out[r * q.cout + first..][..width].copy_from_slice(&vals[..width]);
    }
}

driver!(
    gemm_vnni,
    "avx512f,avx512bw,avx512vnni,avx2",
    tile_vnni,
    VNNI_TILE_ROWS,
    [12 11 10 9 8 7 6 5 4 3 2]
);

/// `R` rows × one panel of 16 columns: `R` vectors of sixteen `i32` sums, one `vpdpwssd` (a
/// 16-bit dot product of pairs added to the sums, no saturation: the module doc's bound keeps
/// the sums exact) per vector and pair of rows of the weights.
// Unsafe: AVX-512 intrinsics and raw pointer reads within the panel and the tile's rows (see
// the SAFETY notes).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni,avx2")]
#[allow(unsafe_code)]
unsafe fn tile_vnni<const R: usize>(
    q: &QuantisedDense,
    panel: usize,
    weights: &[i16],
    codes: &[i16],
    row_scale: &[f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let pairs = q.pairs();
    let line = 2 * pairs;
    let mut acc = [_mm512_setzero_si512(); R];
    for p in 0..pairs {
        // SAFETY: each panel holds `pairs · 32` values (padded), 32 read here.
        let w = _mm512_loadu_si512(weights.as_ptr().add(p * 2 * PANEL).cast());
        for (r, a) in acc.iter_mut().enumerate() {
            // SAFETY: row `r` of the tile holds `line` codes; `2p + 1 < line`.
            let pair = codes
                .as_ptr()
                .add(r * line + 2 * p)
                .cast::<i32>()
                .read_unaligned();
            *a = _mm512_dpwssd_epi32(*a, _mm512_set1_epi32(pair), w);
        }
    }
    let first = panel * PANEL;
    let width = (q.cout - first).min(PANEL);
    let mut ws = [0.0f32; PANEL];
    ws[..width].copy_from_slice(&q.scale[first..first + width]);
    let ws = _mm512_loadu_ps(ws.as_ptr());
    for (r, a) in acc.iter().enumerate() {
        // The AVX2 path's products in the same order: sum · (row scale · column scale).
        let v = _mm512_mul_ps(
            _mm512_cvtepi32_ps(*a),
            _mm512_mul_ps(_mm512_set1_ps(row_scale[r]), ws),
        );
        let mut vals = [0.0f32; PANEL];
        _mm512_storeu_ps(vals.as_mut_ptr(), v);
        out[r * q.cout + first..][..width].copy_from_slice(&vals[..width]);
    }
}

/// A dense convolution of an `h × w × cin` image with integer arithmetic: the same blocks,
/// `im2col` rows and epilogue as the float path ([`crate::conv::dense::conv_dense`]).
pub fn conv_dense(
    input: &[f32],
    window: &Window,
    q: &QuantisedDense,
    bias: &[f32],
    activation: Activation,
    out: Vec<f32>,
) -> Vec<f32> {
    let [oh, ow] = window.output;
    let cout = q.cout;
    let taps = window.kernel[0] * window.kernel[1];
    let depth = q.depth;
    let cin = depth / taps.max(1);
    let pointwise = taps == 1
        && window.stride == [1, 1]
        && window.pad_begin == [0, 0]
        && window.input == window.output;
    let pairs = q.pairs();
    let mut out = fit(out, oh * ow * cout);
    out.par_chunks_mut(BLOCK_PIXELS * cout)
        .enumerate()
        .for_each_init(
            || (Vec::new(), Vec::new()),
            |(cols, codes), (b, block)| {
                let first = b * BLOCK_PIXELS;
                let rows = block.len() / cout;
                let lhs: &[f32] = if pointwise {
                    &input[first * cin..(first + rows) * cin]
                } else {
                    im2col(input, window, cin, first, rows, cols);
                    cols
                };
                codes.clear();
                codes.resize(rows * 2 * pairs, 0i16);
                let row_scale = quantise_rows(lhs, depth, pairs, q.qmax, codes);
                gemm(q, codes, &row_scale, block);
                epilogue(block, bias, activation);
            },
        );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random(n: usize, seed: u64) -> impl Iterator<Item = f64> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n).map(move |_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        })
    }

    fn case(
        rows: usize,
        depth: usize,
        cout: usize,
        seed: u64,
    ) -> (QuantisedDense, Vec<f32>, Vec<i8>, Vec<f32>) {
        let w: Vec<i8> = random(depth * cout, seed)
            .map(|u| (u * 255.0 - 128.0).round().clamp(-128.0, 127.0) as i8)
            .collect();
        let scale: Vec<f32> = random(cout, seed + 1)
            .map(|u| (0.001 + 0.01 * u) as f32)
            .collect();
        let lhs: Vec<f32> = random(rows * depth, seed + 2)
            .map(|u| ((u - 0.3) * 6.0) as f32)
            .collect();
        (
            QuantisedDense::new(depth, cout, &w, &scale).unwrap(),
            lhs,
            w,
            scale,
        )
    }

    /// The AVX2 and AVX-512 VNNI tiles give the portable loop's results bit for bit (exact integer sums, the
    /// same final products), for odd depths, partial panels and partial tiles.
    #[test]
    #[allow(unsafe_code)]
    fn vector_and_portable_paths_agree_bit_for_bit() {
        if Avx2::detect().is_none() {
            eprintln!("skipped: this CPU has no AVX2");
            return;
        }
        for (rows, depth, cout, seed) in [
            (1, 1, 1, 1),
            (7, 27, 32, 2),
            (101, 96, 24, 3),
            (13, 961, 37, 4),
            // Whole 12-row tiles, a partial one, and a cache tile boundary (96 rows).
            (203, 130, 48, 5),
        ] {
            let (q, lhs, _, _) = case(rows, depth, cout, seed);
            let mut codes = vec![0i16; rows * 2 * q.pairs()];
            let rs = quantise_rows(&lhs, depth, q.pairs(), q.qmax, &mut codes);
            let (mut a, mut b) = (vec![0.0f32; rows * cout], vec![1.0f32; rows * cout]);
            gemm_portable(&q, &codes, &rs, &mut a);
            // SAFETY: AVX2 checked above.
            unsafe { gemm_avx2(&q, &codes, &rs, &mut b) };
            assert_eq!(a, b, "{rows}x{depth}x{cout}");
            if Avx512Vnni::detect().is_some() {
                let mut v = vec![2.0f32; rows * cout];
                // SAFETY: AVX-512 VNNI detected.
                unsafe { gemm_vnni(&q, &codes, &rs, &mut v) };
                assert_eq!(a, v, "VNNI {rows}x{depth}x{cout}");
            } else {
                eprintln!("VNNI path not tested: this CPU has no AVX-512 VNNI");
            }
        }
    }

    /// The AVX2 quantisation gives the portable codes and scales bit for bit, NaN rows included.
    #[test]
    #[allow(unsafe_code)]
    fn vector_and_portable_quantisation_agree() {
        if Avx2::detect().is_none() {
            eprintln!("skipped: this CPU has no AVX2");
            return;
        }
        for (rows, depth, seed) in [(3, 1, 1), (5, 27, 2), (4, 96, 3), (7, 961, 4)] {
            let (q, mut lhs, _, _) = case(rows, depth, 3, seed);
            lhs[depth] = f32::NAN;
            let mut a = vec![0i16; rows * 2 * q.pairs()];
            let mut b = vec![7i16; rows * 2 * q.pairs()];
            let sa = quantise_rows_portable(&lhs, depth, q.pairs(), q.qmax, &mut a);
            // SAFETY: AVX2 checked above.
            let sb = unsafe { quantise_rows_avx2(&lhs, depth, q.pairs(), q.qmax, &mut b) };
            assert_eq!(a, b, "{rows}x{depth}");
            assert_eq!(format!("{sa:?}"), format!("{sb:?}"), "{rows}x{depth}");
            assert!(
                sa[1].is_nan() || rows < 2,
                "the row with a NaN has a NaN scale"
            );
        }
    }

    /// Against the exact product of the float activations and the dequantised weights (f64),
    /// each output is within the activation rounding's bound `scale_r / 2 · Σ_k |w_kc| ·
    /// scale_c` (plus f32 rounding of the result).
    #[test]
    fn error_is_that_of_the_activation_rounding() {
        for (rows, depth, cout, seed) in [(9, 27, 32, 5), (50, 960, 20, 6), (3, 2880, 17, 7)] {
            let (q, lhs, w, scale) = case(rows, depth, cout, seed);
            let mut codes = vec![0i16; rows * 2 * q.pairs()];
            let rs = quantise_rows(&lhs, depth, q.pairs(), q.qmax, &mut codes);
            let mut got = vec![0.0f32; rows * cout];
            gemm(&q, &codes, &rs, &mut got);
            for r in 0..rows {
                for c in 0..cout {
                    let (mut exact, mut bound) = (0.0f64, 0.0f64);
                    for k in 0..depth {
                        let wk = f64::from(w[k * cout + c]) * f64::from(scale[c]);
                        exact += f64::from(lhs[r * depth + k]) * wk;
                        bound += wk.abs();
                    }
                    let bound = bound * f64::from(rs[r]) / 2.0;
                    let err = (f64::from(got[r * cout + c]) - exact).abs();
                    assert!(
                        err <= bound * 1.001 + exact.abs() * 1e-6,
                        "{rows}x{depth}x{cout} ({r}, {c}): error {err} over the bound {bound}"
                    );
                }
            }
            assert!(q.qmax >= 5000.0, "codes of at least 13 bits ({})", q.qmax);
        }
    }

    /// Rows of zeros give zeros; the packing refuses mismatched sizes.
    #[test]
    fn zero_rows_and_bad_sizes() {
        let q = QuantisedDense::new(3, 2, &[1, 2, 3, 4, 5, 6], &[0.5]).unwrap();
        let mut codes = vec![0i16; 4];
        let rs = quantise_rows(&[0.0, 0.0, 0.0], 3, 2, q.qmax, &mut codes);
        let mut out = vec![9.0f32; 2];
        gemm(&q, &codes, &rs, &mut out);
        assert_eq!(out, [0.0, 0.0]);
        assert!(QuantisedDense::new(3, 2, &[1, 2, 3], &[0.5]).is_none());
        assert!(QuantisedDense::new(3, 2, &[1, 2, 3, 4, 5, 6], &[0.5, 1.0, 2.0]).is_none());
    }
}
