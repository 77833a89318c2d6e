//! The recursive Bayesian label update, in the log domain.
//!
//! For a voxel with posterior `P_{k−1}(l)` and a new observation with class probabilities
//! `p(l | I_k)`, the paper's update is
//!
//! ```text
//! P_k(l) = P_{k−1}(l) · q(l) / Z,      q(l) = (1 − ε) · p(l | I_k) + ε / C,
//! ```
//!
//! where the likelihood floor `ε` mixes in a uniform distribution so no class is ever driven
//! to exactly zero, and `Z` normalises. pvmap keeps `log P` and adds `log q`.
//!
//! Two storages:
//! - **Full**: all `C` log-probabilities, f32.
//! - **TopK(k)**: the `k` most probable classes with quantised log-probabilities
//!   ([`LOG_PROB_SCALE`]) plus the log of the residual mass `R`, taken to be spread evenly over
//!   the other `C − k` classes. An update scores the tracked classes `P_i · q_i` and every
//!   untracked class `R / (C − k) · q_j`, keeps the `k` best and folds the rest into the new
//!   residual. With `k = C` it is the Full update (to quantisation).

use pvmap_core::cpu::{Portable, Simd};

use crate::rounding;

/// Quantisation of stored log-probabilities: 1/256 nat per unit.
pub const LOG_PROB_SCALE: f32 = 256.0;
/// Smallest stored log-probability, nats (the i16 range at [`LOG_PROB_SCALE`] reaches −128).
pub const LOG_PROB_MIN: f32 = -120.0;

/// `log2(1 + t) / t` on `t ∈ [0, 1)` as a polynomial in `t` (least-squares fit towards
/// minimax; [`fast_ln`] errs by at most 7.2e-5 nat).
const LN_POLY: [f32; 4] = [1.439_017_4, -0.679_966_9, 0.325_645_6, -0.084_799_9];

/// `2^f` on `f ∈ [0, 1)` as a polynomial in `f` (least-squares fit towards minimax;
/// [`fast_exp`] errs by at most 2.7e-6 relative).
const EXP_POLY: [f32; 5] = [
    1.000_002_6,
    0.693_003_5,
    0.241_443_5,
    0.052_011_25,
    0.013_533_874,
];

/// `ln x` for positive normal `x`, to 1e-4 absolute (7.2e-5): exponent bits plus a
/// polynomial for the mantissa (`LN_POLY`). Four times faster than `f32::ln`, and far
/// finer than the 1/256-nat storage step.
#[inline(always)]
pub fn fast_ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let exponent = ((bits >> 23) & 0xFF) as i32 - 127;
    let m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000); // mantissa in [1, 2)
    let t = m - 1.0;
    // log2(m) = t · (c0 + t · (c1 + t · (c2 + t · c3))).
    let mut acc = t * LN_POLY[LN_POLY.len() - 1];
    for &c in LN_POLY[..LN_POLY.len() - 1].iter().rev() {
        acc = t * (c + acc);
    }
    (exponent as f32 + acc) * std::f32::consts::LN_2
}

/// `e^x` for `x` in about `[−87, 0]`, to 2e-5 relative (2.7e-6): `2^(x log2 e)` split into
/// integer and fractional parts (`EXP_POLY`).
///
/// Written without float-to-integer conversions, so that a loop of it vectorises (the
/// crate's magic-number rounding).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    let y = (x * std::f32::consts::LOG2_E).max(-126.0);
    let i = rounding::floor_small(y);
    let f = y - i;
    // 2^f = c0 + f · (c1 + f · (c2 + f · (c3 + f · c4))).
    let mut acc = f * EXP_POLY[EXP_POLY.len() - 1];
    for &c in EXP_POLY[1..EXP_POLY.len() - 1].iter().rev() {
        acc = f * (c + acc);
    }
    let p = EXP_POLY[0] + acc;
    // 2^i from its biased exponent i + 127, in [1, 127].
    f32::from_bits(rounding::small_integer(i + 127.0) << 23) * p
}

/// The floored log-likelihood `log q` of an observation.
#[inline]
pub fn log_likelihood(probabilities: &[f32], floor: f32, out: &mut [f32]) {
    let c = probabilities.len() as f32;
    for (o, &p) in out.iter_mut().zip(probabilities) {
        *o = fast_ln((1.0 - floor) * p + floor / c);
    }
}

/// `log Σ exp(x)`, stable.
#[inline]
pub fn log_sum_exp(values: impl Iterator<Item = f32> + Clone) -> f32 {
    let max = values.clone().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() {
        return max;
    }
    max + fast_ln(values.map(|v| fast_exp(v - max)).sum::<f32>())
}

/// Full update: `posterior += log_q`, then normalise; clamps at [`LOG_PROB_MIN`].
pub fn update_full(posterior: &mut [f32], log_q: &[f32]) {
    for (p, q) in posterior.iter_mut().zip(log_q) {
        *p += q;
    }
    let z = log_sum_exp(posterior.iter().copied());
    for p in posterior.iter_mut() {
        *p = (*p - z).max(LOG_PROB_MIN);
    }
}

/// The largest k a TopK map may track.
pub const MAX_TOPK: usize = 64;

/// Margin, nats, by which the TopK update's pruning of untracked classes stays on the safe
/// side: over ten times the error of [`fast_ln`] plus [`fast_exp`] (7.5e-5).
const COMPETE_MARGIN: f32 = 1e-3;

/// A tracked class of a TopK voxel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TopKEntry {
    /// Class id.
    pub label: u16,
    /// Quantised log-probability (`log P · LOG_PROB_SCALE`).
    pub log_prob: i16,
}

/// Quantises a log-probability.
#[inline]
pub fn quantise(log_prob: f32) -> i16 {
    rounding::round_half_away(log_prob.max(LOG_PROB_MIN) * LOG_PROB_SCALE) as i16
}

/// Dequantises a log-probability.
#[inline]
pub fn dequantise(q: i16) -> f32 {
    f32::from(q) / LOG_PROB_SCALE
}

/// The TopK prior of a voxel never observed: uniform, tracked classes `0..k` and the rest in
/// the residual.
pub fn uniform_topk(k: usize, classes: usize, entries: &mut [TopKEntry]) -> i16 {
    let log_uniform = -(classes as f32).ln();
    for (i, e) in entries.iter_mut().enumerate().take(k) {
        *e = TopKEntry {
            label: i as u16,
            log_prob: quantise(log_uniform),
        };
    }
    let rest = classes.saturating_sub(k);
    if rest == 0 {
        quantise(LOG_PROB_MIN)
    } else {
        quantise(((rest as f32) / classes as f32).ln())
    }
}

/// TopK update of one voxel with an observation's class probabilities `p` (length C, summing
/// to 1) and likelihood floor ε: `entries` (length k) and `residual` are replaced by the
/// posterior.
///
/// Cost O(C) comparisons plus O(k) logarithms and exponentials: the normaliser uses
/// `Σ_j q_j = (1 − ε) Σ_j p_j + ε`, so the untracked classes' mass is `R / (C − k) · (1 −
/// Σ_tracked q)`, and the best untracked candidates are simply the untracked classes with the
/// largest `p`. Only those whose `p` exceeds a threshold are candidates at all: the value
/// below which an untracked class would score 1e-3 nat under the lowest tracked one even with
/// this observation, so that it cannot enter the k best (for counts, eight compared at once).
pub fn update_topk(entries: &mut [TopKEntry], residual: &mut i16, p: &[f32], floor: f32) {
    let constants = TopKConstants::new(entries.len(), p.len(), floor);
    let total = lane_sum(p);
    topk_dispatch::<f32, Portable>(Portable, entries, residual, p, 1.0, total, constants);
}

/// What the TopK update needs of a map beyond one voxel and one observation: the likelihood
/// floor ε and `ln(C − k)`, the share of each untracked class in the residual. Computed once
/// a frame by the map rather than once a voxel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TopKConstants {
    pub(crate) floor: f32,
    ln_untracked: f32,
}

impl TopKConstants {
    /// For `k` tracked classes of `classes` and floor `floor`.
    pub(crate) fn new(k: usize, classes: usize, floor: f32) -> Self {
        let untracked = classes - k.min(MAX_TOPK).min(classes);
        Self {
            floor,
            ln_untracked: fast_ln(untracked.max(1) as f32),
        }
    }
}

/// [`update_topk`] with the observation given as counts (a cell's quantised distribution,
/// [`crate::Observation::probabilities`]): `p_j = counts_j / Σ counts`, uniform when all
/// are zero. The same arithmetic as [`update_topk`] on [`crate::Observation::distribution`],
/// without converting the C counts first.
#[inline(always)]
pub fn update_topk_counts(
    entries: &mut [TopKEntry],
    residual: &mut i16,
    counts: &[u8],
    floor: f32,
) {
    let constants = TopKConstants::new(entries.len(), counts.len(), floor);
    update_topk_counts_with(Portable, entries, residual, counts, constants);
}

/// [`update_topk_counts`] with the map's constants computed beforehand; on AVX2 where `simd`
/// proves it (the block fusion's AVX2 build), the same result.
#[inline(always)]
pub(crate) fn update_topk_counts_with<S: Simd>(
    simd: S,
    entries: &mut [TopKEntry],
    residual: &mut i16,
    counts: &[u8],
    constants: TopKConstants,
) {
    let total = count_sum(counts);
    if total == 0 {
        let c = counts.len().max(1);
        let uniform = vec![1.0 / c as f32; c];
        return update_topk(entries, residual, &uniform, constants.floor);
    }
    let scale = 1.0 / total as f32;
    topk_dispatch::<u8, S>(
        simd,
        entries,
        residual,
        counts,
        scale,
        total as f32 * scale,
        constants,
    );
}

/// `Σ counts`, eight counts a step as one `u64`: bytes added in pairs into four 16-bit lanes
/// (each at most 2 · 255 a step, so 128 steps fit before the lanes are emptied). Exact, as
/// the plain sum; a loop over bytes kept its 38-class tail scalar and cost a fifth of a TopK
/// update.
#[inline(always)]
pub(crate) fn count_sum(counts: &[u8]) -> u32 {
    const PAIRS: u64 = 0x00FF_00FF_00FF_00FF;
    let lanes = |acc: u64| {
        ((acc & 0xFFFF) + ((acc >> 16) & 0xFFFF) + ((acc >> 32) & 0xFFFF) + (acc >> 48)) as u32
    };
    let (mut total, mut acc, mut steps) = (0u32, 0u64, 0);
    let mut chunks = counts.chunks_exact(8);
    for chunk in &mut chunks {
        let mut word = [0u8; 8];
        word.copy_from_slice(chunk);
        let x = u64::from_le_bytes(word);
        acc += (x & PAIRS) + ((x >> 8) & PAIRS);
        steps += 1;
        if steps == 128 {
            total += lanes(acc);
            (acc, steps) = (0, 0);
        }
    }
    total
        + lanes(acc)
        + chunks
            .remainder()
            .iter()
            .map(|&c| u32::from(c))
            .sum::<u32>()
}

/// Full update from counts (see [`update_topk_counts`]): `posterior += log q`, normalised,
/// clamped at [`LOG_PROB_MIN`]; the same arithmetic as [`log_likelihood`] on
/// [`crate::Observation::distribution`] followed by [`update_full`], over eight-wide lanes.
///
/// The normaliser sums `exp(post − max)` in eight lanes: class `i` of the whole chunks of
/// eight in lane `i mod 8`, and the last `C mod 8` classes in the last lanes (where `C ≥ 8`,
/// as the last eight classes would fall in a vector; the first lanes where `C < 8`).
///
/// Runs the AVX2 kernel where the CPU has it (the same result).
pub fn update_full_counts(posterior: &mut [f32], counts: &[u8], floor: f32) {
    match crate::simd::avx2() {
        Some(avx2) => update_full_counts_on(avx2, posterior, counts, floor),
        None => update_full_counts_on(Portable, posterior, counts, floor),
    }
}

/// [`update_full_counts`] on the AVX2 kernel where `simd` proves this CPU has it (the block
/// fusion's AVX2 build inlines it there).
#[inline(always)]
pub(crate) fn update_full_counts_on<S: Simd>(
    simd: S,
    posterior: &mut [f32],
    counts: &[u8],
    floor: f32,
) {
    #[cfg(target_arch = "x86_64")]
    if let Some(_avx2) = simd.avx2() {
        #[allow(unsafe_code)]
        // SAFETY: an `Avx2` token exists only where detection found AVX2.
        return unsafe { update_full_counts_avx2(posterior, counts, floor) };
    }
    let _ = simd;
    update_full_counts_portable(posterior, counts, floor)
}

/// [`update_full_counts`] on the baseline instruction set.
#[inline(always)]
pub(crate) fn update_full_counts_portable(posterior: &mut [f32], counts: &[u8], floor: f32) {
    let Some(law) = FullLaw::new(posterior, counts, floor) else {
        return;
    };
    let c = counts.len();
    let log_q = |v: u8| {
        let p = f32::from(v) * law.scale + law.fill;
        fast_ln(law.keep * p + law.uniform)
    };
    // posterior += log q, tracking the maximum per lane.
    let mut max = [f32::NEG_INFINITY; 8];
    let mut post8 = posterior.chunks_exact_mut(8);
    let mut counts8 = counts.chunks_exact(8);
    for (post, cnt) in (&mut post8).zip(&mut counts8) {
        let mut x = [0.0f32; 8];
        x.copy_from_slice(post);
        for k in 0..8 {
            x[k] += log_q(cnt[k]);
            max[k] = max[k].max(x[k]);
        }
        post.copy_from_slice(&x);
    }
    let mut tail_max = f32::NEG_INFINITY;
    for (post, &cnt) in post8.into_remainder().iter_mut().zip(counts8.remainder()) {
        *post += log_q(cnt);
        tail_max = tail_max.max(*post);
    }
    let max = max.iter().fold(tail_max, |m, &v| m.max(v));
    if !max.is_finite() {
        return;
    }
    let mut sum = [0.0f32; 8];
    let mut post8 = posterior.chunks_exact(8);
    for post in &mut post8 {
        for k in 0..8 {
            sum[k] += fast_exp(post[k] - max);
        }
    }
    let tail = post8.remainder();
    let first = if c >= 8 { 8 - tail.len() } else { 0 };
    for (lane, &v) in sum[first..].iter_mut().zip(tail) {
        *lane += fast_exp(v - max);
    }
    let z = normaliser(max, sum);
    for v in posterior.iter_mut() {
        *v = (*v - z).max(LOG_PROB_MIN);
    }
}

/// What the Full update from counts works out before its lanes, shared by the portable and
/// the AVX2 kernel so that both do the same arithmetic.
#[derive(Clone, Copy)]
struct FullLaw {
    scale: f32,
    fill: f32,
    keep: f32,
    uniform: f32,
}

impl FullLaw {
    /// The law of one update; `None` when the posterior and counts differ in length.
    #[inline(always)]
    fn new(posterior: &[f32], counts: &[u8], floor: f32) -> Option<Self> {
        let c = counts.len();
        if posterior.len() != c || c == 0 {
            return None;
        }
        let total = count_sum(counts);
        let (scale, fill) = if total == 0 {
            (0.0, 1.0 / c as f32)
        } else {
            (1.0 / total as f32, 0.0)
        };
        Some(Self {
            scale,
            fill,
            keep: 1.0 - floor,
            uniform: floor / c as f32,
        })
    }
}

/// `log Σ exp`, from the eight lanes' sums of `exp(post − max)`.
#[inline(always)]
fn normaliser(max: f32, sum: [f32; 8]) -> f32 {
    max + fast_ln(((sum[0] + sum[4]) + (sum[1] + sum[5])) + ((sum[2] + sum[6]) + (sum[3] + sum[7])))
}

/// [`update_full_counts`] on 256-bit vectors: the same IEEE operations lane for lane (the
/// vector [`fast_ln`] and [`fast_exp`] below repeat the scalar ones step by step; no FMA).
/// With `C ≥ 8` the last `C mod 8` classes are the top lanes of a vector over the last eight
/// classes, whose other lanes repeat the last whole chunk's arithmetic on the same inputs.
///
/// # Safety
/// The CPU must have AVX2 (an [`Avx2`](pvmap_core::cpu::Avx2) token).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code)]
pub(crate) unsafe fn update_full_counts_avx2(posterior: &mut [f32], counts: &[u8], floor: f32) {
    use std::arch::x86_64::*;
    let c = counts.len();
    if c < 8 {
        return update_full_counts_portable(posterior, counts, floor);
    }
    let Some(law) = FullLaw::new(posterior, counts, floor) else {
        return;
    };
    let (scale, fill) = (_mm256_set1_ps(law.scale), _mm256_set1_ps(law.fill));
    let (keep, uniform) = (_mm256_set1_ps(law.keep), _mm256_set1_ps(law.uniform));
    let whole = c / 8 * 8;
    let last = c - 8;
    let rest = c - whole;
    let (post, cnt) = (posterior.as_mut_ptr(), counts.as_ptr());
    let log_q = |at: usize| {
        // SAFETY: eight floats and eight bytes from `at ≤ c − 8`, within both slices.
        unsafe {
            let bytes = _mm_loadl_epi64(cnt.add(at) as *const __m128i);
            let p = _mm256_add_ps(
                _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(bytes)), scale),
                fill,
            );
            _mm256_add_ps(
                _mm256_loadu_ps(post.add(at)),
                fast_ln_avx2(_mm256_add_ps(_mm256_mul_ps(keep, p), uniform)),
            )
        }
    };
    // posterior += log q: the last eight classes first, from the inputs the whole chunks
    // also read (their common lanes agree), stored last.
    let tail = log_q(last);
    // `max.max(x)`: x is never NaN, and max_ps keeps its second operand on NaN.
    let mut max = _mm256_max_ps(tail, _mm256_set1_ps(f32::NEG_INFINITY));
    for at in (0..whole).step_by(8) {
        let x = log_q(at);
        max = _mm256_max_ps(x, max);
        // SAFETY: eight floats from `at + 8 ≤ c`.
        unsafe { _mm256_storeu_ps(post.add(at), x) };
    }
    // SAFETY: eight floats from `last + 8 = c`.
    unsafe { _mm256_storeu_ps(post.add(last), tail) };
    let max = lanes(max).iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    if !max.is_finite() {
        return;
    }
    let shift = _mm256_set1_ps(max);
    let mut sum = _mm256_setzero_ps();
    // SAFETY: eight floats from `at + 8 ≤ c`, and from `last`.
    unsafe {
        for at in (0..whole).step_by(8) {
            sum = _mm256_add_ps(
                sum,
                fast_exp_avx2(_mm256_sub_ps(_mm256_loadu_ps(post.add(at)), shift)),
            );
        }
        if rest > 0 {
            // Only the top `rest` lanes are new classes; the others add +0.
            let index = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let new = _mm256_cmpgt_epi32(index, _mm256_set1_epi32(7 - rest as i32));
            let e = fast_exp_avx2(_mm256_sub_ps(_mm256_loadu_ps(post.add(last)), shift));
            sum = _mm256_add_ps(sum, _mm256_and_ps(e, _mm256_castsi256_ps(new)));
        }
    }
    let z = _mm256_set1_ps(normaliser(max, lanes(sum)));
    let least = _mm256_set1_ps(LOG_PROB_MIN);
    // `(v − z).max(MIN)`: max_ps returns its second operand on NaN, as f32::max does. The
    // last eight first, from the same inputs as the whole chunks, stored last.
    // SAFETY: eight floats from `at + 8 ≤ c`, and from `last`.
    unsafe {
        let tail = _mm256_max_ps(_mm256_sub_ps(_mm256_loadu_ps(post.add(last)), z), least);
        for at in (0..whole).step_by(8) {
            let v = _mm256_sub_ps(_mm256_loadu_ps(post.add(at)), z);
            _mm256_storeu_ps(post.add(at), _mm256_max_ps(v, least));
        }
        _mm256_storeu_ps(post.add(last), tail);
    }
}

/// The eight lanes of a vector.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn lanes(v: std::arch::x86_64::__m256) -> [f32; 8] {
    let mut out = [0.0f32; 8];
    #[allow(unsafe_code)]
    // SAFETY: a store of eight floats into an array of that size.
    unsafe {
        std::arch::x86_64::_mm256_storeu_ps(out.as_mut_ptr(), v)
    };
    out
}

/// [`fast_ln`] on eight lanes, step by step.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn fast_ln_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let bits = _mm256_castps_si256(x);
    let exponent = _mm256_sub_epi32(
        _mm256_and_si256(_mm256_srli_epi32(bits, 23), _mm256_set1_epi32(0xFF)),
        _mm256_set1_epi32(127),
    );
    let m = _mm256_castsi256_ps(_mm256_or_si256(
        _mm256_and_si256(bits, _mm256_set1_epi32(0x007F_FFFF)),
        _mm256_set1_epi32(0x3F80_0000),
    ));
    let t = _mm256_sub_ps(m, _mm256_set1_ps(1.0));
    let mut acc = _mm256_mul_ps(t, _mm256_set1_ps(LN_POLY[LN_POLY.len() - 1]));
    for &c in LN_POLY[..LN_POLY.len() - 1].iter().rev() {
        acc = _mm256_mul_ps(t, _mm256_add_ps(_mm256_set1_ps(c), acc));
    }
    _mm256_mul_ps(
        _mm256_add_ps(_mm256_cvtepi32_ps(exponent), acc),
        _mm256_set1_ps(std::f32::consts::LN_2),
    )
}

/// [`fast_exp`] on eight lanes, step by step.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn fast_exp_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    // `(x · log2 e).max(−126)`: max_ps returns its second operand on NaN, as f32::max does.
    let y = _mm256_max_ps(
        _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
        _mm256_set1_ps(-126.0),
    );
    let magic = _mm256_set1_ps(rounding::MAGIC);
    let nearest = _mm256_sub_ps(_mm256_add_ps(y, magic), magic);
    let above = _mm256_cmp_ps::<_CMP_GT_OQ>(nearest, y);
    let i = _mm256_blendv_ps(nearest, _mm256_sub_ps(nearest, _mm256_set1_ps(1.0)), above);
    let f = _mm256_sub_ps(y, i);
    let mut acc = _mm256_mul_ps(f, _mm256_set1_ps(EXP_POLY[EXP_POLY.len() - 1]));
    for &c in EXP_POLY[1..EXP_POLY.len() - 1].iter().rev() {
        acc = _mm256_mul_ps(f, _mm256_add_ps(_mm256_set1_ps(c), acc));
    }
    let p = _mm256_add_ps(_mm256_set1_ps(EXP_POLY[0]), acc);
    let biased = _mm256_and_si256(
        _mm256_castps_si256(_mm256_add_ps(
            _mm256_add_ps(i, _mm256_set1_ps(127.0)),
            magic,
        )),
        _mm256_set1_epi32(0x3F_FFFF),
    );
    _mm256_mul_ps(_mm256_castsi256_ps(_mm256_slli_epi32(biased, 23)), p)
}

/// `Σ values`, in eight interleaved partial sums (vectorised; the result differs from a
/// left-to-right sum by rounding only).
#[inline(always)]
pub(crate) fn lane_sum(values: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let mut chunks = values.chunks_exact(8);
    for chunk in &mut chunks {
        for k in 0..8 {
            lanes[k] += chunk[k];
        }
    }
    let tail: f32 = chunks.remainder().iter().sum();
    ((lanes[0] + lanes[4]) + (lanes[1] + lanes[5]))
        + ((lanes[2] + lanes[6]) + (lanes[3] + lanes[7]))
        + tail
}

/// An observation's value type for the TopK update: probabilities (`f32`) or a cell's counts
/// (`u8`).
pub(crate) trait Observed: Copy + PartialOrd + Into<f32> {
    /// Calls `f(j, values[j])` for every `j` whose value exceeds `threshold`, in increasing
    /// `j` (every `j` where `threshold` is below zero).
    fn for_each_above(values: &[Self], threshold: f32, f: impl FnMut(usize, Self));

    /// The values as a cell's counts, where they are (the AVX2 choice of candidates,
    /// [`top_counts`], works on counts).
    fn as_counts(values: &[Self]) -> Option<&[u8]>;
}

impl Observed for f32 {
    #[inline(always)]
    fn for_each_above(values: &[f32], threshold: f32, mut f: impl FnMut(usize, f32)) {
        for (j, &v) in values.iter().enumerate() {
            if v > threshold {
                f(j, v);
            }
        }
    }

    #[inline(always)]
    fn as_counts(_: &[f32]) -> Option<&[u8]> {
        None
    }
}

const LOW: u64 = 0x7F7F_7F7F_7F7F_7F7F;
const HIGH: u64 = 0x8080_8080_8080_8080;

impl Observed for u8 {
    #[inline(always)]
    fn as_counts(values: &[u8]) -> Option<&[u8]> {
        Some(values)
    }

    /// Eight counts a step as one `u64`: a byte `b` exceeds `t` where `(b & 0x7F) + 127 −
    /// (t & 0x7F)` reaches 128 (no carry crosses bytes, as both terms are at most 127),
    /// or-ed with `b`'s top bit where `t < 128` and and-ed with it where `t ≥ 128`.
    #[inline(always)]
    fn for_each_above(values: &[u8], threshold: f32, mut f: impl FnMut(usize, u8)) {
        if threshold >= 255.0 {
            return;
        }
        // `b > threshold` is `b > ⌊threshold⌋` for integers (`t = 0` would drop zeros
        // where the threshold is negative: those pass every value).
        if threshold < 0.0 {
            for (j, &v) in values.iter().enumerate() {
                f(j, v);
            }
            return;
        }
        let t = threshold as u8;
        let add = u64::from(127 - (t & 0x7F)) * 0x0101_0101_0101_0101;
        let or = t < 128;
        #[inline(always)]
        fn visit(base: usize, word: [u8; 8], add: u64, or: bool, f: &mut impl FnMut(usize, u8)) {
            let x = u64::from_le_bytes(word);
            let s = (x & LOW) + add;
            let mut flags = if or { (s | x) & HIGH } else { s & x & HIGH };
            while flags != 0 {
                let i = (flags.trailing_zeros() / 8) as usize;
                f(base + i, word[i]);
                flags &= flags - 1;
            }
        }
        let mut chunks = values.chunks_exact(8);
        let mut base = 0;
        for chunk in &mut chunks {
            let mut word = [0u8; 8];
            word.copy_from_slice(chunk);
            visit(base, word, add, or, &mut f);
            base += 8;
        }
        let rest = chunks.remainder();
        if !rest.is_empty() {
            // Zero padding never exceeds `t ≥ 0`.
            let mut word = [0u8; 8];
            word[..rest.len()].copy_from_slice(rest);
            visit(base, word, add, or, &mut f);
        }
    }
}

/// The classes of the `k` largest counts above `threshold` among those not in `tracked`, by
/// count then lower class (the search's order), into `best_l`, on AVX2 where `simd` proves it
/// (the block fusion's AVX2 build); how many there are, or `None` where the search must decide
/// (no AVX2, more than 64 classes, or see [`top_counts_avx2`]).
#[inline(always)]
fn top_counts<S: Simd>(
    simd: S,
    counts: &[u8],
    tracked: &[TopKEntry],
    threshold: f32,
    k: usize,
    best_l: &mut [u16],
) -> Option<usize> {
    #[cfg(target_arch = "x86_64")]
    if simd.avx2().is_some() && counts.len() <= 64 && k <= best_l.len() {
        #[allow(unsafe_code)]
        // SAFETY: an `Avx2` token exists only where detection found AVX2; at most 64 counts
        // and `k` labels.
        return unsafe { top_counts_avx2(counts, tracked, threshold, k, best_l) };
    }
    let _ = (simd, counts, tracked, threshold, k, best_l);
    None
}

/// [`top_counts`] on AVX2: the counts in two vectors, the tracked classes and the counts not
/// above the threshold zeroed, then rounds of a horizontal maximum, each taking the classes
/// that hold it in class order. Zero counts are never taken, so where the threshold is
/// negative and fewer than `k` positive counts remain it returns `None`.
///
/// # Safety
/// The CPU must have AVX2 (an [`Avx2`](pvmap_core::cpu::Avx2) token); `counts.len() ≤ 64` and `k ≤
/// best_l.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code)]
unsafe fn top_counts_avx2(
    counts: &[u8],
    tracked: &[TopKEntry],
    threshold: f32,
    k: usize,
    best_l: &mut [u16],
) -> Option<usize> {
    use std::arch::x86_64::{
        __m256i, _mm256_and_si256, _mm256_andnot_si256, _mm256_castsi256_si128, _mm256_cmpeq_epi8,
        _mm256_extracti128_si256, _mm256_loadu_si256, _mm256_max_epu8, _mm256_movemask_epi8,
        _mm256_set1_epi8, _mm_cvtsi128_si32, _mm_max_epu8, _mm_srli_si128,
    };
    if threshold >= 255.0 {
        return Some(0);
    }
    let mut buffer = [0u8; 64];
    buffer[..counts.len()].copy_from_slice(counts);
    for e in tracked {
        if let Some(b) = buffer.get_mut(usize::from(e.label)) {
            *b = 0;
        }
    }
    // SAFETY: two 32-byte loads within the 64-byte buffer (unaligned loads).
    let (mut lo, mut hi): (__m256i, __m256i) = unsafe {
        (
            _mm256_loadu_si256(buffer.as_ptr().cast()),
            _mm256_loadu_si256(buffer.as_ptr().add(32).cast()),
        )
    };
    if threshold >= 0.0 {
        // `b > threshold` is `b ≥ ⌊threshold⌋ + 1` for integers: `max(b, t + 1) = b`.
        let above = _mm256_set1_epi8((threshold as u8 + 1) as i8);
        lo = _mm256_and_si256(lo, _mm256_cmpeq_epi8(_mm256_max_epu8(lo, above), lo));
        hi = _mm256_and_si256(hi, _mm256_cmpeq_epi8(_mm256_max_epu8(hi, above), hi));
    }
    let mut filled = 0;
    while filled < k {
        let m = _mm256_max_epu8(lo, hi);
        let m = _mm_max_epu8(_mm256_castsi256_si128(m), _mm256_extracti128_si256::<1>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<8>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<4>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<2>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<1>(m));
        let top = _mm_cvtsi128_si32(m) as u8;
        if top == 0 {
            break;
        }
        let broadcast = _mm256_set1_epi8(top as i8);
        let (eq_lo, eq_hi) = (
            _mm256_cmpeq_epi8(lo, broadcast),
            _mm256_cmpeq_epi8(hi, broadcast),
        );
        let mut holders = u64::from(_mm256_movemask_epi8(eq_lo) as u32)
            | u64::from(_mm256_movemask_epi8(eq_hi) as u32) << 32;
        while filled < k && holders != 0 {
            best_l[filled] = holders.trailing_zeros() as u16;
            filled += 1;
            holders &= holders - 1;
        }
        lo = _mm256_andnot_si256(eq_lo, lo);
        hi = _mm256_andnot_si256(eq_hi, hi);
    }
    if filled < k && threshold < 0.0 {
        return None;
    }
    Some(filled)
}

/// Small k on candidate arrays sized for it (the common TopK(4) works on 8 candidates, not
/// 128).
#[inline(always)]
fn topk_dispatch<V: Observed, S: Simd>(
    simd: S,
    entries: &mut [TopKEntry],
    residual: &mut i16,
    values: &[V],
    scale: f32,
    sum_p: f32,
    constants: TopKConstants,
) {
    if entries.len() <= 4 {
        topk_core::<V, 8, S>(simd, entries, residual, values, scale, sum_p, constants);
    } else if entries.len() <= 8 {
        topk_core::<V, 16, S>(simd, entries, residual, values, scale, sum_p, constants);
    } else {
        topk_core::<V, { 2 * MAX_TOPK }, S>(
            simd, entries, residual, values, scale, sum_p, constants,
        );
    }
}

/// The TopK update on `p_j = values_j · scale` with `Σ p = sum_p`; `CAP ≥ 2k` candidates.
///
/// The logarithms and exponentials of the (at most 2k) candidates run as whole arrays, which
/// the compiler vectorises, and each candidate's exponential serves both the normaliser and
/// the kept mass.
#[inline(always)]
fn topk_core<V: Observed, const CAP: usize, S: Simd>(
    simd: S,
    entries: &mut [TopKEntry],
    residual: &mut i16,
    values: &[V],
    scale: f32,
    sum_p: f32,
    constants: TopKConstants,
) {
    let floor = constants.floor;
    let c = values.len();
    let k = entries.len().min(MAX_TOPK).min(c).min(CAP / 2);
    if k == 0 {
        return;
    }
    let uniform = floor / c as f32;
    let keep = 1.0 - floor;
    let q_of = |v: V| keep * (v.into() * scale) + uniform;
    let sum_q = keep * sum_p + floor;
    let untracked = c - k;
    let log_each_untracked = if untracked > 0 {
        dequantise(*residual) - constants.ln_untracked
    } else {
        f32::NEG_INFINITY
    };
    // Candidates: prior log-probability, likelihood q and label. Tracked classes first, then
    // the best untracked ones. Unused slots score −∞ (q = 1 keeps their logarithm finite).
    let mut prior = [f32::NEG_INFINITY; CAP];
    let mut q = [1.0f32; CAP];
    let mut label = [0u16; CAP];
    let mut n = 0;
    let mut tracked_q = 0.0;
    for (i, e) in entries.iter().enumerate().take(k) {
        let j = usize::from(e.label);
        // A label out of range, or seen in an earlier entry, is no candidate.
        if j >= c || entries[..i].iter().any(|f| f.label == e.label) {
            continue;
        }
        q[n] = q_of(values[j]);
        tracked_q += q[n];
        prior[n] = dequantise(e.log_prob);
        label[n] = e.label;
        n += 1;
    }
    let n_tracked = n;
    // Scores log P + log q, as one array (unused slots: −∞).
    let mut score = [0.0f32; CAP];
    for i in 0..CAP {
        score[i] = prior[i] + fast_ln(q[i]);
    }
    // Which untracked classes can enter the posterior's k best: none whose score, even as
    // estimated from above, stays `COMPETE_MARGIN` below the lowest tracked score, as the k
    // tracked classes then all score higher. Scores grow with the value, so that is every
    // class whose value is at most the threshold's. The untracked classes' mass comes from
    // `sum_q` whichever are candidates, so skipping them leaves the result unchanged.
    let mut threshold = f32::NEG_INFINITY;
    if untracked > 0 && n_tracked == k && keep > 0.0 {
        let lowest = score[..n_tracked]
            .iter()
            .fold(f32::INFINITY, |m, &v| m.min(v));
        // q above which an untracked class may compete (capped where none can: q ≤ 1).
        let q_min = fast_exp((lowest - log_each_untracked - COMPETE_MARGIN).min(1.0));
        threshold = (q_min - uniform) / (keep * scale);
    }
    if untracked > 0 {
        // The k largest values among the untracked candidates (ties: lower id): chosen on
        // AVX2 from counts, else by insertion.
        let mut best_v = [values[0]; CAP];
        let mut best_l = [0u16; CAP];
        let tracked = &entries[..k];
        let mut filled = 0;
        let chosen = V::as_counts(values)
            .and_then(|counts| top_counts(simd, counts, tracked, threshold, k, &mut best_l));
        if let Some(found) = chosen {
            filled = found;
            for i in 0..found {
                best_v[i] = values[usize::from(best_l[i])];
            }
        } else {
            V::for_each_above(values, threshold, |j, v| {
                if filled == k && v <= best_v[k - 1] {
                    return;
                }
                if tracked.iter().any(|e| usize::from(e.label) == j) {
                    return;
                }
                let mut pos = filled.min(k - 1);
                if filled < k {
                    filled += 1;
                }
                while pos > 0 && best_v[pos - 1] < v {
                    best_v[pos] = best_v[pos - 1];
                    best_l[pos] = best_l[pos - 1];
                    pos -= 1;
                }
                best_v[pos] = v;
                best_l[pos] = j as u16;
            });
        }
        for i in 0..filled {
            q[n] = q_of(best_v[i]);
            prior[n] = log_each_untracked;
            label[n] = best_l[i];
            n += 1;
        }
        if filled > 0 {
            // The candidates' scores (the tracked ones' again: the same values).
            for i in 0..CAP {
                score[i] = prior[i] + fast_ln(q[i]);
            }
        }
    }
    // Normaliser: tracked posterior mass plus all untracked mass.
    let max = score[..n]
        .iter()
        .copied()
        .fold(log_each_untracked, f32::max);
    let mut e = [0.0f32; CAP];
    for i in 0..CAP {
        e[i] = fast_exp(score[i] - max);
    }
    let mut total: f32 = e[..n_tracked].iter().sum();
    if untracked > 0 {
        total += fast_exp(log_each_untracked - max) * (sum_q - tracked_q).max(0.0);
    }
    let log_total = fast_ln(total);
    // The k best candidates (ties: lower id), by insertion into `order`.
    let mut order = [0usize; CAP];
    for i in 0..n {
        let mut pos = i;
        while pos > 0 && {
            let o = order[pos - 1];
            score[o] < score[i] || (score[o] == score[i] && label[o] > label[i])
        } {
            order[pos] = order[pos - 1];
            pos -= 1;
        }
        order[pos] = i;
    }
    let mut kept = 0.0;
    for (entry, &i) in entries.iter_mut().zip(&order[..k.min(n)]) {
        kept += e[i];
        *entry = TopKEntry {
            label: label[i],
            log_prob: quantise(score[i] - max - log_total),
        };
    }
    let rest = 1.0 - kept / total;
    *residual = if untracked == 0 || rest <= 1e-7 {
        quantise(LOG_PROB_MIN)
    } else {
        quantise(fast_ln(rest))
    };
}

/// The full distribution (probabilities) of a TopK voxel, writing `out` (length C).
pub fn topk_distribution(entries: &[TopKEntry], residual: i16, out: &mut [f32]) {
    let c = out.len();
    let untracked = c.saturating_sub(entries.len());
    let each = if untracked > 0 {
        dequantise(residual).exp() / untracked as f32
    } else {
        0.0
    };
    out.iter_mut().for_each(|o| *o = each);
    for e in entries {
        if let Some(o) = out.get_mut(usize::from(e.label)) {
            *o = dequantise(e.log_prob).exp();
        }
    }
    let sum: f32 = out.iter().sum();
    if sum > 0.0 {
        out.iter_mut().for_each(|o| *o /= sum);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn distribution(c: usize) -> impl Strategy<Value = Vec<f32>> {
        prop::collection::vec(0.001f32..1.0, c).prop_map(|v| {
            let s: f32 = v.iter().sum();
            v.into_iter().map(|x| x / s).collect()
        })
    }

    fn full_from(observations: &[Vec<f32>], c: usize) -> Vec<f32> {
        let mut post = vec![-(c as f32).ln(); c];
        let mut lq = vec![0.0; c];
        for o in observations {
            log_likelihood(o, 1e-3, &mut lq);
            update_full(&mut post, &lq);
        }
        post.iter().map(|l| l.exp()).collect()
    }

    proptest! {
        /// A uniform likelihood leaves the posterior unchanged (Full and TopK).
        #[test]
        fn uniform_likelihood_is_neutral(obs in distribution(6)) {
            let c = 6;
            let mut post = vec![-(c as f32).ln(); c];
            let mut lq = vec![0.0; c];
            log_likelihood(&obs, 1e-3, &mut lq);
            update_full(&mut post, &lq);
            let before = post.clone();
            log_likelihood(&vec![1.0 / c as f32; c], 1e-3, &mut lq);
            update_full(&mut post, &lq);
            for (a, b) in before.iter().zip(&post) {
                prop_assert!((a - b).abs() < 1e-5);
            }
            let mut entries = vec![TopKEntry::default(); 3];
            let mut residual = uniform_topk(3, c, &mut entries);
            update_topk(&mut entries, &mut residual, &obs, 1e-3);
            let mut before = vec![0.0; c];
            topk_distribution(&entries, residual, &mut before);
            update_topk(&mut entries, &mut residual, &vec![1.0 / c as f32; c], 1e-3);
            let mut after = vec![0.0; c];
            topk_distribution(&entries, residual, &mut after);
            for (a, b) in before.iter().zip(&after) {
                // Stored log-probabilities are quantised to 1/256 nat: ±0.4 % of each value.
                prop_assert!((a - b).abs() < 0.01 * a.max(*b) + 1e-4, "{:?} vs {:?}", before, after);
            }
        }

        /// The posterior sums to one (Full; TopK including its residual).
        #[test]
        fn posterior_sums_to_one(o1 in distribution(8), o2 in distribution(8)) {
            let p = full_from(&[o1.clone(), o2.clone()], 8);
            prop_assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-4);
            let mut entries = vec![TopKEntry::default(); 3];
            let mut residual = uniform_topk(3, 8, &mut entries);
            for o in [&o1, &o2] {
                update_topk(&mut entries, &mut residual, o, 1e-3);
            }
            let mass: f32 = entries.iter().map(|e| dequantise(e.log_prob).exp()).sum::<f32>() + dequantise(residual).exp();
            prop_assert!((mass - 1.0).abs() < 0.01, "{}", mass);
        }

        /// In Full mode the order of observations does not matter.
        #[test]
        fn order_does_not_matter(o1 in distribution(5), o2 in distribution(5), o3 in distribution(5)) {
            let a = full_from(&[o1.clone(), o2.clone(), o3.clone()], 5);
            let b = full_from(&[o3, o1, o2], 5);
            for (x, y) in a.iter().zip(&b) {
                prop_assert!((x - y).abs() < 1e-5);
            }
        }

        /// TopK(C) equals Full, to the quantisation of stored log-probabilities.
        #[test]
        fn topk_c_equals_full(obs in prop::collection::vec(distribution(6), 1..6)) {
            let full = full_from(&obs, 6);
            let mut entries = vec![TopKEntry::default(); 6];
            let mut residual = uniform_topk(6, 6, &mut entries);
            for o in &obs {
                update_topk(&mut entries, &mut residual, o, 1e-3);
            }
            let mut top = vec![0.0; 6];
            topk_distribution(&entries, residual, &mut top);
            for (x, y) in full.iter().zip(&top) {
                prop_assert!((x - y).abs() < 0.01, "{:?} vs {:?}", full, top);
            }
        }
    }

    /// Seeded posteriors (a few random Full updates from uniform) and quantised counts
    /// (some all zero) for `c` classes.
    fn posterior_and_counts(c: usize, seed: u64) -> (Vec<f32>, Vec<u8>) {
        let mut rng = pvmap_core::rng::Rng::new(seed);
        let mut post = vec![-(c as f32).ln(); c];
        let mut lq = vec![0.0; c];
        for _ in 0..3 {
            let p: Vec<f32> = (0..c).map(|_| (rng.uniform() as f32).powi(4)).collect();
            let total: f32 = p.iter().sum::<f32>().max(1e-6);
            let p: Vec<f32> = p.iter().map(|v| v / total).collect();
            log_likelihood(&p, 0.05, &mut lq);
            update_full(&mut post, &lq);
        }
        let counts = if seed % 5 == 0 {
            vec![0; c]
        } else {
            (0..c).map(|_| (rng.uniform() * 256.0) as u8).collect()
        };
        (post, counts)
    }

    /// The Full update from counts equals the reference (the counts' distribution, the floored
    /// log-likelihood and `update_full`) to 1e-4 nat, for 1 to 41 classes, whole chunks of
    /// eight, a tail, and all-zero counts.
    #[test]
    fn full_update_from_counts_equals_the_reference() {
        for c in 1..=41 {
            for seed in 0..6 {
                let (post, counts) = posterior_and_counts(c, seed * 131 + c as u64);
                let total: u32 = counts.iter().map(|&v| u32::from(v)).sum();
                let p: Vec<f32> = counts
                    .iter()
                    .map(|&v| {
                        if total == 0 {
                            1.0 / c as f32
                        } else {
                            f32::from(v) / total as f32
                        }
                    })
                    .collect();
                let mut expected = post.clone();
                let mut lq = vec![0.0; c];
                log_likelihood(&p, 0.1, &mut lq);
                update_full(&mut expected, &lq);
                let mut got = post.clone();
                update_full_counts(&mut got, &counts, 0.1);
                for (g, e) in got.iter().zip(&expected) {
                    assert!((g - e).abs() < 1e-4, "{c} classes, seed {seed}: {g} vs {e}");
                }
            }
        }
    }

    /// The AVX2 Full kernel equals the portable one bit for bit (where this CPU has AVX2),
    /// for 1 to 41 classes.
    #[test]
    fn full_kernels_agree_bit_for_bit() {
        #[cfg(target_arch = "x86_64")]
        {
            if crate::simd::avx2_to_compare().is_none() {
                return;
            }
            for c in 1..=41 {
                for seed in 0..10 {
                    let (post, counts) = posterior_and_counts(c, seed * 977 + c as u64);
                    let mut portable = post.clone();
                    update_full_counts_portable(&mut portable, &counts, 0.02);
                    let mut vector = post.clone();
                    #[allow(unsafe_code)]
                    // SAFETY: AVX2 was detected above.
                    unsafe {
                        update_full_counts_avx2(&mut vector, &counts, 0.02)
                    };
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&portable), bits(&vector), "{c} classes, seed {seed}");
                }
            }
        }
    }

    /// The TopK update equals a brute-force reference (every class scored in f64, the k best
    /// kept, the rest pooled) over runs of observations that mostly agree, so that voxels
    /// mature and the untracked classes stop competing (the update then skips them): the
    /// same labels, log-probabilities within two quantisation steps.
    #[test]
    fn topk_counts_equal_a_brute_force_reference() {
        let (c, k, floor) = (38usize, 4usize, 0.1f32);
        let mut rng = pvmap_core::rng::Rng::new(0x5EED_70BC);
        for run in 0..200 {
            let peak = (rng.uniform() * c as f64) as usize % c;
            let mut entries = vec![TopKEntry::default(); k];
            let mut residual = uniform_topk(k, c, &mut entries);
            for step in 0..12 {
                let label = if rng.uniform() < 0.8 {
                    peak
                } else {
                    (rng.uniform() * c as f64) as usize % c
                };
                let mut p = vec![0.3 / (c - 1) as f64; c];
                p[label] = 0.7;
                if run % 2 == 1 {
                    p.iter_mut().for_each(|v| *v *= 0.5 + rng.uniform());
                }
                let sum: f64 = p.iter().sum();
                let counts: Vec<u8> = p.iter().map(|v| (v / sum * 255.0 + 0.5) as u8).collect();
                // Reference from the stored state.
                let untracked = (c - k) as f64;
                let each = f64::from(dequantise(residual)).exp() / untracked;
                let total: f64 = counts.iter().map(|&v| f64::from(v)).sum();
                let q = |j: usize| {
                    (1.0 - f64::from(floor)) * f64::from(counts[j]) / total
                        + f64::from(floor) / c as f64
                };
                let mut mass: Vec<(f64, usize)> = (0..c)
                    .map(|j| {
                        let prior = entries
                            .iter()
                            .find(|e| usize::from(e.label) == j)
                            .map_or(each, |e| f64::from(dequantise(e.log_prob)).exp());
                        (prior * q(j), j)
                    })
                    .collect();
                let z: f64 = mass.iter().map(|m| m.0).sum();
                mass.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
                update_topk_counts(&mut entries, &mut residual, &counts, floor);
                let gap = mass[k - 1].0 / mass[k].0;
                for (e, m) in entries.iter().zip(&mass) {
                    let expected = (m.0 / z).ln().max(f64::from(LOG_PROB_MIN));
                    let got = f64::from(dequantise(e.log_prob));
                    assert!(
                        (got - expected).abs() < 2.0 / f64::from(LOG_PROB_SCALE) + 1e-3,
                        "run {run} step {step}: {got} vs {expected}"
                    );
                    // Labels agree unless two classes are within rounding of each other.
                    if gap > 1.01 {
                        assert_eq!(usize::from(e.label), m.1, "run {run} step {step}");
                    }
                }
                let rest: f64 = mass[k..].iter().map(|m| m.0).sum::<f64>() / z;
                let got_rest = f64::from(dequantise(residual));
                // The residual is 1 − kept/total in f32 (floored at 1e-7): exact enough where
                // it is not tiny, and tiny where it is.
                if rest > 1e-5 {
                    assert!(
                        (got_rest - rest.ln()).abs() < 0.01 + 3e-7 / rest,
                        "run {run} step {step}: residual {got_rest} vs {}",
                        rest.ln()
                    );
                } else if rest < 1e-8 {
                    assert!(got_rest < -13.0, "run {run} step {step}: {got_rest}");
                }
            }
        }
    }

    /// The TopK update on AVX2 (the vector selection of untracked candidates) gives the same
    /// entries and residual as the portable search, bit for bit, over runs of observations
    /// with flat tails, ties, zero counts and peaks, for k from 1 to 8 and up to 100 classes
    /// (past 64 the vector path stands aside).
    #[test]
    fn topk_vector_selection_equals_the_search() {
        let Some(avx2) = crate::simd::avx2_to_compare() else {
            return;
        };
        let mut rng = pvmap_core::rng::Rng::new(0x70B_4A1);
        let mut below = |n: usize| (rng.uniform() * n as f64) as usize % n;
        for c in [2usize, 5, 8, 38, 63, 64, 65, 100] {
            for k in [1usize, 2, 4, 8].into_iter().filter(|&k| k < c) {
                let constants = TopKConstants::new(k, c, 0.1);
                for run in 0..60 {
                    let mut a = vec![TopKEntry::default(); k];
                    let mut ra = uniform_topk(k, c, &mut a);
                    let mut b = a.clone();
                    let mut rb = ra;
                    let peak = below(c);
                    for step in 0..10 {
                        let floor = [0u8, 1, 2, 3][below(4)];
                        let mut counts: Vec<u8> = (0..c)
                            .map(|_| {
                                if below(3) == 0 {
                                    floor + below(3) as u8
                                } else {
                                    floor
                                }
                            })
                            .collect();
                        if below(5) > 0 {
                            counts[peak] = 150 + below(100) as u8;
                        } else {
                            counts[below(c)] = below(256) as u8;
                        }
                        update_topk_counts_with(Portable, &mut a, &mut ra, &counts, constants);
                        update_topk_counts_with(avx2, &mut b, &mut rb, &counts, constants);
                        assert_eq!(a, b, "c {c} k {k} run {run} step {step}: {counts:?}");
                        assert_eq!(ra, rb, "c {c} k {k} run {run} step {step}");
                    }
                }
            }
        }
    }

    /// The word-at-a-time count helpers equal plain loops over bytes: the sum over every
    /// length up to 41 and past the 128-word flush of its 16-bit lanes (all 255s), and the
    /// counts above each threshold (negative, fractional, every integer up to 255).
    #[test]
    fn count_helpers_equal_plain_loops() {
        let mut rng = pvmap_core::rng::Rng::new(0xC0_0075);
        for len in (0..=41).chain([1023, 1024, 1025, 4000]) {
            let counts: Vec<u8> = (0..len)
                .map(|i| {
                    if len > 41 {
                        255
                    } else if i % 3 == 0 {
                        (rng.uniform() * 256.0) as u8
                    } else {
                        (rng.uniform() * 6.0) as u8
                    }
                })
                .collect();
            let plain: u32 = counts.iter().map(|&c| u32::from(c)).sum();
            assert_eq!(count_sum(&counts), plain, "length {len}");
            if len > 41 {
                continue;
            }
            let thresholds = [-1.0f32, -0.5, 0.5, 2.5, 127.5, 254.5, 255.0, 300.0]
                .into_iter()
                .chain((0..=255).map(|t| t as f32));
            for t in thresholds {
                let mut seen = Vec::new();
                u8::for_each_above(&counts, t, |j, v| seen.push((j, v)));
                let expected: Vec<(usize, u8)> = counts
                    .iter()
                    .copied()
                    .enumerate()
                    .filter(|&(_, v)| f32::from(v) > t)
                    .collect();
                assert_eq!(seen, expected, "length {len}, threshold {t}");
            }
        }
    }

    /// The fast ln and exp agree with the standard library over the ranges fusion uses.
    #[test]
    fn fast_math_accuracy() {
        let mut x = 1e-6f32;
        while x < 1e3 {
            assert!(
                (fast_ln(x) - x.ln()).abs() < 1e-4,
                "ln {x}: {} vs {}",
                fast_ln(x),
                x.ln()
            );
            x *= 1.013;
        }
        let mut y = -87.0f32;
        while y <= 0.0 {
            let rel = (fast_exp(y) - y.exp()).abs() / y.exp();
            assert!(rel < 5e-5, "exp {y}: {} vs {}", fast_exp(y), y.exp());
            y += 0.0173;
        }
    }

    /// No class reaches zero, however many contrary observations arrive.
    #[test]
    fn floor_keeps_every_class_alive() {
        let mut post = vec![-(3f32).ln(); 3];
        let mut lq = vec![0.0; 3];
        for _ in 0..10_000 {
            log_likelihood(&[1.0, 0.0, 0.0], 1e-3, &mut lq);
            update_full(&mut post, &lq);
        }
        assert!(post.iter().all(|l| l.is_finite() && *l >= LOG_PROB_MIN));
        assert!(post[0] > -1e-3);
    }
}
