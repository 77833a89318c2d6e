//! `fast_ln` and `fast_exp`: the logarithm and exponential of the label update, as
//! polynomials written so that loops of them vectorise, and the same steps on AVX2 lanes.

use crate::rounding;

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
pub(crate) fn fast_ln(x: f32) -> f32 {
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
pub(crate) fn fast_exp(x: f32) -> f32 {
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

/// The eight lanes of a vector.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) fn lanes(v: std::arch::x86_64::__m256) -> [f32; 8] {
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
pub(super) fn fast_ln_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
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
pub(super) fn fast_exp_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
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
