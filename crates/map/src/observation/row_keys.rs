//! The packed cell keys of a row of pixels, eight at a time on AVX2.

use super::INVALID;
use crate::table;

/// What a row's keys depend on beyond its pixels.
#[derive(Clone, Copy)]
pub(super) struct KeyRange {
    pub(super) ray_y: f32,
    pub(super) inv_cell: f32,
    pub(super) min_depth_m: f32,
    pub(super) max_depth_m: f32,
    pub(super) limit_m: f32,
}

/// The packed keys of a contiguous row's pixels (`INVALID` where the depth is not valid), eight
/// at a time, for as many whole eights as `keys`, `row` and `ray_x` hold; returns how many
/// pixels it did and whether a valid one lies beyond `limit_m`. The same values as the
/// portable loop: `⌊x⌋` is exact in both (`floor_small` and `vroundps`), and the fields are
/// small integers either way.
///
/// # Safety
/// The CPU must have AVX2 (an [`Avx2`] token).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code)]
pub(super) unsafe fn row_keys_avx2(
    keys: &mut [u64],
    row: &[f32],
    ray_x: &[f32],
    range: KeyRange,
) -> (usize, u32) {
    use std::arch::x86_64::*;
    let n = keys.len().min(row.len()).min(ray_x.len()) / 8 * 8;
    let inv = _mm256_set1_ps(range.inv_cell);
    let ray_y = _mm256_set1_ps(range.ray_y);
    let (lo, hi) = (
        _mm256_set1_ps(range.min_depth_m),
        _mm256_set1_ps(range.max_depth_m),
    );
    let (zero, inf) = (_mm256_setzero_ps(), _mm256_set1_ps(f32::INFINITY));
    let limit = _mm256_set1_ps(range.limit_m);
    let offset = _mm256_set1_ps(table::LIMIT as f32);
    let invalid = _mm256_set1_epi64x(INVALID as i64);
    let mut beyond = 0;
    for i in (0..n).step_by(8) {
        // SAFETY: eight floats from `i + 8 ≤ n`, within `row` and `ray_x`.
        let (d, rx) = unsafe {
            (
                _mm256_loadu_ps(row.as_ptr().add(i)),
                _mm256_loadu_ps(ray_x.as_ptr().add(i)),
            )
        };
        // `is_valid_depth(d) && d >= min && d <= max`, false for NaN as each comparison is.
        let valid = _mm256_and_ps(
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(d, zero),
                _mm256_cmp_ps::<_CMP_LT_OQ>(d, inf),
            ),
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(d, lo),
                _mm256_cmp_ps::<_CMP_LE_OQ>(d, hi),
            ),
        );
        let far = _mm256_and_ps(valid, _mm256_cmp_ps::<_CMP_GT_OQ>(d, limit));
        beyond |= _mm256_movemask_ps(far) as u32;
        let field = |x: __m256| {
            _mm256_cvttps_epi32(_mm256_add_ps(
                _mm256_round_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(x),
                offset,
            ))
        };
        let x = field(_mm256_mul_ps(_mm256_mul_ps(rx, d), inv));
        let y = field(_mm256_mul_ps(_mm256_mul_ps(ray_y, d), inv));
        let z = field(_mm256_mul_ps(d, inv));
        let valid = _mm256_castps_si256(valid);
        for half in 0..2 {
            let (xh, yh, zh, vh) = if half == 0 {
                (
                    _mm256_castsi256_si128(x),
                    _mm256_castsi256_si128(y),
                    _mm256_castsi256_si128(z),
                    _mm256_castsi256_si128(valid),
                )
            } else {
                (
                    _mm256_extracti128_si256::<1>(x),
                    _mm256_extracti128_si256::<1>(y),
                    _mm256_extracti128_si256::<1>(z),
                    _mm256_extracti128_si256::<1>(valid),
                )
            };
            let packed = _mm256_or_si256(
                _mm256_or_si256(
                    _mm256_cvtepu32_epi64(xh),
                    _mm256_slli_epi64::<21>(_mm256_cvtepu32_epi64(yh)),
                ),
                _mm256_slli_epi64::<42>(_mm256_cvtepu32_epi64(zh)),
            );
            let key = _mm256_blendv_epi8(invalid, packed, _mm256_cvtepi32_epi64(vh));
            // SAFETY: four keys from `i + 4 · half + 4 ≤ n`, within `keys`.
            unsafe {
                _mm256_storeu_si256(keys.as_mut_ptr().add(i + 4 * half) as *mut __m256i, key)
            };
        }
    }
    (n, u32::from(beyond != 0))
}
