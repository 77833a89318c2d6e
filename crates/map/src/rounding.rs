//! Rounding on floats without float-to-integer conversions, for the map's hot loops.
//!
//! Rust saturates `f32 as i32` (NaN to 0, out of range to the limits), which costs several
//! instructions and keeps a loop of such conversions scalar; `f32::round` and `f32::floor` are
//! libm calls on x86-64 without SSE4.1. These helpers are plain float and bit arithmetic, so
//! loops of them vectorise, and they are exact in the ranges stated.

/// 1.5 · 2²³: for |x| < 2²², `(x + MAGIC) − MAGIC` is `x` rounded to the nearest integer (ties
/// to even), and an integer `n` in `[0, 2²²)` sits in the low 22 mantissa bits of `n + MAGIC`.
pub(crate) const MAGIC: f32 = 12_582_912.0;

/// `⌊x⌋` for |x| < 2²², as a float.
#[inline(always)]
pub(crate) fn floor_small(x: f32) -> f32 {
    let nearest = (x + MAGIC) - MAGIC;
    if nearest > x {
        nearest - 1.0
    } else {
        nearest
    }
}

/// The integer value of `n`, an integral float in `[0, 2²²)`.
#[inline(always)]
pub(crate) fn small_integer(n: f32) -> u32 {
    (n + MAGIC).to_bits() & 0x3F_FFFF
}

/// `x` rounded half away from zero, as `f32::round` does, for |x| < 2³¹: the truncating
/// conversion of |x| + 0.5, with the sign put back.
#[inline(always)]
pub(crate) fn round_half_away(x: f32) -> f32 {
    ((x.abs() + 0.5) as i32 as f32).copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each helper equals the standard library's rounding over a sweep of both signs,
    /// integers and halves, out to the edge of its range.
    #[test]
    fn helpers_equal_std_rounding() {
        let mut x = -5000.0f32;
        while x < 5000.0 {
            for v in [x, x.floor(), x.floor() + 0.5, 4_194_300.0 + x.fract().abs()] {
                assert_eq!(floor_small(v), v.floor(), "{v}");
                assert_eq!(round_half_away(v), v.round(), "{v}");
                let n = v.abs().floor();
                assert_eq!(small_integer(n), n as u32, "{v}");
            }
            x += 0.0371;
        }
    }
}
