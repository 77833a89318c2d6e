//! Trajectory evaluation: absolute trajectory error (ATE) after a least-squares alignment, and
//! relative pose error (RPE) over a fixed frame delta — the metrics of the TUM RGB-D benchmark,
//! computed as `evo` computes them (`evo_ape tum GT EST -a [-s]`, `evo_rpe … --delta N
//! --delta_unit f`).
//!
//! Association: every estimated pose is paired with the ground-truth pose nearest in time,
//! within `max_difference_s` (evo's default 0.01 s), each ground-truth pose used once.

use nalgebra::Point3;
use pvmap_core::Trajectory;

use crate::align::{umeyama, Similarity};
use crate::error::{Result, SlamError};
use crate::lie::Se3;

/// Summary statistics of a set of errors (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorStats {
    /// Root mean square.
    pub rmse: f64,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// Largest.
    pub max: f64,
    /// Number of errors.
    pub count: usize,
}

fn stats(mut errors: Vec<f64>) -> ErrorStats {
    let n = errors.len().max(1) as f64;
    let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let mean = errors.iter().sum::<f64>() / n;
    errors.sort_by(f64::total_cmp);
    let median = match errors.len() {
        0 => 0.0,
        k if k % 2 == 1 => errors[k / 2],
        k => 0.5 * (errors[k / 2 - 1] + errors[k / 2]),
    };
    ErrorStats {
        rmse,
        mean,
        median,
        max: errors.last().copied().unwrap_or(0.0),
        count: errors.len(),
    }
}

/// Pairs of (ground truth, estimate) poses associated by nearest timestamp.
pub fn associate(
    ground_truth: &Trajectory,
    estimate: &Trajectory,
    max_difference_s: f64,
) -> Vec<(Se3, Se3)> {
    let mut used = vec![false; ground_truth.len()];
    let gt = ground_truth.poses();
    let mut pairs = Vec::new();
    for e in estimate.poses() {
        let next = gt.partition_point(|g| g.timestamp_s < e.timestamp_s);
        let best = [next.checked_sub(1), Some(next)]
            .into_iter()
            .flatten()
            .filter(|&i| i < gt.len() && !used[i])
            .map(|i| (i, (gt[i].timestamp_s - e.timestamp_s).abs()))
            .filter(|(_, d)| *d <= max_difference_s)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, _)) = best {
            used[i] = true;
            pairs.push((gt[i].world_from_camera, e.world_from_camera));
        }
    }
    pairs
}

/// ATE: translational error of each associated pose after aligning the estimate to the ground
/// truth (rigid, or similarity with `with_scale` for monocular estimates). Returns the
/// statistics and the alignment.
pub fn absolute_trajectory_error(
    pairs: &[(Se3, Se3)],
    with_scale: bool,
) -> Result<(ErrorStats, Similarity)> {
    let gt: Vec<Point3<f64>> = pairs
        .iter()
        .map(|(g, _)| Point3::from(g.translation.vector))
        .collect();
    let est: Vec<Point3<f64>> = pairs
        .iter()
        .map(|(_, e)| Point3::from(e.translation.vector))
        .collect();
    let align = umeyama(&est, &gt, with_scale).ok_or_else(|| {
        SlamError::Graph(format!(
            "cannot align {} associated poses (need 3 not collinear)",
            pairs.len()
        ))
    })?;
    Ok((stats(aligned_errors(pairs, &align)), align))
}

/// The translational error of each associated pose after `align` (as
/// [`absolute_trajectory_error`] measures it), in the order of `pairs`.
pub fn aligned_errors(pairs: &[(Se3, Se3)], align: &Similarity) -> Vec<f64> {
    pairs
        .iter()
        .map(|(g, e)| {
            (align.apply(&Point3::from(e.translation.vector)) - Point3::from(g.translation.vector))
                .norm()
        })
        .collect()
}

/// RPE (translation part): `‖trans((G_i⁻¹ G_{i+δ})⁻¹ (E_i⁻¹ E_{i+δ}))‖` over associated pairs
/// `δ` apart.
pub fn relative_pose_error(pairs: &[(Se3, Se3)], delta: usize) -> Result<ErrorStats> {
    if delta == 0 || pairs.len() <= delta {
        return Err(SlamError::Graph(format!(
            "RPE over {delta} frames needs more than {delta} associated poses"
        )));
    }
    let errors = (0..pairs.len() - delta)
        .map(|i| {
            let (g0, e0) = pairs[i];
            let (g1, e1) = pairs[i + delta];
            let error = (g0.inverse() * g1).inverse() * (e0.inverse() * e1);
            error.translation.vector.norm()
        })
        .collect();
    Ok(stats(errors))
}
