//! The output stage every segmenter shares: scores made per-pixel probabilities.
//!
//! [`softmax_pixels`] is the one softmax of pvmap's engines (the ONNX engine's `Softmax`
//! operator and its logits cards, the Pixel-Voxel network's scores): the maximum and the sum
//! of each pixel run over 16 partial lanes, so the compiler vectorises the reductions, and the
//! exponential is a branch-free polynomial ([`exp_nonpositive`], relative error below 1e-6).
//! [`ProbabilityImage::from_logits`](crate::ProbabilityImage::from_logits) wraps it: scores in,
//! a checked probability image out, in the same buffer.

use rayon::prelude::*;

/// `e^x` for `x ≤ 0` (softmax inputs after subtracting the maximum), branch-free so loops of
/// it vectorise: `x = k ln 2 + r`, `|r| ≤ ln 2 / 2`, `e^r` by its degree-6 Taylor polynomial
/// (truncation below 2e-7 there), times `2^k` built from the exponent bits. Below −87 it
/// returns 0 (`e^-87 ≈ 1.6e-38`, where `f32` turns subnormal).
#[inline(always)]
pub fn exp_nonpositive(x_in: f32) -> f32 {
    let x = x_in.max(-87.0);
    // Round to nearest by adding and subtracting 1.5 · 2^23 (plain float arithmetic, so it
    // vectorises where `f32::round` would be a call).
    const ROUND: f32 = 12_582_912.0;
    let k = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    // Cody–Waite: ln 2 in two parts, the first exact in few bits, so `k · LN2_HI` is exact
    // and the reduction loses nothing for large `k`.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = f32::from_bits(((k as i32 + 127).max(0) as u32) << 23);
    // A select, not a branch: it compiles to a blend.
    if x_in < -87.0 {
        0.0
    } else {
        p * scale
    }
}

pvmap_core::multiversion! {
    /// Softmax of each `c`-value pixel of a block; `false` where some pixel's scores were not
    /// all finite (its values are then NaN or infinite).
    fn softmax_block(block: &mut [f32], c: usize) -> bool {
        // Max and sum over 16 lanes of partial results, so the compiler can vectorise the
        // reductions (a single running `f32` would fix the order of additions).
        const L: usize = 16;
        let mut finite = true;
        for px in block.chunks_exact_mut(c) {
            let mut lanes = [f32::NEG_INFINITY; L];
            let mut chunks = px.chunks_exact(L);
            for ch in &mut chunks {
                for (m, &v) in lanes.iter_mut().zip(ch) {
                    *m = m.max(v);
                }
            }
            let mut max = chunks.remainder().iter().copied().fold(f32::NEG_INFINITY, f32::max);
            max = lanes.iter().copied().fold(max, f32::max);
            let mut bad = false;
            for &v in px.iter() {
                bad |= !v.is_finite();
            }
            px.iter_mut().for_each(|v| *v = exp_nonpositive(*v - max));
            let mut sums = [0.0f32; L];
            let mut chunks = px.chunks_exact(L);
            for ch in &mut chunks {
                for (s, &v) in sums.iter_mut().zip(ch) {
                    *s += v;
                }
            }
            let sum = sums.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>();
            // `f32::max` skips NaN and the exponential clamps it, so the scores were checked
            // for NaN and infinities directly, above.
            finite &= !bad && max.is_finite() && sum.is_finite();
            let inv = 1.0 / sum;
            px.iter_mut().for_each(|v| *v *= inv);
        }
        finite
    }
}

/// Per-pixel softmax over `c` channels (pixel-major: each pixel's `c` values together), in
/// place and in parallel; `false` where some pixel's scores were not all finite.
pub fn softmax_pixels(data: &mut [f32], c: usize) -> bool {
    if c == 0 {
        return true;
    }
    data.par_chunks_mut(c * 256)
        .map(|block| softmax_block(block, c))
        .reduce(|| true, |a, b| a && b)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The polynomial exponential is within 1e-6 relative of `f32::exp` over its range, exact
    /// at 0, zero below −87; a NaN score is reported.
    #[test]
    fn fast_exp_matches_std() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let (a, b) = (f64::from(exp_nonpositive(x)), f64::from(x.exp()));
            worst = worst.max((a - b).abs() / b.max(f64::MIN_POSITIVE));
        }
        assert!(worst < 1e-6, "relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-200.0), 0.0);
        let mut v = vec![0.0, f32::NAN, 1.0];
        assert!(!softmax_pixels(&mut v, 3));
    }

    /// Against the textbook softmax in f64 (max subtracted, exp, normalised) for 1 to 40
    /// classes: within 2e-6 of each probability, every pixel summing to one.
    #[test]
    fn softmax_equals_the_textbook_definition() {
        let mut seed = 0x2545_F491_4F6C_DD1Du64;
        for c in 1..=40usize {
            let scores: Vec<f32> = (0..c * 37)
                .map(|_| {
                    seed ^= seed << 13;
                    seed ^= seed >> 7;
                    seed ^= seed << 17;
                    ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 30.0
                })
                .collect();
            let mut p = scores.clone();
            assert!(softmax_pixels(&mut p, c));
            for (s, q) in scores.chunks_exact(c).zip(p.chunks_exact(c)) {
                let m = s
                    .iter()
                    .fold(f64::NEG_INFINITY, |m, &v| m.max(f64::from(v)));
                let e: Vec<f64> = s.iter().map(|&v| (f64::from(v) - m).exp()).collect();
                let total: f64 = e.iter().sum();
                for (a, b) in q.iter().zip(&e) {
                    assert!((f64::from(*a) - b / total).abs() < 2e-6, "{c} classes");
                }
                assert!((q.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            }
        }
    }
}
