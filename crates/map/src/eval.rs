//! 3D evaluation of a map against a labelled ground-truth cloud.
//!
//! - **Semantics**: every ground-truth point takes the label of the map voxel holding it, or of
//!   the nearest voxel centre within one voxel around it; a point with no voxel that near counts
//!   as predicted void (a miss). Per-class IoU and mIoU over the confusion matrix.
//!   The same confusion restricted to the points that have such a voxel measures how well
//!   what was mapped is labelled, leaving coverage to completeness.
//! - **Accuracy**: mean distance from each voxel's mean position to the nearest ground-truth
//!   point (searched within [`SEARCH_RADIUS_VOXELS`] voxels; farther voxels count at that radius).
//! - **Completeness**: the fraction of ground-truth points with a voxel within one voxel.

use rustc_hash::FxHashMap as HashMap;

use nalgebra::Point3;
use pvmap_core::PointCloud;
use pvmap_semantics::ConfusionMatrix;
use rayon::prelude::*;

use crate::error::{MapError, Result};
use crate::map::SemanticVoxelMap;

/// How far accuracy searches for a ground-truth point, in voxels.
pub const SEARCH_RADIUS_VOXELS: i64 = 3;

/// The figures of a 3D evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation3d {
    /// Ground truth (rows) against map labels (columns), over ground-truth points.
    pub confusion: ConfusionMatrix,
    /// Mean IoU over classes present.
    pub mean_iou: Option<f64>,
    /// The same confusion over only the ground-truth points the map observed (a voxel within
    /// one voxel): the labelling quality of what was mapped, with coverage left to
    /// `completeness`.
    pub observed_confusion: ConfusionMatrix,
    /// Mean voxel-to-ground-truth distance, metres.
    pub accuracy_m: f64,
    /// Fraction of ground-truth points with a voxel within one voxel.
    pub completeness: f64,
}

fn cell(p: &Point3<f32>, inv: f32) -> [i64; 3] {
    [
        (p.x * inv).floor() as i64,
        (p.y * inv).floor() as i64,
        (p.z * inv).floor() as i64,
    ]
}

/// Evaluates `map` against `ground_truth`, whose `label` property holds class ids.
pub fn evaluate(
    map: &SemanticVoxelMap,
    ground_truth: &PointCloud,
    void: Option<u16>,
) -> Result<Evaluation3d> {
    let labels = ground_truth
        .property("label")
        .ok_or_else(|| MapError::Shape("the ground-truth cloud has no `label` property".into()))?;
    let v = map.config().voxel_size_m;
    let inv = 1.0 / v;
    let voxels = map.voxels();
    let by_cell: HashMap<[i64; 3], usize> = voxels
        .iter()
        .enumerate()
        .map(|(i, x)| (cell(&x.position, inv), i))
        .collect();

    let predictions: Vec<Option<u16>> = ground_truth
        .positions
        .par_iter()
        .map(|p| {
            let c = cell(p, inv);
            if let Some(&i) = by_cell.get(&c) {
                return Some(voxels[i].label);
            }
            let mut best: Option<(f32, u16)> = None;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(&i) = by_cell.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                            let d = (voxels[i].position - p).norm();
                            if d <= v && best.is_none_or(|b| d < b.0) {
                                best = Some((d, voxels[i].label));
                            }
                        }
                    }
                }
            }
            best.map(|b| b.1)
        })
        .collect();
    let mut confusion = ConfusionMatrix::new(map.classes(), void);
    let mut observed_confusion = ConfusionMatrix::new(map.classes(), void);
    let miss_label = void.unwrap_or(0);
    for (gt, pred) in labels.values.iter().zip(&predictions) {
        confusion
            .add_pixel(*gt as u16, pred.unwrap_or(miss_label))
            .map_err(|e| MapError::Shape(e.to_string()))?;
        if let Some(p) = pred {
            observed_confusion
                .add_pixel(*gt as u16, *p)
                .map_err(|e| MapError::Shape(e.to_string()))?;
        }
    }
    let found = predictions.iter().filter(|p| p.is_some()).count();

    // Accuracy: nearest ground-truth point per voxel, on a hash grid of the ground truth.
    let mut grid: HashMap<[i64; 3], Vec<usize>> = HashMap::default();
    for (i, p) in ground_truth.positions.iter().enumerate() {
        grid.entry(cell(p, inv)).or_default().push(i);
    }
    let cap = SEARCH_RADIUS_VOXELS as f32 * v;
    let distances: Vec<f32> = voxels
        .par_iter()
        .map(|x| {
            let c = cell(&x.position, inv);
            let mut best = cap;
            let r = SEARCH_RADIUS_VOXELS;
            for dx in -r..=r {
                for dy in -r..=r {
                    for dz in -r..=r {
                        if let Some(points) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                            for &i in points {
                                best = best.min((ground_truth.positions[i] - x.position).norm());
                            }
                        }
                    }
                }
            }
            best
        })
        .collect();
    let accuracy_m = if distances.is_empty() {
        0.0
    } else {
        distances.iter().map(|&d| f64::from(d)).sum::<f64>() / distances.len() as f64
    };
    Ok(Evaluation3d {
        mean_iou: confusion.mean_iou(),
        confusion,
        observed_confusion,
        accuracy_m,
        completeness: if ground_truth.is_empty() {
            0.0
        } else {
            found as f64 / ground_truth.len() as f64
        },
    })
}
