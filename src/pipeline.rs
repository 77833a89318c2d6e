//! The mapping pipeline: SLAM on every frame, a [`Segmenter`] on every keyframe, and a
//! [`SemanticVoxelMap`] fusing the segmenter's class probabilities at the keyframe poses.
//!
//! Concurrency: tracking runs on the caller's thread; segmentation and map integration run on
//! one worker thread fed through a bounded queue ([`PipelineConfig::queue`]). When the worker
//! is slower than keyframes arrive, keyframes wait in a backlog (counted as delayed) — they are
//! never dropped, and [`Pipeline::finish`] segments every one of them. Loop closures move
//! keyframe poses; the map is re-anchored to the corrected poses every
//! [`MappingSection::reanchor_every_loops`] closures and always at the end, so the final map
//! equals integrating every keyframe at its final pose.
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
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

use pvmap_core::{LabelImage, PinholeCamera, RgbdFrame, Se3, Trajectory};
use pvmap_map::{LabelStorage, MapConfig, SemanticVoxelMap};
use pvmap_semantics::{ConfusionMatrix, LabelSet, Segmenter};
use pvmap_slam::dense::DenseMode;
use pvmap_slam::{Slam, SlamConfig, SlamStats, TrackingState};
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
}

/// Result alias of the pipeline.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;

/// Tracking settings (a subset of [`SlamConfig`]; the rest keep their defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingSection {
    /// ORB keypoints per frame (default 1000).
    pub features: usize,
    /// Keyframe when translation from the reference keyframe exceeds this, metres (default 0.15).
    pub keyframe_translation_m: f64,
    /// Keyframe when rotation from the reference keyframe exceeds this, degrees (default 12).
    pub keyframe_rotation_deg: f64,
    /// Farthest depth used for keypoints, metres (default 6).
    pub max_depth_m: f32,
    /// Loop closure on (default true).
    pub loop_closure: bool,
    /// Loop candidates within this distance, metres (default 1.5).
    pub loop_search_radius_m: f64,
    /// Dense point-to-plane refinement: `every-frame` (default), `keyframes` (pose-graph
    /// edges only, ~2 ms a frame less) or `off`.
    pub dense: DenseRefinement,
    /// RANSAC seed (default 0).
    pub seed: u64,
}

/// When the tracker's dense refinement runs (see `pvmap_slam::dense::DenseMode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DenseRefinement {
    /// On every tracked frame and every graph edge.
    EveryFrame,
    /// On graph edges only (new keyframes, covisibility and loop edges).
    Keyframes,
    /// Never.
    Off,
}

impl Default for TrackingSection {
    fn default() -> Self {
        let s = SlamConfig::default();
        Self {
            features: s.orb.features,
            keyframe_translation_m: s.keyframe.max_translation_m,
            keyframe_rotation_deg: s.keyframe.max_rotation_deg,
            max_depth_m: s.depth.max_depth_m,
            loop_closure: s.loop_closure.enabled,
            loop_search_radius_m: s.loop_closure.search_radius_m,
            dense: match s.dense.mode {
                DenseMode::EveryFrame => DenseRefinement::EveryFrame,
                DenseMode::Keyframes => DenseRefinement::Keyframes,
                DenseMode::Off => DenseRefinement::Off,
            },
            seed: s.seed,
        }
    }
}

/// Map settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MappingSection {
    /// Voxel edge, metres (default 0.02).
    pub voxel_size_m: f32,
    /// Label storage: 0 keeps the full distribution, k > 0 the top k classes (default 4).
    pub top_k: usize,
    /// Farthest depth integrated, metres (default 4).
    pub max_depth_m: f32,
    /// Integrate every n-th pixel in each direction (default 2).
    pub pixel_stride: usize,
    /// Re-anchor the map after this many loop-closing optimisations (default 10; always at
    /// the end). The closures found for one keyframe are applied together and count once.
    pub reanchor_every_loops: usize,
    /// Keyframe observations kept for re-anchoring (the bound on a long run's memory); past
    /// it the oldest keyframe is frozen into the map and no longer moves with loop closures.
    /// 0 keeps all (default 400).
    pub max_kept_keyframes: usize,
}

impl Default for MappingSection {
    fn default() -> Self {
        Self {
            voxel_size_m: 0.02,
            top_k: 4,
            max_depth_m: 4.0,
            pixel_stride: 2,
            reanchor_every_loops: 10,
            max_kept_keyframes: 400,
        }
    }
}

/// Every setting of the pipeline (TOML; unknown fields are errors that name the field).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// SLAM.
    pub tracking: TrackingSection,
    /// The semantic map.
    pub mapping: MappingSection,
    /// Keyframes that may wait in the worker's queue before the backlog holds them (default 4).
    pub queue: usize,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            tracking: TrackingSection::default(),
            mapping: MappingSection::default(),
            queue: 4,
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

    /// The defaults as TOML.
    pub fn default_toml() -> String {
        toml::to_string_pretty(&Self::default()).unwrap_or_default()
    }

    /// The SLAM config these settings describe.
    pub fn slam_config(&self) -> SlamConfig {
        let mut c = SlamConfig::default();
        c.orb.features = self.tracking.features.max(1);
        c.keyframe.max_translation_m = self.tracking.keyframe_translation_m;
        c.keyframe.max_rotation_deg = self.tracking.keyframe_rotation_deg;
        c.depth.max_depth_m = self.tracking.max_depth_m;
        c.loop_closure.enabled = self.tracking.loop_closure;
        c.loop_closure.search_radius_m = self.tracking.loop_search_radius_m;
        c.dense.mode = match self.tracking.dense {
            DenseRefinement::EveryFrame => DenseMode::EveryFrame,
            DenseRefinement::Keyframes => DenseMode::Keyframes,
            DenseRefinement::Off => DenseMode::Off,
        };
        c.seed = self.tracking.seed;
        c
    }

    /// The map config these settings describe.
    pub fn map_config(&self) -> MapConfig {
        MapConfig {
            voxel_size_m: self.mapping.voxel_size_m,
            storage: if self.mapping.top_k == 0 {
                LabelStorage::Full
            } else {
                LabelStorage::TopK(self.mapping.top_k)
            },
            max_depth_m: self.mapping.max_depth_m,
            pixel_stride: self.mapping.pixel_stride.max(1),
            max_kept_keyframes: self.mapping.max_kept_keyframes,
            ..MapConfig::default()
        }
    }

    fn validate(&self) -> Result<()> {
        let (t, m) = (&self.tracking, &self.mapping);
        let positive = [
            ("mapping.voxel_size_m", f64::from(m.voxel_size_m)),
            ("mapping.max_depth_m", f64::from(m.max_depth_m)),
            ("tracking.max_depth_m", f64::from(t.max_depth_m)),
            ("tracking.keyframe_translation_m", t.keyframe_translation_m),
            ("tracking.keyframe_rotation_deg", t.keyframe_rotation_deg),
            ("tracking.loop_search_radius_m", t.loop_search_radius_m),
        ];
        if let Some((name, value)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(PipelineError::Config(format!(
                "{name} = {value} must be positive"
            )));
        }
        if m.top_k > 64 {
            return Err(PipelineError::Config(format!(
                "mapping.top_k = {} must be at most 64",
                m.top_k
            )));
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
    /// The frame was not tracked (the reason is in words).
    Lost {
        /// Frame index.
        frame: usize,
        /// Why.
        reason: String,
    },
    /// The frame became a keyframe.
    Keyframe {
        /// Keyframe id.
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
    /// A keyframe was segmented and fused into the map.
    Segmented {
        /// Keyframe id.
        keyframe: usize,
    },
    /// A keyframe could not be segmented or fused; it is left out of the map.
    SegmentationFailed {
        /// Keyframe id.
        keyframe: usize,
        /// What went wrong.
        message: String,
    },
}

/// Counters over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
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
}

struct WorkerResult {
    keyframe: usize,
    /// What went wrong segmenting or fusing it, if anything.
    result: std::result::Result<(), String>,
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
        mut segmenter: Box<dyn Segmenter>,
        mut truth: Option<LabelTruth>,
    ) -> Result<Self> {
        config.validate()?;
        let slam = Slam::new(camera, config.slam_config())?;
        let labels = segmenter.label_set().clone();
        let mut map = SemanticVoxelMap::new(config.map_config(), labels.len())?;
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
                            let mut segment_and_fuse = || -> std::result::Result<(), String> {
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
                                if let Some(gt) = truth.as_mut().and_then(|t| t(&frame)) {
                                    confusion
                                        .get_or_insert_with(|| ConfusionMatrix::new(classes, void))
                                        .add_images(&gt, &probabilities.argmax())
                                        .map_err(|e| format!("ground-truth labels: {e}"))?;
                                }
                                map.integrate(
                                    id as u64,
                                    &world_from_camera,
                                    &frame,
                                    &camera,
                                    &probabilities,
                                )
                                .map(|_| ())
                                .map_err(|e| e.to_string())
                            };
                            let result = segment_and_fuse();
                            let _ = result_tx.send(WorkerResult {
                                keyframe: id,
                                result,
                            });
                        }
                        Job::Reanchor(mut poses) => {
                            // Keyframes whose segmentation failed are not in the map.
                            let known = map.keyframe_poses();
                            poses.retain(|id, _| known.contains_key(id));
                            // Every id is known, so this cannot fail.
                            let _ = map.reanchor(&poses);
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
        PipelineStats {
            slam: self.slam.stats(),
            ..self.stats
        }
    }

    /// The settings.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Tracks a frame; keyframes go to the segmentation worker. Returns what happened,
    /// including keyframes the worker finished since the last call.
    pub fn push(&mut self, frame: RgbdFrame) -> Result<Vec<Event>> {
        let outcome = self.slam.track(&frame)?;
        let mut events = Vec::new();
        match (&outcome.state, outcome.world_from_camera) {
            (TrackingState::Lost(reason), _) => events.push(Event::Lost {
                frame: outcome.frame_index,
                reason: reason.to_string(),
            }),
            (_, Some(pose)) => events.push(Event::Tracked {
                frame: outcome.frame_index,
                world_from_camera: pose,
            }),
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
        if let Some(id) = outcome.keyframe {
            events.push(Event::Keyframe {
                id,
                frame: outcome.frame_index,
            });
            let pose = self.slam.keyframe_pose(id).unwrap_or_else(Se3::identity);
            self.backlog.push_back(Job::Keyframe {
                id,
                world_from_camera: pose,
                frame: Box::new(frame),
            });
        }
        if self.config.mapping.reanchor_every_loops > 0
            && self.loops_since_reanchor >= self.config.mapping.reanchor_every_loops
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
        // The backlog holds the newest keyframes, in order; the worker has all before them.
        let sent = self.slam.keyframes().len() - self.backlog.len();
        let poses: BTreeMap<u64, Se3> = (0..sent)
            .filter_map(|id| self.slam.keyframe_pose(id).map(|p| (id as u64, p)))
            .collect();
        for job in self.backlog.iter_mut() {
            if let Job::Keyframe {
                id,
                world_from_camera,
                ..
            } = job
            {
                if let Some(p) = self.slam.keyframe_pose(*id) {
                    *world_from_camera = p;
                }
            }
        }
        self.backlog.push_front(Job::Reanchor(poses));
        self.loops_since_reanchor = 0;
        self.stats.reanchors += 1;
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
        while let Ok(WorkerResult { keyframe, result }) = self.results.try_recv() {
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
        // Everything is queued: the final re-anchor covers every keyframe.
        let poses: BTreeMap<u64, Se3> = (0..self.slam.keyframes().len())
            .filter_map(|id| self.slam.keyframe_pose(id).map(|p| (id as u64, p)))
            .collect();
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
        let keyframes = self
            .slam
            .keyframes()
            .iter()
            .map(|k| KeyframeRecord {
                id: k.id,
                timestamp_s: k.timestamp_s,
                world_from_camera: self.slam.keyframe_pose(k.id).unwrap_or_else(Se3::identity),
            })
            .collect();
        let stats = self.stats();
        Ok(PipelineOutput {
            trajectory: self.slam.trajectory(),
            keyframes,
            map: output.map,
            stats,
            labels: self.labels,
            confusion_2d: output.confusion,
            segmentation_failures: self.failures,
        })
    }
}
