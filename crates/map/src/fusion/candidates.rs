//! Which untracked classes the TopK update looks at: the observation's values above a
//! threshold (eight counts at a time in a `u64`), or the k largest counts by AVX2 rounds of a
//! horizontal maximum.

use pvmap_core::cpu::Simd;

use super::TopKEntry;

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
pub(super) fn top_counts<S: Simd>(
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
