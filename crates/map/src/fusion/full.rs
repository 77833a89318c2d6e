//! The Full update from a cell's counts: an eight-lane portable loop and an AVX2 kernel that
//! give the same bits.

#[cfg(test)]
use pvmap_core::cpu::Portable;
use pvmap_core::cpu::Simd;

#[cfg(target_arch = "x86_64")]
use super::fastmath::{fast_exp_avx2, fast_ln_avx2, lanes};
use super::{count_sum, fast_exp, fast_ln, LOG_PROB_MIN};

/// Full update from counts (see `update_topk_counts`): `posterior += log q`, normalised,
/// clamped at [`LOG_PROB_MIN`]; the same arithmetic as [`log_likelihood`](super::log_likelihood) on
/// [`crate::Observation::distribution`] followed by [`update_full`](super::update_full), over eight-wide lanes.
///
/// The normaliser sums `exp(post − max)` in eight lanes: class `i` of the whole chunks of
/// eight in lane `i mod 8`, and the last `C mod 8` classes in the last lanes (where `C ≥ 8`,
/// as the last eight classes would fall in a vector; the first lanes where `C < 8`).
///
/// Runs the AVX2 kernel where the CPU has it (the same result).
#[cfg(test)]
pub(crate) fn update_full_counts(posterior: &mut [f32], counts: &[u8], floor: f32) {
    match crate::simd::avx2() {
        Some(avx2) => update_full_counts_on(avx2, posterior, counts, floor),
        None => update_full_counts_on(Portable, posterior, counts, floor),
    }
}

/// `update_full_counts` on the AVX2 kernel where `simd` proves this CPU has it (the block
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

/// `update_full_counts` on the baseline instruction set.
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

/// `update_full_counts` on 256-bit vectors: the same IEEE operations lane for lane (the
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
