//! The report of a run (`report.json` as a typed struct, `report.md` from it) and the files
//! and pictures a run writes.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Point3, Vector3};
use pvmap_core::{Se3, StampedPose, Trajectory};
use pvmap_map::{evaluate, PointColors, SemanticVoxelMap};
use pvmap_semantics::{ConfusionMatrix, LabelSet};
use pvmap_slam::eval::{absolute_trajectory_error, aligned_errors, associate, relative_pose_error};
use serde::{Deserialize, Serialize};

use super::{LostRun, Result, RunError, RunOutcome, Timing};

mod markdown;

/// `report.json`: everything a run measured. Optional figures are absent where they could not
/// be computed, and the `note` beside them says why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// The headline figures.
    pub summary: Summary,
    /// Tracking.
    pub tracking: TrackingReport,
    /// Segmentation of the keyframes.
    pub segmentation: SegmentationReport,
    /// The map.
    pub map: MapReport,
    /// Time of each stage.
    pub timing: Timing,
    /// Frames that could not be loaded or tracked, each with why.
    pub skipped: Vec<String>,
    /// Runs of lost frames.
    pub lost_frames: Vec<LostRun>,
    /// Entries the sequence left out when it was opened (bad list lines, missing images).
    pub skipped_entries: Vec<SkippedEntryReport>,
    /// Notes on the run.
    pub notes: Vec<String>,
}

/// The headline figures of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The sequence folder.
    pub sequence: String,
    /// The segmenter.
    pub segmenter: String,
    /// Frames pushed.
    pub frames: usize,
    /// Frames tracked.
    pub tracked: usize,
    /// Frames lost.
    pub lost: usize,
    /// Frames that could not be loaded or tracked.
    pub skipped_frames: usize,
    /// Entries the sequence left out when opened.
    pub skipped_entries: usize,
    /// Keyframes.
    pub keyframes: usize,
    /// Loop closures.
    pub loop_closures: usize,
    /// Pose-graph solves after loop closures certified globally optimal.
    pub certified_solves: usize,
    /// Pose-graph solves after loop closures not certified.
    pub uncertified_solves: usize,
    /// Wall time, seconds.
    pub wall_s: f64,
    /// Frames per second of wall time.
    pub frames_per_s: f64,
    /// Absolute trajectory error, RMSE, metres (with ground truth).
    pub ate_rmse_m: Option<f64>,
    /// 3D mIoU against `gt_cloud.ply` over every class.
    pub mean_iou_3d: Option<f64>,
    /// 3D mIoU over the classes present.
    pub mean_iou_3d_present: Option<f64>,
    /// 3D mIoU over the observed surfaces.
    pub mean_iou_3d_observed: Option<f64>,
    /// The share of `gt_cloud.ply` the map covers.
    pub completeness: Option<f64>,
}

/// Tracking figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingReport {
    /// Relocalisations after being lost.
    pub relocalisations: usize,
    /// Errors against the ground truth.
    pub trajectory: TrajectoryScores,
}

/// ATE and RPE of a trajectory against ground truth.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrajectoryScores {
    /// Why the figures are missing, when they are.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// Poses associated with the ground truth.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub associated_poses: Option<usize>,
    /// ATE RMSE after a rigid alignment, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ate_rmse_m: Option<f64>,
    /// ATE median, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ate_median_m: Option<f64>,
    /// ATE maximum, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ate_max_m: Option<f64>,
    /// RPE's interval, frames (the frame rate: one second).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_delta_frames: Option<usize>,
    /// RPE RMSE (translation), metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_rmse_m: Option<f64>,
    /// RPE median (translation), metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_median_m: Option<f64>,
}

/// The estimate's positions after alignment to the ground truth, with their errors.
pub(crate) type AlignedTrack = (Vec<Point3<f64>>, Vec<f64>);

impl TrajectoryScores {
    /// A missing figure's reason.
    pub fn missing(note: impl Into<String>) -> Self {
        Self {
            note: Some(note.into()),
            ..Self::default()
        }
    }

    /// ATE/RPE of `estimate` against `ground_truth` (timestamps associated within 10 ms; RPE
    /// over one second at `rate_hz`).
    pub fn compute(estimate: &Trajectory, ground_truth: &Trajectory, rate_hz: f64) -> Self {
        Self::with_track(estimate, ground_truth, rate_hz).0
    }

    pub(crate) fn with_track(
        estimate: &Trajectory,
        ground_truth: &Trajectory,
        rate_hz: f64,
    ) -> (Self, Option<AlignedTrack>) {
        let pairs = associate(ground_truth, estimate, 0.01);
        if pairs.len() < 3 {
            return (
                Self::missing("fewer than 3 poses associate with the ground truth"),
                None,
            );
        }
        let Ok((ate, align)) = absolute_trajectory_error(&pairs, false) else {
            return (Self::missing("cannot align the trajectory"), None);
        };
        let positions = pairs
            .iter()
            .map(|(_, e)| align.apply(&Point3::from(e.translation.vector)))
            .collect();
        let errors = aligned_errors(&pairs, &align);
        let delta = rate_hz.round().max(1.0) as usize;
        let rpe = relative_pose_error(&pairs, delta).ok();
        (
            Self {
                note: None,
                associated_poses: Some(pairs.len()),
                ate_rmse_m: Some(ate.rmse),
                ate_median_m: Some(ate.median),
                ate_max_m: Some(ate.max),
                rpe_delta_frames: Some(delta),
                rpe_rmse_m: rpe.map(|r| r.rmse),
                rpe_median_m: rpe.map(|r| r.median),
            },
            Some((positions, errors)),
        )
    }
}

/// 2D scores of the segmenter on keyframes with ground-truth labels.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Scores2d {
    /// Why the figures are missing, when they are.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// Pixel accuracy.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pixel_accuracy: Option<f64>,
    /// mIoU over every class.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_iou: Option<f64>,
    /// mIoU over the classes present.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_iou_present: Option<f64>,
}

impl Scores2d {
    fn of(confusion: Option<&ConfusionMatrix>) -> Self {
        match confusion {
            Some(c) => Self {
                note: None,
                pixel_accuracy: c.pixel_accuracy(),
                mean_iou: c.mean_iou(),
                mean_iou_present: c.mean_iou_present(),
            },
            None => Self {
                note: Some("no labels: 2D metrics are off".into()),
                ..Self::default()
            },
        }
    }
}

/// Segmentation figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentationReport {
    /// Keyframes segmented and fused.
    pub segmented_keyframes: usize,
    /// Keyframes left out of the map, each with why.
    pub failed_keyframes: Vec<String>,
    /// Keyframes that waited for the worker.
    pub delayed_keyframes: usize,
    /// Frames at which tracking waited for the worker because the keyframes waiting had
    /// reached what the memory budget leaves them.
    #[serde(default)]
    pub memory_waits: usize,
    /// Re-anchorings of the map.
    pub map_reanchors: usize,
    /// Scores against `labels/`.
    pub scores_2d: Scores2d,
    /// The classes of `confusion.png`'s rows and columns, in order.
    pub confusion_png_classes: Option<Vec<u16>>,
}

/// 3D scores of a map against a labelled ground-truth cloud.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MapScores {
    /// Why the figures are missing, when they are.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// mIoU over every class.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_iou_3d: Option<f64>,
    /// mIoU over the classes present.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_iou_3d_present: Option<f64>,
    /// Accuracy over the ground-truth points.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy_3d: Option<f64>,
    /// mIoU over the ground-truth points the map observed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_iou_3d_observed: Option<f64>,
    /// Accuracy over the observed points.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy_3d_observed: Option<f64>,
    /// IoU of each class present, over the observed points, by class name.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub class_iou_3d_observed: Option<BTreeMap<String, f64>>,
    /// Mean distance of the map's voxels to the ground truth, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub geometric_accuracy_m: Option<f64>,
    /// The share of ground-truth points the map covers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub completeness: Option<f64>,
}

impl MapScores {
    /// A missing figure's reason.
    pub fn missing(note: impl Into<String>) -> Self {
        Self {
            note: Some(note.into()),
            ..Self::default()
        }
    }

    /// The map against the labelled cloud in `gt_cloud` (a PLY with a label per point).
    pub fn compute(map: &SemanticVoxelMap, gt_cloud: &Path, labels: &LabelSet) -> Self {
        let cloud = match pvmap_core::read_ply(gt_cloud) {
            Ok(c) => c,
            Err(e) => return Self::missing(e.to_string()),
        };
        match evaluate(map, &cloud, labels.void()) {
            Ok(e) => Self {
                note: None,
                mean_iou_3d: e.mean_iou,
                mean_iou_3d_present: e.confusion.mean_iou_present(),
                accuracy_3d: e.confusion.pixel_accuracy(),
                mean_iou_3d_observed: e.observed_confusion.mean_iou_present(),
                accuracy_3d_observed: e.observed_confusion.pixel_accuracy(),
                class_iou_3d_observed: Some(class_ious(&e.observed_confusion, labels)),
                geometric_accuracy_m: Some(e.accuracy_m),
                completeness: Some(e.completeness),
            },
            Err(e) => Self::missing(format!("3D evaluation failed: {e}")),
        }
    }
}

/// Per-class IoU by class name, over the classes present in the ground truth.
fn class_ious(confusion: &ConfusionMatrix, labels: &LabelSet) -> BTreeMap<String, f64> {
    let present = confusion.class_accuracy();
    confusion
        .class_iou()
        .into_iter()
        .enumerate()
        .filter_map(|(id, iou)| {
            let iou = iou.filter(|_| present[id].is_some())?;
            let name = labels
                .class(id as u16)
                .map_or_else(|| id.to_string(), |c| c.name.clone());
            Some((name, iou))
        })
        .collect()
}

/// One class's share of the map's voxels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassFraction {
    /// The class name.
    pub class: String,
    /// Its id.
    pub id: u16,
    /// The fraction of voxels whose most probable class it is.
    pub fraction: f64,
}

/// The fraction of the map's voxels whose most probable class is each class, largest first
/// (classes of no voxel left out).
pub fn class_fractions(map: &SemanticVoxelMap, labels: &LabelSet) -> Vec<ClassFraction> {
    let voxels = map.voxels();
    let mut counts = vec![0usize; labels.len().max(1)];
    for v in &voxels {
        if let Some(c) = counts.get_mut(usize::from(v.label)) {
            *c += 1;
        }
    }
    let total = voxels.len().max(1) as f64;
    let mut order: Vec<usize> = (0..counts.len()).filter(|&i| counts[i] > 0).collect();
    order.sort_by(|&a, &b| counts[b].cmp(&counts[a]).then(a.cmp(&b)));
    order
        .into_iter()
        .map(|i| ClassFraction {
            class: labels
                .class(i as u16)
                .map_or_else(|| i.to_string(), |c| c.name.clone()),
            id: i as u16,
            fraction: counts[i] as f64 / total,
        })
        .collect()
}

/// The map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapReport {
    /// Voxels.
    pub voxels: usize,
    /// Voxel edge, metres.
    pub voxel_size_m: f32,
    /// The label set's name.
    pub label_set: String,
    /// Class names in id order (the ids in `map.ply`).
    pub label_names: Vec<String>,
    /// Each class's share of the voxels, largest first.
    pub class_fractions: Vec<ClassFraction>,
    /// Scores against `gt_cloud.ply`.
    pub scores_3d: MapScores,
    /// `mesh.ply`, where it was written.
    #[serde(default)]
    pub mesh: Option<MeshReport>,
    /// Multi-view consistency: the mean share of each voxel's keyframe votes (voxels with at
    /// least 3) naming its fused label (`pvmap_map::consistency`).
    #[serde(default)]
    pub multiview_consistency: Option<f64>,
}

/// The fewest keyframe votes a voxel needs to count in [`MapReport::multiview_consistency`].
pub const CONSISTENCY_MIN_VOTES: usize = 3;

/// The semantic mesh written as `mesh.ply`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeshReport {
    /// Vertices.
    pub vertices: usize,
    /// Triangles.
    pub triangles: usize,
    /// Vertices with no labelled voxel within one voxel.
    pub unlabelled_vertices: usize,
    /// The signed distance field's voxel edge, metres.
    pub voxel_size_m: f32,
    /// Its truncation, voxels.
    pub truncation_voxels: f32,
    /// Seconds to integrate the field, extract and label the mesh.
    pub build_s: f64,
    /// Size of `mesh.ply`, bytes.
    pub file_bytes: u64,
}

/// An entry the sequence left out when opened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedEntryReport {
    /// The file holding it.
    pub file: String,
    /// Its 1-based line, where it has one.
    pub line: Option<usize>,
    /// What was wrong.
    pub reason: String,
}

/// The report of `outcome` and, for the pictures, the aligned track.
pub(super) fn build(outcome: &RunOutcome) -> (RunReport, Option<AlignedTrack>) {
    let RunOutcome {
        sequence, output, ..
    } = outcome;
    let rate = sequence.frame_rate_hz().unwrap_or(30.0);
    let (trajectory, aligned) = match sequence.ground_truth() {
        Some(gt) => TrajectoryScores::with_track(&output.trajectory, gt, rate),
        None => (
            TrajectoryScores::missing("no ground truth: trajectory metrics are off"),
            None,
        ),
    };
    let gt_cloud = sequence.root().join("gt_cloud.ply");
    let sun = LabelSet::sun_rgbd_37();
    let scores_3d = if gt_cloud.is_file() && output.labels.name() != sun.name() {
        MapScores::missing(format!(
            "the map's labels are {}, gt_cloud.ply's {}: 3D metrics are off",
            output.labels.name(),
            sun.name()
        ))
    } else if gt_cloud.is_file() {
        MapScores::compute(&output.map, &gt_cloud, &output.labels)
    } else {
        MapScores::missing("no gt_cloud.ply: 3D metrics are off")
    };
    let s = output.stats;
    let wall_s = outcome.timing.wall_s;
    let report = RunReport {
        summary: Summary {
            sequence: sequence.root().display().to_string(),
            segmenter: outcome.segmenter.clone(),
            frames: s.slam.frames,
            tracked: s.slam.tracked,
            lost: s.slam.lost,
            skipped_frames: outcome.skipped.len(),
            skipped_entries: sequence.skipped_entries().len(),
            keyframes: s.slam.keyframes,
            loop_closures: s.slam.loop_closures,
            certified_solves: s.slam.certified_solves,
            uncertified_solves: s.slam.uncertified_solves,
            wall_s,
            frames_per_s: s.slam.frames as f64 / wall_s.max(1e-9),
            ate_rmse_m: trajectory.ate_rmse_m,
            mean_iou_3d: scores_3d.mean_iou_3d,
            mean_iou_3d_present: scores_3d.mean_iou_3d_present,
            mean_iou_3d_observed: scores_3d.mean_iou_3d_observed,
            completeness: scores_3d.completeness,
        },
        tracking: TrackingReport {
            relocalisations: s.slam.relocalisations,
            trajectory,
        },
        segmentation: SegmentationReport {
            segmented_keyframes: s.segmented,
            failed_keyframes: output.segmentation_failures.clone(),
            delayed_keyframes: s.delayed,
            memory_waits: s.memory_waits,
            map_reanchors: s.reanchors,
            scores_2d: Scores2d::of(output.confusion_2d.as_ref()),
            confusion_png_classes: None,
        },
        map: MapReport {
            voxels: output.map.voxel_count(),
            voxel_size_m: output.map.config().voxel_size_m,
            label_set: output.labels.name().to_string(),
            label_names: output
                .labels
                .classes()
                .iter()
                .map(|c| c.name.clone())
                .collect(),
            class_fractions: class_fractions(&output.map, &output.labels),
            scores_3d,
            mesh: None,
            multiview_consistency: pvmap_map::consistency::consistency(
                &output.map,
                CONSISTENCY_MIN_VOTES,
            )
            .map(|c| c.mean_voxel_agreement),
        },
        timing: outcome.timing.clone(),
        skipped: outcome.skipped.clone(),
        lost_frames: outcome.lost.clone(),
        skipped_entries: sequence
            .skipped_entries()
            .iter()
            .map(|e| SkippedEntryReport {
                file: e.path.display().to_string(),
                line: e.line,
                reason: e.reason.clone(),
            })
            .collect(),
        notes: outcome.notes.clone(),
    };
    (report, aligned)
}

/// Writes every output of `outcome` into `out` (see [`RunOutcome::write`]).
pub(super) fn write_outputs(out: &Path, outcome: &RunOutcome) -> Result<RunReport> {
    let output = &outcome.output;
    std::fs::create_dir_all(out).map_err(|e| pvmap_core::Error::Io {
        path: out.to_path_buf(),
        source: e,
    })?;
    output.trajectory.write_tum(out.join("trajectory.tum"))?;
    let keyframes = Trajectory::new(
        output
            .keyframes
            .iter()
            .map(|k| StampedPose {
                timestamp_s: k.timestamp_s,
                world_from_camera: k.world_from_camera,
            })
            .collect(),
    )?;
    keyframes.write_tum(out.join("keyframes.tum"))?;
    output.map.save(out.join("map.pvmap"))?;
    // The label set beside the map, so that `pvmap mesh RUN` colours as this run did.
    pvmap_core::io::write_atomic(&out.join("labels.tsv"), output.labels.to_tsv().as_bytes())?;
    output
        .map
        .write_ply(out.join("map.ply"), &output.labels, PointColors::Label)?;

    let (mut report, aligned) = build(outcome);
    // The semantic mesh (pictured below with map.png).
    let started = std::time::Instant::now();
    let tsdf_config = output.map.tsdf_config();
    // A map that cannot be meshed (one resumed from a version-4 checkpoint that froze
    // keyframes) still gets every other output; the report says why there is no mesh.
    let mesh = match outcome.semantic_mesh() {
        Ok(mesh) => Some(mesh),
        Err(RunError::Mesh { source }) => {
            report.notes.push(format!("no mesh.ply: {source}"));
            None
        }
        Err(e) => return Err(e),
    };
    let build_s = started.elapsed().as_secs_f64();
    let mesh_path = out.join("mesh.ply");
    if let Some(mesh) = &mesh {
        mesh.write_ply(&mesh_path, &output.labels, PointColors::Label)?;
    }
    report.map.mesh = mesh.as_ref().map(|mesh| MeshReport {
        vertices: mesh.mesh.vertex_count(),
        triangles: mesh.mesh.triangle_count(),
        unlabelled_vertices: mesh
            .labels
            .iter()
            .filter(|&&l| l == pvmap_map::UNLABELLED)
            .count(),
        voxel_size_m: tsdf_config.voxel_size_m,
        truncation_voxels: tsdf_config.truncation_voxels,
        build_s,
        file_bytes: std::fs::metadata(&mesh_path).map_or(0, |m| m.len()),
    });
    // Pictures, seen with the first keyframe's up (image −y) and forward (z).
    let first = output
        .keyframes
        .first()
        .map_or_else(Se3::identity, |k| k.world_from_camera);
    let up = first.rotation * Vector3::new(0.0, -1.0, 0.0);
    let forward = first.rotation * Vector3::z();
    let (positions, errors) = aligned.unwrap_or_else(|| {
        let raw = output.trajectory.poses().iter();
        (
            raw.map(|p| Point3::from(p.world_from_camera.translation.vector))
                .collect(),
            Vec::new(),
        )
    });
    crate::pictures::trajectory_top_view(
        &positions,
        (!errors.is_empty()).then_some(errors.as_slice()),
        outcome.sequence.ground_truth(),
        &up,
        &out.join("trajectory.png"),
    )?;
    crate::pictures::render_map(
        &output.map,
        &output.labels,
        &up,
        &forward,
        &out.join("map.png"),
    )?;
    if let Some(mesh) = &mesh {
        crate::pictures::render_mesh(mesh, &output.labels, &up, &forward, &out.join("mesh.png"))?;
    }
    if let Some(c) = &output.confusion_2d {
        report.segmentation.confusion_png_classes = Some(crate::pictures::confusion_picture(
            c,
            &out.join("confusion.png"),
        )?);
    }
    let path = out.join("report.json");
    let json = serde_json::to_string_pretty(&report).map_err(|source| RunError::Report {
        path: path.clone(),
        source,
    })?;
    pvmap_core::io::write_atomic(&path, json.as_bytes())?;
    pvmap_core::io::write_atomic(&out.join("report.md"), report.to_markdown().as_bytes())?;
    Ok(report)
}
