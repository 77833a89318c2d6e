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

use crate::rounding;

/// Quantisation of stored log-probabilities: 1/256 nat per unit.
pub const LOG_PROB_SCALE: f32 = 256.0;
/// Smallest stored log-probability, nats (the i16 range at [`LOG_PROB_SCALE`] reaches −128).
pub const LOG_PROB_MIN: f32 = -120.0;

/// `ln x` for positive normal `x`, to 1e-4 absolute: exponent bits plus a polynomial for the
/// mantissa (least-squares fit, error 3e-7). Four times faster than `f32::ln`, and far finer than the 1/256-nat storage step.
#[inline(always)]
pub fn fast_ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let exponent = ((bits >> 23) & 0xFF) as i32 - 127;
    let m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000); // mantissa in [1, 2)
                                                                // log2(m) on [1, 2): minimax polynomial in (m − 1).
    let t = m - 1.0;
    let log2_m = t
        * (1.442_664
            + t * (-0.720_515_5
                + t * (0.473_113_3
                    + t * (-0.324_616_4
                        + t * (0.192_385_1 + t * (-0.078_158_2 + t * 0.015_127_9))))));
    (exponent as f32 + log2_m) * std::f32::consts::LN_2
}

/// `e^x` for `x` in about `[−87, 0]`, to 2e-5 relative: `2^(x log2 e)` split into integer and
/// fractional parts.
///
/// Written without float-to-integer conversions, so that a loop of it vectorises (the
/// crate's magic-number rounding).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    let y = (x * std::f32::consts::LOG2_E).max(-126.0);
    let i = rounding::floor_small(y);
    let f = y - i;
    // 2^f on [0, 1).
    let p = 0.999_999_9
        + f * (0.693_154_6
            + f * (0.240_140_8 + f * (0.055_863_3 + f * (0.008_946_2 + f * 0.001_895_1))));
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
/// largest `p`.
pub fn update_topk(entries: &mut [TopKEntry], residual: &mut i16, p: &[f32], floor: f32) {
    let constants = TopKConstants::new(entries.len(), p.len(), floor);
    let total = lane_sum(p);
    topk_dispatch(entries, residual, p, 1.0, total, constants);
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
    update_topk_counts_with(entries, residual, counts, constants);
}

/// [`update_topk_counts`] with the map's constants computed beforehand.
#[inline(always)]
pub(crate) fn update_topk_counts_with(
    entries: &mut [TopKEntry],
    residual: &mut i16,
    counts: &[u8],
    constants: TopKConstants,
) {
    let total: u32 = counts.iter().map(|&c| u32::from(c)).sum();
    if total == 0 {
        let c = counts.len().max(1);
        let uniform = vec![1.0 / c as f32; c];
        return update_topk(entries, residual, &uniform, constants.floor);
    }
    let scale = 1.0 / total as f32;
    topk_dispatch(
        entries,
        residual,
        counts,
        scale,
        total as f32 * scale,
        constants,
    );
}

/// Full update from counts (see [`update_topk_counts`]): `posterior += log q`, normalised,
/// clamped at [`LOG_PROB_MIN`]; the same arithmetic as [`log_likelihood`] on
/// [`crate::Observation::distribution`] followed by [`update_full`], in one pass over
/// eight-wide lanes.
#[inline(always)]
pub fn update_full_counts(posterior: &mut [f32], counts: &[u8], floor: f32) {
    let c = counts.len();
    let total: u32 = counts.iter().map(|&v| u32::from(v)).sum();
    let (scale, fill) = if total == 0 {
        (0.0, 1.0 / c as f32)
    } else {
        (1.0 / total as f32, 0.0)
    };
    let uniform = floor / c as f32;
    let keep = 1.0 - floor;
    // posterior += log q, tracking the maximum per lane.
    let mut max = [f32::NEG_INFINITY; 8];
    let mut post8 = posterior.chunks_exact_mut(8);
    let mut counts8 = counts.chunks_exact(8);
    for (post, cnt) in (&mut post8).zip(&mut counts8) {
        let mut x = [0.0f32; 8];
        x.copy_from_slice(post);
        for k in 0..8 {
            let p = f32::from(cnt[k]) * scale + fill;
            x[k] += fast_ln(keep * p + uniform);
            max[k] = max[k].max(x[k]);
        }
        post.copy_from_slice(&x);
    }
    let mut tail_max = f32::NEG_INFINITY;
    for (post, &cnt) in post8.into_remainder().iter_mut().zip(counts8.remainder()) {
        let p = f32::from(cnt) * scale + fill;
        *post += fast_ln(keep * p + uniform);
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
    let tail: f32 = post8.remainder().iter().map(|&v| fast_exp(v - max)).sum();
    let z = max
        + fast_ln(
            ((sum[0] + sum[4]) + (sum[1] + sum[5]))
                + ((sum[2] + sum[6]) + (sum[3] + sum[7]))
                + tail,
        );
    for v in posterior.iter_mut() {
        *v = (*v - z).max(LOG_PROB_MIN);
    }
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

/// Small k on candidate arrays sized for it (the common TopK(4) works on 8 candidates, not
/// 128).
#[inline(always)]
fn topk_dispatch<V: Copy + PartialOrd + Into<f32>>(
    entries: &mut [TopKEntry],
    residual: &mut i16,
    values: &[V],
    scale: f32,
    sum_p: f32,
    constants: TopKConstants,
) {
    if entries.len() <= 4 {
        topk_core::<V, 8>(entries, residual, values, scale, sum_p, constants);
    } else if entries.len() <= 8 {
        topk_core::<V, 16>(entries, residual, values, scale, sum_p, constants);
    } else {
        topk_core::<V, { 2 * MAX_TOPK }>(entries, residual, values, scale, sum_p, constants);
    }
}

/// The TopK update on `p_j = values_j · scale` with `Σ p = sum_p`; `CAP ≥ 2k` candidates.
///
/// The logarithms and exponentials of the (at most 2k) candidates run as whole arrays, which
/// the compiler vectorises, and each candidate's exponential serves both the normaliser and
/// the kept mass.
#[inline(always)]
fn topk_core<V: Copy + PartialOrd + Into<f32>, const CAP: usize>(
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
    if untracked > 0 {
        // The k largest values among untracked classes (ties: lower id), by insertion.
        let mut best_v = [values[0]; CAP];
        let mut best_l = [0u16; CAP];
        let mut filled = 0;
        let tracked = &entries[..k];
        for (j, &v) in values.iter().enumerate() {
            if filled == k && v <= best_v[k - 1] {
                continue;
            }
            if tracked.iter().any(|e| usize::from(e.label) == j) {
                continue;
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
        }
        for i in 0..filled {
            q[n] = q_of(best_v[i]);
            prior[n] = log_each_untracked;
            label[n] = best_l[i];
            n += 1;
        }
    }
    // Scores log P + log q, as one array.
    let mut score = [0.0f32; CAP];
    for i in 0..CAP {
        score[i] = prior[i] + fast_ln(q[i]);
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
