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
//!
//! | file | holds |
//! |---|---|
//! | `mod.rs` | the update law on probabilities ([`log_likelihood`], [`update_full`]), the sums both updates share |
//! | `fastmath` | `fast_ln` and `fast_exp` (polynomials that vectorise, to 1e-4 nat and 2e-5) and their AVX2 lanes |
//! | `full` | the Full update from a cell's counts (what the map fuses): the portable eight-lane loop and the AVX2 kernel, bit for bit alike |
//! | `topk` | the TopK storage: [`TopKEntry`], quantisation, the prior, the update and its candidate arrays |
//! | `candidates` | how the TopK update finds untracked classes that can compete: eight counts a `u64`, or AVX2 rounds of a maximum |

mod candidates;
mod fastmath;
mod full;
mod topk;

pub(crate) use fastmath::{fast_exp, fast_ln};
#[cfg(test)]
pub(crate) use full::update_full_counts;
pub(crate) use full::update_full_counts_on;
#[cfg(test)]
pub(crate) use topk::update_topk_counts;
pub use topk::{dequantise, quantise, topk_distribution, uniform_topk, update_topk, TopKEntry};
pub(crate) use topk::{update_topk_counts_with, TopKConstants};

/// Quantisation of stored log-probabilities: 1/256 nat per unit.
pub const LOG_PROB_SCALE: f32 = 256.0;
/// Smallest stored log-probability, nats (the i16 range at [`LOG_PROB_SCALE`] reaches −128).
pub const LOG_PROB_MIN: f32 = -120.0;

/// The largest k a TopK map may track.
pub const MAX_TOPK: usize = 64;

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
pub(crate) fn log_sum_exp(values: impl Iterator<Item = f32> + Clone) -> f32 {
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

#[cfg(test)]
mod tests;
