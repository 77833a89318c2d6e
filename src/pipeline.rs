//! The mapping pipeline: SLAM on every frame, a [`Segmenter`] on every keyframe, and a
//! [`SemanticVoxelMap`] fusing the segmenter's class probabilities at the keyframe poses.
//!
//! Concurrency: tracking runs on the caller's thread; segmentation and map integration run on
//! one worker thread fed through a bounded queue ([`PipelineConfig::queue`]). When the worker
//! is slower than keyframes arrive, keyframes wait in a backlog (counted as delayed) — they are
//! never dropped, and [`Pipeline::finish`] segments every one of them. Loop closures move
//! keyframe poses; the map is re-anchored to the corrected poses every
//! [`PipelineConfig::reanchor_every_loops`] closures and always at the end, so the final map
//! equals integrating every keyframe at its final pose.
//!
//! Checkpoints: [`Pipeline::checkpoint`] writes the map (re-anchored first), the trajectory and
//! keyframes so far and a `checkpoint.json` naming them into a folder; [`Pipeline::resume`]
//! continues from it. Each file is written atomically and the checkpoint names
//! frame-numbered files that are deleted only after a newer `checkpoint.json` is in place,
//! so a process killed at any moment leaves a complete checkpoint behind. What a resume does
//! not restore is the tracker's memory: it starts a fresh SLAM at the checkpoint's last pose
//! (tracking that frame again), so loop closures to keyframes before the checkpoint are not
//! found and those keyframes stay where the checkpoint left them in the map.
//!
//! ```no_run
//! use pvmap::core::{Sequence, SequenceOptions};
//! use pvmap::pipeline::{Pipeline, PipelineConfig};
//! use pvmap::semantics::{FnSegmenter, LabelSet, ProbabilityImage};
//!
//! let sequence = Sequence::open("my_sequence", &SequenceOptions::default())?;
//! let labels = LabelSet::sun_rgbd_37();
//! let classes = labels.len();
//! // Any model: here every pixel is equally likely to be any class.
//! let segmenter = FnSegmenter::new("uniform", labels, move |frame, _camera| {
//!     ProbabilityImage::uniform(frame.width(), frame.height(), classes)
//! });
//! let mut pipeline = Pipeline::new(sequence.camera().clone(), PipelineConfig::default(), Box::new(segmenter))?;
//! for frame in sequence.frames() {
//!     for event in pipeline.push(frame?)? {
//!         println!("{event:?}");
//!     }
//! }
//! let output = pipeline.finish()?;
//! println!("{} keyframes, {} voxels", output.keyframes.len(), output.map.voxel_count());
//! # Ok::<(), anyhow::Error>(())
//! ```

use std::collections::{BTreeMap, VecDeque};
use std::num::NonZeroUsize;
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

use pvmap_core::{LabelImage, PinholeCamera, RgbdFrame, Se3, Trajectory};
use pvmap_map::{LabelStorage, MapConfig, SemanticVoxelMap};
use pvmap_semantics::{ConfusionMatrix, LabelSet, Segmenter};
use pvmap_slam::{LostReason, Slam, SlamConfig, SlamStats, TrackingState};
use serde::{Deserialize, Serialize};

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PipelineError {
    /// The configuration is invalid.
    #[error("config: {0}")]
    Config(String),
    /// SLAM failed.
    #[error(transparent)]
    Slam(#[from] pvmap_slam::SlamError),
    /// The map failed.
    #[error(transparent)]
    Map(#[from] pvmap_map::MapError),
    /// The segmenter failed.
    #[error(transparent)]
    Semantics(#[from] pvmap_semantics::SemanticsError),
    /// The worker thread stopped unexpectedly.
    #[error("the segmentation worker stopped: {0}")]
    Worker(String),
    /// A checkpoint could not be written or read.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint folder or file.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// Result alias of the pipeline.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;

/// Every setting of the pipeline: the SLAM system's [`SlamConfig`] as `[tracking]` (with its
/// sub-tables `[tracking.orb]`, `[tracking.keyframe]`, `[tracking.dense]`, …), the map's
/// [`MapConfig`] as `[mapping]`, and the pipeline's own knobs at the top. TOML; every struct
/// takes its defaults for what a file leaves out, and unknown fields are errors that name the
/// field. `pvmap map --print-config` prints every knob; a printed config read back is the
/// same config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Keyframes that may wait in the worker's queue before the backlog holds them (default 4).
    pub queue: usize,
    /// Re-anchor the map after this many loop-closing optimisations (default 10; `"off"`: only
    /// at the end, where it always happens). The closures found for one keyframe are applied
    /// together and count once.
    #[serde(with = "pvmap_core::config::off")]
    pub reanchor_every_loops: Option<NonZeroUsize>,
    /// SLAM.
    pub tracking: SlamConfig,
    /// The semantic map.
    pub mapping: MapConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            queue: 4,
            reanchor_every_loops: NonZeroUsize::new(10),
            tracking: SlamConfig::default(),
            mapping: MapConfig::default(),
        }
    }
}

impl PipelineConfig {
    /// Parses a TOML config; `path` names the file in errors.
    pub fn from_toml(text: &str, path: &std::path::Path) -> Result<Self> {
        let config: Self = toml::from_str(text)
            .map_err(|e| PipelineError::Config(format!("{}: {e}", path.display())))?;
        config.validate().map_err(|e| match e {
            PipelineError::Config(m) => PipelineError::Config(format!("{}: {m}", path.display())),
            other => other,
        })?;
        Ok(config)
    }

    /// The config as TOML (every knob; [`PipelineConfig::from_toml`] reads it back).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// The defaults as TOML.
    pub fn default_toml() -> String {
        Self::default().to_toml()
    }

    fn validate(&self) -> Result<()> {
        let (t, m) = (&self.tracking, &self.mapping);
        let positive = [
            ("mapping.voxel_size_m", f64::from(m.voxel_size_m)),
            ("mapping.max_depth_m", f64::from(m.max_depth_m)),
            ("tracking.depth.max_depth_m", f64::from(t.depth.max_depth_m)),
            (
                "tracking.keyframe.max_translation_m",
                t.keyframe.max_translation_m,
            ),
            (
                "tracking.keyframe.max_rotation_deg",
                t.keyframe.max_rotation_deg,
            ),
            (
                "tracking.loop_closure.search_radius_m",
                t.loop_closure.search_radius_m,
            ),
        ];
        if let Some((name, value)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(PipelineError::Config(format!(
                "{name} = {value} must be positive"
            )));
        }
        if let Some(r) = t.rolling_shutter_readout_s {
            if !(r.is_finite() && (0.0..1.0).contains(&r)) {
                return Err(PipelineError::Config(format!(
                    "tracking.rolling_shutter_readout_s = {r} must be in [0, 1) seconds"
                )));
            }
        }
        let reuse = t.keyframe.reuse_fraction;
        if !(reuse.is_finite() && (0.0..=1.0).contains(&reuse)) {
            return Err(PipelineError::Config(format!(
                "tracking.keyframe.reuse_fraction = {reuse} must be in [0, 1]"
            )));
        }
        if t.orb.features == 0 {
            return Err(PipelineError::Config(
                "tracking.orb.features must be at least 1".into(),
            ));
        }
        if let LabelStorage::TopK(k) = m.storage {
            if !(1..=64).contains(&k) {
                return Err(PipelineError::Config(format!(
                    "mapping.storage = {{ top_k = {k} }}: k must be 1 to 64 (storage = \"full\" keeps every class)"
                )));
            }
        }
        if m.pixel_stride == 0 {
            return Err(PipelineError::Config(
                "mapping.pixel_stride must be at least 1".into(),
            ));
        }
        if self.queue == 0 {
            return Err(PipelineError::Config("queue must be at least 1".into()));
        }
        Ok(())
    }
}

/// What happened on a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The frame was tracked.
    Tracked {
        /// Frame index.
        frame: usize,
        /// Its pose.
        world_from_camera: Se3,
    },
    /// The frame was not tracked.
    Lost {
        /// Frame index.
        frame: usize,
        /// Why (its `Display` says it in words).
        reason: LostReason,
    },
    /// The frame became a keyframe.
    Keyframe {
        /// Keyframe id (the SLAM system's, counted from 0 in each resumed run).
        id: usize,
        /// Frame index.
        frame: usize,
    },
    /// A loop closure moved keyframes.
    LoopClosure {
        /// The new keyframe.
        keyframe: usize,
        /// The older keyframe it matched.
        matched: usize,
    },
    /// A keyframe was segmented and fused into the map (also a frame where a keyframe was
    /// due and tracking reused an existing one instead: the map takes the same frames either
    /// way).
    Segmented {
        /// Its id in the map ([`SemanticVoxelMap::keyframe_poses`]): map ids count every
        /// fused frame, so they run ahead of keyframe ids once keyframes are reused.
        keyframe: usize,
    },
    /// A keyframe could not be segmented or fused; it is left out of the map.
    SegmentationFailed {
        /// Its map id.
        keyframe: usize,
        /// What went wrong.
        message: String,
    },
}

/// Counters over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PipelineStats {
    /// Tracking: frames, tracked, lost, relocalisations, keyframes, loop closures.
    pub slam: SlamStats,
    /// Keyframes segmented and fused.
    pub segmented: usize,
    /// Keyframes the segmenter or the map could not take (named in
    /// [`PipelineOutput::segmentation_failures`]).
    pub segmentation_failures: usize,
    /// Keyframes that waited in the backlog because the worker's queue was full.
    pub delayed: usize,
    /// Map re-anchorings.
    pub reanchors: usize,
    /// Microseconds the worker spent in the segmenter (keyframes segmented so far).
    pub segment_us: u64,
    /// Microseconds the worker spent fusing keyframes into the map.
    pub fuse_us: u64,
}

/// A keyframe of the result.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeRecord {
    /// Id.
    pub id: usize,
    /// Timestamp.
    pub timestamp_s: f64,
    /// Final pose.
    pub world_from_camera: Se3,
}

/// The result of a run.
#[derive(Debug)]
pub struct PipelineOutput {
    /// Every tracked frame's pose.
    pub trajectory: Trajectory,
    /// Keyframes with their final poses.
    pub keyframes: Vec<KeyframeRecord>,
    /// The semantic map.
    pub map: SemanticVoxelMap,
    /// Counters.
    pub stats: PipelineStats,
    /// The label set of the map.
    pub labels: LabelSet,
    /// 2D confusion of the segmenter on keyframes with ground-truth labels, if any had them.
    pub confusion_2d: Option<ConfusionMatrix>,
    /// Each keyframe the segmenter or the map could not take, with the reason.
    pub segmentation_failures: Vec<String>,
}

/// Ground-truth labels of a frame, for scoring the segmenter in 2D (optional).
pub type LabelTruth = Box<dyn FnMut(&RgbdFrame) -> Option<LabelImage> + Send>;

enum Job {
    Keyframe {
        id: usize,
        world_from_camera: Se3,
        frame: Box<RgbdFrame>,
    },
    Reanchor(BTreeMap<u64, Se3>),
    /// Save the map to this path and report.
    Save(
        std::path::PathBuf,
        mpsc::Sender<std::result::Result<(), String>>,
    ),
}

/// `checkpoint.json`: what a checkpoint folder holds (see the module documentation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// Format version (1).
    pub version: u32,
    /// Frames pushed when it was written, over every resumed run; the last was tracked.
    pub frames_pushed: usize,
    /// The map file, in the checkpoint folder.
    pub map_file: String,
    /// The trajectory so far (TUM), in the checkpoint folder.
    pub trajectory_file: String,
    /// The keyframe poses so far (TUM, one line a keyframe, in id order), in the folder.
    pub keyframes_file: String,
    /// Map id of the next keyframe.
    pub next_keyframe_id: u64,
    /// Counters so far.
    pub stats: PipelineStats,
    /// Where the [`crate::run::Runner`] that took it was in its sequence, and what it skipped
    /// and lost before (`None` for a checkpoint taken through [`Pipeline::checkpoint`] alone).
    /// Checkpoints of pvmap 0.1 called it `extra`.
    #[serde(default, alias = "extra")]
    pub run: Option<crate::run::ResumeState>,
}

/// The name of a checkpoint's index file.
pub const CHECKPOINT_FILE: &str = "checkpoint.json";

/// What a resumed pipeline carries from before its checkpoint.
#[derive(Debug, Default)]
struct Prefix {
    trajectory: Vec<pvmap_core::StampedPose>,
    keyframes: Vec<KeyframeRecord>,
    stats: PipelineStats,
    /// Map id of this run's keyframe 0.
    keyframe_offset: u64,
    /// Sequence index of this run's frame 0.
    frame_offset: usize,
}

struct WorkerResult {
    keyframe: usize,
    /// What went wrong segmenting or fusing it, if anything.
    result: std::result::Result<(), String>,
    /// Time in the segmenter and in fusion, microseconds.
    segment_us: u64,
    fuse_us: u64,
}

/// The worker's state returned when it finishes.
struct WorkerOutput {
    map: SemanticVoxelMap,
    confusion: Option<ConfusionMatrix>,
}

/// The pipeline.
pub struct Pipeline {
    slam: Slam,
    jobs: Option<SyncSender<Job>>,
    results: Receiver<WorkerResult>,
    worker: Option<JoinHandle<WorkerOutput>>,
    failures: Vec<String>,
    backlog: VecDeque<Job>,
    labels: LabelSet,
    config: PipelineConfig,
    stats: PipelineStats,
    loops_since_reanchor: usize,
    /// Keyframes already counted as delayed (a waiting keyframe meets a full queue on every
    /// frame until it goes; it is one delayed keyframe).
    counted_delayed: std::collections::BTreeSet<usize>,
    /// What a resumed run carries over (empty for a fresh one).
    prefix: Prefix,
    /// Where each map observation of this run hangs in the SLAM graph: observation (map id
    /// `prefix.keyframe_offset + index`) → (SLAM keyframe, pose of the frame in it). A SLAM
    /// keyframe is its own anchor; a frame where tracking reused an old keyframe instead of
    /// making one is anchored to it, so it moves with that keyframe on loop closures.
    anchors: Vec<(usize, Se3)>,
    /// Whether the last frame pushed was tracked (checkpoints are taken only then).
    last_tracked: bool,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Pipeline {
    /// A pipeline for frames of `camera`, segmenting keyframes with `segmenter`.
    pub fn new(
        camera: PinholeCamera,
        config: PipelineConfig,
        segmenter: Box<dyn Segmenter>,
    ) -> Result<Self> {
        Self::with_truth(camera, config, segmenter, None)
    }

    /// [`Pipeline::new`], also scoring the segmenter on keyframes for which `truth` has labels.
    pub fn with_truth(
        camera: PinholeCamera,
        config: PipelineConfig,
        segmenter: Box<dyn Segmenter>,
        truth: Option<LabelTruth>,
    ) -> Result<Self> {
        Self::build(camera, config, segmenter, truth, None)
    }

    /// Continues the run whose checkpoint is in `dir` (written by [`Pipeline::checkpoint`]).
    /// Returns the pipeline and the checkpoint. Push next the checkpoint's last frame (the
    /// last one pushed before it was written): the fresh tracker takes it again at its known
    /// pose, and it counts once.
    pub fn resume(
        camera: PinholeCamera,
        config: PipelineConfig,
        segmenter: Box<dyn Segmenter>,
        truth: Option<LabelTruth>,
        dir: &std::path::Path,
    ) -> Result<(Self, Checkpoint)> {
        let index = dir.join(CHECKPOINT_FILE);
        let bad = |message: String| PipelineError::Checkpoint {
            path: index.clone(),
            message,
        };
        let text = std::fs::read_to_string(&index).map_err(|e| bad(e.to_string()))?;
        let checkpoint: Checkpoint = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if checkpoint.version != 1 || checkpoint.frames_pushed == 0 {
            return Err(bad(format!(
                "version {} with {} frames: not a checkpoint this pvmap can resume",
                checkpoint.version, checkpoint.frames_pushed
            )));
        }
        let map = SemanticVoxelMap::load(dir.join(&checkpoint.map_file))?;
        let trajectory = Trajectory::read_tum(dir.join(&checkpoint.trajectory_file))
            .map_err(|e| bad(e.to_string()))?;
        let keyframes = Trajectory::read_tum(dir.join(&checkpoint.keyframes_file))
            .map_err(|e| bad(e.to_string()))?;
        let Some(last) = trajectory.poses().last().copied() else {
            return Err(bad("the trajectory is empty".into()));
        };
        let mut pipeline = Self::build(camera, config, segmenter, truth, Some(map))?;
        pipeline.prefix = Prefix {
            // The last pose is tracked again as this run's first frame.
            trajectory: trajectory.poses()[..trajectory.len() - 1].to_vec(),
            keyframes: keyframes
                .poses()
                .iter()
                .enumerate()
                .map(|(id, p)| KeyframeRecord {
                    id,
                    timestamp_s: p.timestamp_s,
                    world_from_camera: p.world_from_camera,
                })
                .collect(),
            stats: checkpoint.stats,
            keyframe_offset: checkpoint.next_keyframe_id,
            frame_offset: checkpoint.frames_pushed - 1,
        };
        pipeline.set_initial_pose(last.world_from_camera);
        Ok((pipeline, checkpoint))
    }

    fn build(
        camera: PinholeCamera,
        config: PipelineConfig,
        mut segmenter: Box<dyn Segmenter>,
        mut truth: Option<LabelTruth>,
        initial_map: Option<SemanticVoxelMap>,
    ) -> Result<Self> {
        config.validate()?;
        let slam = Slam::new(camera, config.tracking.clone())?;
        let labels = segmenter.label_set().clone();
        let mut map = match initial_map {
            Some(map) if map.classes() != labels.len() => {
                return Err(PipelineError::Config(format!(
                    "the checkpoint's map has {} classes but the segmenter {}",
                    map.classes(),
                    labels.len()
                )))
            }
            Some(map) => map,
            None => SemanticVoxelMap::new(config.mapping, labels.len())?,
        };
        let (jobs, job_rx) = mpsc::sync_channel::<Job>(config.queue);
        let (result_tx, results) = mpsc::channel();
        let void = labels.void();
        let classes = labels.len();
        let worker = std::thread::Builder::new()
            .name("pvmap-segment".into())
            .spawn(move || -> WorkerOutput {
                let mut confusion: Option<ConfusionMatrix> = None;
                for job in job_rx {
                    match job {
                        Job::Keyframe {
                            id,
                            world_from_camera,
                            frame,
                        } => {
                            // A keyframe the segmenter or the map cannot take is reported and
                            // skipped; the run and the map built so far go on.
                            let (mut segment_us, mut fuse_us) = (0u64, 0u64);
                            let mut segment_and_fuse = || -> std::result::Result<(), String> {
                                let started = std::time::Instant::now();
                                let probabilities = segmenter
                                    .segment(&frame, &camera)
                                    .and_then(|p| {
                                        pvmap_semantics::check_output(
                                            segmenter.as_ref(),
                                            &frame,
                                            &p,
                                        )?;
                                        Ok(p)
                                    })
                                    .map_err(|e| e.to_string())?;
                                segment_us = started.elapsed().as_micros() as u64;
                                if let Some(gt) = truth.as_mut().and_then(|t| t(&frame)) {
                                    confusion
                                        .get_or_insert_with(|| ConfusionMatrix::new(classes, void))
                                        .add_images(&gt, &probabilities.argmax())
                                        .map_err(|e| format!("ground-truth labels: {e}"))?;
                                }
                                let started = std::time::Instant::now();
                                let fused = map
                                    .integrate(
                                        id as u64,
                                        &world_from_camera,
                                        &frame,
                                        &camera,
                                        &probabilities,
                                    )
                                    .map(|_| ())
                                    .map_err(|e| e.to_string());
                                fuse_us = started.elapsed().as_micros() as u64;
                                segmenter.recycle(probabilities);
                                fused
                            };
                            let result = segment_and_fuse();
                            let _ = result_tx.send(WorkerResult {
                                keyframe: id,
                                result,
                                segment_us,
                                fuse_us,
                            });
                        }
                        Job::Reanchor(mut poses) => {
                            // Keyframes whose segmentation failed are not in the map.
                            let known = map.keyframe_poses();
                            poses.retain(|id, _| known.contains_key(id));
                            // Every id is known, so this cannot fail.
                            let _ = map.reanchor(&poses);
                        }
                        Job::Save(path, reply) => {
                            let _ = reply.send(map.save(&path).map_err(|e| e.to_string()));
                        }
                    }
                }
                WorkerOutput { map, confusion }
            })
            .map_err(|e| PipelineError::Worker(e.to_string()))?;
        Ok(Self {
            slam,
            jobs: Some(jobs),
            results,
            worker: Some(worker),
            failures: Vec::new(),
            backlog: VecDeque::new(),
            labels,
            config,
            stats: PipelineStats::default(),
            loops_since_reanchor: 0,
            counted_delayed: std::collections::BTreeSet::new(),
            prefix: Prefix::default(),
            anchors: Vec::new(),
            last_tracked: false,
        })
    }

    /// Sets the first keyframe's pose; false once a frame has been pushed.
    pub fn set_initial_pose(&mut self, world_from_camera: Se3) -> bool {
        self.slam.set_initial_pose(world_from_camera)
    }

    /// The SLAM system (for its keyframes, graph and trajectory so far).
    pub fn slam(&self) -> &Slam {
        &self.slam
    }

    /// Counters so far.
    pub fn stats(&self) -> PipelineStats {
        let (now, before) = (self.slam.stats(), &self.prefix.stats);
        // A resumed run tracks the checkpoint's last frame again: it counts once.
        let overlap = usize::from(before.slam.frames > 0 && now.frames > 0);
        PipelineStats {
            slam: SlamStats {
                frames: before.slam.frames + now.frames - overlap,
                tracked: before.slam.tracked + now.tracked - overlap.min(now.tracked),
                lost: before.slam.lost + now.lost,
                relocalisations: before.slam.relocalisations + now.relocalisations,
                keyframes: before.slam.keyframes + now.keyframes,
                loop_closures: before.slam.loop_closures + now.loop_closures,
                dense_refined: before.slam.dense_refined + now.dense_refined,
                keyframes_reused: before.slam.keyframes_reused + now.keyframes_reused,
            },
            segmented: before.segmented + self.stats.segmented,
            segmentation_failures: before.segmentation_failures + self.stats.segmentation_failures,
            segment_us: before.segment_us + self.stats.segment_us,
            fuse_us: before.fuse_us + self.stats.fuse_us,
            delayed: before.delayed + self.stats.delayed,
            reanchors: before.reanchors + self.stats.reanchors,
        }
    }

    /// The trajectory so far, over every resumed run.
    fn trajectory_so_far(&self) -> Trajectory {
        let now = self.slam.trajectory();
        let first = now.poses().first().map_or(f64::INFINITY, |p| p.timestamp_s);
        let mut poses: Vec<_> = self
            .prefix
            .trajectory
            .iter()
            .filter(|p| p.timestamp_s < first)
            .copied()
            .collect();
        poses.extend_from_slice(now.poses());
        // Timestamps increase within each part and across the join: this cannot fail.
        Trajectory::new(poses).unwrap_or_else(|_| now.clone())
    }

    /// The keyframes so far with their current poses, over every resumed run (ids count from
    /// 0 over the runs).
    fn keyframes_so_far(&self) -> Vec<KeyframeRecord> {
        let offset = self.prefix.keyframes.len();
        let mut out = self.prefix.keyframes.clone();
        out.extend(self.slam.keyframes().iter().map(|k| KeyframeRecord {
            id: offset + k.id,
            timestamp_s: k.timestamp_s,
            world_from_camera: self.slam.keyframe_pose(k.id).unwrap_or_else(Se3::identity),
        }));
        out
    }

    /// Writes a checkpoint into `dir` (created if needed): re-anchors the map to the current
    /// poses, waits for the worker to integrate every keyframe so far, saves the map, the
    /// trajectory and the keyframes, then `checkpoint.json`, then deletes the files of older
    /// checkpoints. Only after a tracked frame. Tracking waits for this (a full map save).
    pub fn checkpoint(
        &mut self,
        dir: &std::path::Path,
        run: Option<crate::run::ResumeState>,
    ) -> Result<Checkpoint> {
        let bad = |message: String| PipelineError::Checkpoint {
            path: dir.to_path_buf(),
            message,
        };
        if !self.last_tracked {
            return Err(bad(
                "the last frame was not tracked; checkpoint after one that is".into(),
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| bad(e.to_string()))?;
        let frames_pushed = self.prefix.frame_offset + self.slam.stats().frames;
        let checkpoint = Checkpoint {
            version: 1,
            frames_pushed,
            map_file: format!("map-{frames_pushed}.pvmap"),
            trajectory_file: format!("trajectory-{frames_pushed}.tum"),
            keyframes_file: format!("keyframes-{frames_pushed}.tum"),
            next_keyframe_id: self.prefix.keyframe_offset + self.anchors.len() as u64,
            stats: self.stats(),
            run,
        };
        self.queue_reanchor();
        self.feed(true)?;
        let (reply, answer) = mpsc::channel();
        let jobs = self
            .jobs
            .clone()
            .ok_or_else(|| PipelineError::Worker("it stopped".into()))?;
        jobs.send(Job::Save(dir.join(&checkpoint.map_file), reply))
            .map_err(|_| self.worker_failure())?;
        match answer.recv() {
            Ok(Ok(())) => {}
            Ok(Err(message)) => return Err(bad(message)),
            Err(_) => return Err(self.worker_failure()),
        }
        self.trajectory_so_far()
            .write_tum(dir.join(&checkpoint.trajectory_file))
            .map_err(|e| bad(e.to_string()))?;
        let keyframes = Trajectory::new(
            self.keyframes_so_far()
                .iter()
                .map(|k| pvmap_core::StampedPose {
                    timestamp_s: k.timestamp_s,
                    world_from_camera: k.world_from_camera,
                })
                .collect(),
        )
        .map_err(|e| bad(e.to_string()))?;
        keyframes
            .write_tum(dir.join(&checkpoint.keyframes_file))
            .map_err(|e| bad(e.to_string()))?;
        let json = serde_json::to_string_pretty(&checkpoint).map_err(|e| bad(e.to_string()))?;
        pvmap_core::io::write_atomic(&dir.join(CHECKPOINT_FILE), json.as_bytes())
            .map_err(|e| bad(e.to_string()))?;
        // Older checkpoints' files are unreferenced now.
        let current = [
            checkpoint.map_file.as_str(),
            checkpoint.trajectory_file.as_str(),
            checkpoint.keyframes_file.as_str(),
        ];
        if let Ok(entries) = std::fs::read_dir(dir) {
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                let ours = ["map-", "trajectory-", "keyframes-"]
                    .iter()
                    .any(|p| name.starts_with(p));
                if ours && !current.contains(&name.as_str()) {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        Ok(checkpoint)
    }

    /// The settings.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Tracks a frame; keyframes go to the segmentation worker. Returns what happened,
    /// including keyframes the worker finished since the last call.
    pub fn push(&mut self, frame: RgbdFrame) -> Result<Vec<Event>> {
        self.last_tracked = false;
        let outcome = self.slam.track(&frame)?;
        let frame_offset = self.prefix.frame_offset;
        let mut events = Vec::new();
        match (&outcome.state, outcome.world_from_camera) {
            (TrackingState::Lost(reason), _) => events.push(Event::Lost {
                frame: frame_offset + outcome.frame_index,
                reason: reason.clone(),
            }),
            (_, Some(pose)) => {
                self.last_tracked = true;
                events.push(Event::Tracked {
                    frame: frame_offset + outcome.frame_index,
                    world_from_camera: pose,
                })
            }
            _ => {}
        }
        for closure in &outcome.loop_closures {
            events.push(Event::LoopClosure {
                keyframe: closure.keyframe,
                matched: closure.matched,
            });
        }
        // A keyframe's closures are applied by one optimisation: they count once.
        if !outcome.loop_closures.is_empty() {
            self.loops_since_reanchor += 1;
        }
        // A new keyframe, or a frame where a keyframe was due and tracking reused an old one
        // instead: both are segmented and fused (the map sees the same frames either way).
        // The tracker says where the frame hangs in its graph.
        if let Some(id) = outcome.keyframe {
            events.push(Event::Keyframe {
                id,
                frame: frame_offset + outcome.frame_index,
            });
        }
        let anchor = outcome
            .anchor
            .filter(|_| outcome.keyframe.is_some() || outcome.reused_keyframe.is_some());
        if let Some((k, k_from_camera)) = anchor {
            let id = self.prefix.keyframe_offset as usize + self.anchors.len();
            self.anchors.push((k, k_from_camera));
            let pose = self.slam.keyframe_pose(k).unwrap_or_else(Se3::identity) * k_from_camera;
            self.backlog.push_back(Job::Keyframe {
                id,
                world_from_camera: pose,
                frame: Box::new(frame),
            });
        }
        if self
            .config
            .reanchor_every_loops
            .is_some_and(|n| self.loops_since_reanchor >= n.get())
        {
            self.queue_reanchor();
        }
        self.feed(false)?;
        // A keyframe still in the backlog could not be handed over in its own frame: delayed
        // (counted once, however many frames it waits).
        for job in &self.backlog {
            if let Job::Keyframe { id, .. } = job {
                if self.counted_delayed.insert(*id) {
                    self.stats.delayed += 1;
                }
            }
        }
        self.drain(&mut events);
        Ok(events)
    }

    /// Queues a re-anchor of the keyframes the worker already has, ahead of those still in the
    /// backlog (which take their corrected pose now, before they are integrated).
    fn queue_reanchor(&mut self) {
        // A re-anchor still waiting carries older poses: this one supersedes it.
        let before = self.backlog.len();
        self.backlog.retain(|j| matches!(j, Job::Keyframe { .. }));
        self.stats.reanchors -= before - self.backlog.len();
        // The backlog holds the newest observations, in order; the worker has all before.
        let sent = self.anchors.len() - self.backlog.len();
        let poses = self.anchor_poses(0..sent);
        let offset = self.prefix.keyframe_offset as usize;
        for job in self.backlog.iter_mut() {
            if let Job::Keyframe {
                id,
                world_from_camera,
                ..
            } = job
            {
                if let Some(&(k, k_from_camera)) = self.anchors.get(*id - offset) {
                    if let Some(p) = self.slam.keyframe_pose(k) {
                        *world_from_camera = p * k_from_camera;
                    }
                }
            }
        }
        self.backlog.push_front(Job::Reanchor(poses));
        self.loops_since_reanchor = 0;
        self.stats.reanchors += 1;
    }

    /// Current poses of this run's observations `range` (indices into the anchors), by map id.
    fn anchor_poses(&self, range: std::ops::Range<usize>) -> BTreeMap<u64, Se3> {
        let offset = self.prefix.keyframe_offset;
        range
            .filter_map(|i| {
                let (k, k_from_camera) = self.anchors.get(i)?;
                let pose = self.slam.keyframe_pose(*k)? * k_from_camera;
                Some((offset + i as u64, pose))
            })
            .collect()
    }

    /// Hands backlog jobs to the worker; `block` waits for room.
    fn feed(&mut self, block: bool) -> Result<()> {
        let Some(jobs) = self.jobs.clone() else {
            return Ok(());
        };
        while let Some(job) = self.backlog.pop_front() {
            if block {
                if jobs.send(job).is_err() {
                    return Err(self.worker_failure());
                }
                continue;
            }
            match jobs.try_send(job) {
                Ok(()) => {}
                Err(TrySendError::Full(job)) => {
                    self.backlog.push_front(job);
                    break;
                }
                Err(TrySendError::Disconnected(_)) => return Err(self.worker_failure()),
            }
        }
        Ok(())
    }

    fn worker_failure(&mut self) -> PipelineError {
        match self.worker.take().map(|h| h.join()) {
            Some(Err(_)) => PipelineError::Worker("it panicked".into()),
            _ => PipelineError::Worker("it stopped".into()),
        }
    }

    fn drain(&mut self, events: &mut Vec<Event>) {
        while let Ok(WorkerResult {
            keyframe,
            result,
            segment_us,
            fuse_us,
        }) = self.results.try_recv()
        {
            self.stats.segment_us += segment_us;
            self.stats.fuse_us += fuse_us;
            match result {
                Ok(()) => {
                    self.stats.segmented += 1;
                    events.push(Event::Segmented { keyframe });
                }
                Err(message) => {
                    self.stats.segmentation_failures += 1;
                    self.failures
                        .push(format!("keyframe {keyframe}: {message}"));
                    events.push(Event::SegmentationFailed { keyframe, message });
                }
            }
        }
    }

    /// Segments every keyframe still waiting, re-anchors the map to the final keyframe poses,
    /// and returns the result.
    pub fn finish(mut self) -> Result<PipelineOutput> {
        self.feed(true)?;
        // Everything is queued: the final re-anchor covers every keyframe of this run (those
        // before a resumed checkpoint stay where it left them).
        let poses = self.anchor_poses(0..self.anchors.len());
        if let Some(jobs) = &self.jobs {
            jobs.send(Job::Reanchor(poses))
                .map_err(|_| PipelineError::Worker("it stopped".into()))?;
        }
        self.stats.reanchors += 1;
        self.jobs = None;
        let output = match self.worker.take().map(|h| h.join()) {
            Some(Ok(out)) => out,
            _ => return Err(PipelineError::Worker("it panicked".into())),
        };
        let mut ignored = Vec::new();
        self.drain(&mut ignored);
        let keyframes = self.keyframes_so_far();
        let stats = self.stats();
        Ok(PipelineOutput {
            trajectory: self.trajectory_so_far(),
            keyframes,
            map: output.map,
            stats,
            labels: self.labels,
            confusion_2d: output.confusion,
            segmentation_failures: self.failures,
        })
    }
}
