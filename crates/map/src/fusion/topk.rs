//! The TopK storage: the `k` most probable classes with quantised log-probabilities and the
//! residual mass, its prior, and its update.

use pvmap_core::cpu::{Portable, Simd};

use super::candidates::{top_counts, Observed};
use super::{count_sum, fast_exp, fast_ln, lane_sum, LOG_PROB_MIN, LOG_PROB_SCALE, MAX_TOPK};
use crate::rounding;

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
#[cfg(test)]
pub(crate) fn update_topk_counts(
    entries: &mut [TopKEntry],
    residual: &mut i16,
    counts: &[u8],
    floor: f32,
) {
    let constants = TopKConstants::new(entries.len(), counts.len(), floor);
    update_topk_counts_with(Portable, entries, residual, counts, constants);
}

/// `update_topk_counts` with the map's constants computed beforehand; on AVX2 where `simd`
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
