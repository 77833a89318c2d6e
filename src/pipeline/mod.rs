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

use std::collections::VecDeque;
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;

use pvmap_core::{LabelImage, PinholeCamera, RgbdFrame, Se3, Trajectory};
use pvmap_map::{ObservationId, SemanticVoxelMap};
use pvmap_semantics::{ConfusionMatrix, LabelSet, Segmenter};
use pvmap_slam::{KeyframeId, LostReason, Slam, SlamStats, TrackingState};
use serde::{Deserialize, Serialize};

mod checkpoint;
mod config;
mod error;
mod memory;
mod worker;

use checkpoint::Prefix;
pub use checkpoint::{Checkpoint, CheckpointFault, CHECKPOINT_FILE};
pub use config::PipelineConfig;
pub use error::{PipelineError, Result};
pub use memory::MemoryPlan;
use worker::{Job, WorkerOutput, WorkerResult};

/// A frame's position in the input (0-based, over every resumed run).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
#[serde(transparent)]
pub struct FrameIndex(pub usize);

impl std::fmt::Display for FrameIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

/// What happened on a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The frame was tracked.
    Tracked {
        /// The frame's index in the input (over every resumed run).
        frame: FrameIndex,
        /// Its pose.
        world_from_camera: Se3,
    },
    /// The frame was not tracked.
    Lost {
        /// The frame's index in the input (over every resumed run).
        frame: FrameIndex,
        /// Why (its `Display` says it in words).
        reason: LostReason,
    },
    /// The frame became a keyframe.
    Keyframe {
        /// Keyframe id (the SLAM system's, counted from 0 in each resumed run).
        id: KeyframeId,
        /// The frame's index in the input (over every resumed run).
        frame: FrameIndex,
    },
    /// A loop closure moved keyframes.
    LoopClosure {
        /// The new keyframe.
        keyframe: KeyframeId,
        /// The older keyframe it matched.
        matched: KeyframeId,
    },
    /// A keyframe was segmented and fused into the map (also a frame where a keyframe was
    /// due and tracking reused an existing one instead: the map takes the same frames either
    /// way).
    Segmented {
        /// Its id in the map ([`SemanticVoxelMap::observation_poses`]): map ids count every
        /// fused frame, so they run ahead of keyframe ids once keyframes are reused.
        observation: ObservationId,
        /// The frame it was made from.
        frame: FrameIndex,
        /// The segmenter's most probable class at each pixel of the frame, where
        /// [`Pipeline::set_keyframe_labels`] asked for them (for viewers; `None` otherwise).
        labels: Option<Arc<LabelImage>>,
    },
    /// A keyframe could not be segmented or fused; it is left out of the map.
    SegmentationFailed {
        /// Its map id.
        observation: ObservationId,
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
    /// Frames at which tracking waited for the worker because the backlog's frames reached
    /// what the memory budget leaves them.
    pub memory_waits: usize,
    /// Map re-anchorings.
    pub reanchors: usize,
    /// Microseconds the worker spent in the segmenter (keyframes segmented so far).
    pub segment_us: u64,
    /// Microseconds the worker spent fusing keyframes into the map.
    pub fuse_us: u64,
}

impl PipelineStats {
    /// The counters of a run that resumed after `before` (the counters in its checkpoint):
    /// sums, the tracker's as [`SlamStats::resumed_after`] counts them.
    pub fn resumed_after(&self, before: &PipelineStats) -> PipelineStats {
        PipelineStats {
            slam: self.slam.resumed_after(&before.slam),
            segmented: before.segmented + self.segmented,
            segmentation_failures: before.segmentation_failures + self.segmentation_failures,
            delayed: before.delayed + self.delayed,
            memory_waits: before.memory_waits + self.memory_waits,
            reanchors: before.reanchors + self.reanchors,
            segment_us: before.segment_us + self.segment_us,
            fuse_us: before.fuse_us + self.fuse_us,
        }
    }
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
    /// What happened while finishing: the keyframes the worker segmented (or failed) after
    /// the last [`Pipeline::push`] returned.
    pub finish_events: Vec<Event>,
}

/// Ground-truth labels of a frame, for scoring the segmenter in 2D (optional).
pub type LabelTruth = Box<dyn FnMut(&RgbdFrame) -> Option<LabelImage> + Send>;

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
    counted_delayed: std::collections::BTreeSet<ObservationId>,
    /// What a resumed run carries over (empty for a fresh one).
    prefix: Prefix,
    /// Observations this run has handed to the map: the next one's map id is
    /// `prefix.observation_offset` plus this. Where each hangs in the SLAM graph travels with
    /// its job and stays with the map ([`SemanticVoxelMap::anchors`]).
    observations: u64,
    /// Whether the last frame pushed was tracked (checkpoints are taken only then).
    last_tracked: bool,
    /// The memory budget's plan (it bounds the backlog).
    memory: MemoryPlan,
    /// Whether keyframe jobs ask the worker for their label images.
    keyframe_labels: bool,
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

    fn build(
        camera: PinholeCamera,
        config: PipelineConfig,
        segmenter: Box<dyn Segmenter>,
        truth: Option<LabelTruth>,
        initial_map: Option<SemanticVoxelMap>,
    ) -> Result<Self> {
        config
            .validate()
            .map_err(|setting| PipelineError::Setting {
                setting,
                file: None,
            })?;
        let memory = MemoryPlan::new(&config, camera.width, camera.height, segmenter.as_ref())?;
        let slam = Slam::new(camera, config.tracking.clone())?;
        let labels = segmenter.label_set().clone();
        let map = match initial_map {
            Some(map) if map.classes() != labels.len() => {
                return Err(PipelineError::ClassMismatch {
                    map_classes: map.classes(),
                    segmenter_classes: labels.len(),
                })
            }
            Some(map) => map,
            None => SemanticVoxelMap::new(config.mapping, labels.len())?,
        };
        let (jobs, job_rx) = mpsc::sync_channel::<Job>(config.queue);
        let (result_tx, results) = mpsc::channel();
        let worker = worker::spawn(camera, segmenter, truth, map, job_rx, result_tx)?;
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
            observations: 0,
            last_tracked: false,
            memory,
            keyframe_labels: false,
        })
    }

    /// Sets the first keyframe's pose; false once a frame has been pushed.
    pub fn set_initial_pose(&mut self, world_from_camera: Se3) -> bool {
        self.slam.set_initial_pose(world_from_camera)
    }

    /// Whether each [`Event::Segmented`] from now on carries the keyframe's label image (its
    /// most probable class at every pixel of the frame, as a viewer shows it). Off by default:
    /// it costs the worker an argmax over the frame and the image's memory.
    pub fn set_keyframe_labels(&mut self, on: bool) {
        self.keyframe_labels = on;
    }

    /// The SLAM system (for its keyframes, graph and trajectory so far).
    pub fn slam(&self) -> &Slam {
        &self.slam
    }

    /// The memory the pipeline planned for its per-keyframe buffers, and its budget.
    pub fn memory(&self) -> &MemoryPlan {
        &self.memory
    }

    /// Counters so far, over every resumed run.
    pub fn stats(&self) -> PipelineStats {
        PipelineStats {
            slam: self.slam.stats(),
            ..self.stats
        }
        .resumed_after(&self.prefix.stats)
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
        // Every keyframe the tracker lists has a pose in its graph; one without is left out
        // rather than given a made-up pose.
        out.extend(self.slam.keyframes().iter().filter_map(|k| {
            Some(KeyframeRecord {
                id: offset + k.id.0,
                timestamp_s: k.timestamp_s,
                world_from_camera: self.slam.keyframe_pose(k.id)?,
            })
        }));
        out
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
                frame: FrameIndex(frame_offset + outcome.frame_index),
                reason: reason.clone(),
            }),
            (_, Some(pose)) => {
                self.last_tracked = true;
                events.push(Event::Tracked {
                    frame: FrameIndex(frame_offset + outcome.frame_index),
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
                frame: FrameIndex(frame_offset + outcome.frame_index),
            });
        }
        let anchor = outcome
            .anchor
            .filter(|_| outcome.keyframe.is_some() || outcome.reused_keyframe.is_some());
        if let Some(anchor) = anchor {
            let world_from_keyframe =
                self.slam
                    .keyframe_pose(anchor.keyframe)
                    .ok_or(PipelineError::UnknownKeyframe {
                        frame: FrameIndex(frame_offset + outcome.frame_index),
                        keyframe: anchor.keyframe,
                    })?;
            let id = ObservationId(self.prefix.observation_offset + self.observations);
            self.observations += 1;
            self.backlog.push_back(Job::Keyframe {
                id,
                frame_index: FrameIndex(frame_offset + outcome.frame_index),
                anchor,
                world_from_keyframe,
                frame: Box::new(frame),
                labels: self.keyframe_labels,
            });
        }
        if self
            .config
            .reanchor_every_loops
            .is_some_and(|n| self.loops_since_reanchor >= n.get())
        {
            self.queue_reanchor();
        }
        // Frames past what the budget leaves the backlog wait for the worker.
        let keep = self.memory.backlog_frames();
        if self.backlog.len() > keep {
            self.stats.memory_waits += 1;
        }
        self.feed(keep)?;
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

    /// Queues a re-anchor of the observations the worker already has, ahead of those still in
    /// the backlog (which take their keyframe's corrected pose now, before they are integrated).
    fn queue_reanchor(&mut self) {
        // A re-anchor still waiting carries older poses: this one supersedes it.
        let before = self.backlog.len();
        self.backlog.retain(|j| matches!(j, Job::Keyframe { .. }));
        self.stats.reanchors -= before - self.backlog.len();
        for job in self.backlog.iter_mut() {
            if let Job::Keyframe {
                anchor,
                world_from_keyframe,
                ..
            } = job
            {
                if let Some(pose) = self.slam.keyframe_pose(anchor.keyframe) {
                    *world_from_keyframe = pose;
                }
            }
        }
        self.backlog
            .push_front(Job::Reanchor(self.slam.keyframe_poses()));
        self.loops_since_reanchor = 0;
        self.stats.reanchors += 1;
    }

    /// Hands backlog jobs to the worker, waiting for room while more than `keep` remain.
    fn feed(&mut self, keep: usize) -> Result<()> {
        let Some(jobs) = self.jobs.clone() else {
            return Ok(());
        };
        while let Some(job) = self.backlog.pop_front() {
            if self.backlog.len() >= keep {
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
            Some(Err(_)) => PipelineError::WorkerPanicked,
            _ => PipelineError::WorkerStopped,
        }
    }

    fn drain(&mut self, events: &mut Vec<Event>) {
        while let Ok(WorkerResult {
            observation,
            frame,
            result,
            segment_us,
            fuse_us,
        }) = self.results.try_recv()
        {
            self.stats.segment_us += segment_us;
            self.stats.fuse_us += fuse_us;
            match result {
                Ok(labels) => {
                    self.stats.segmented += 1;
                    events.push(Event::Segmented {
                        observation,
                        frame,
                        labels: labels.map(Arc::new),
                    });
                }
                Err(error) => {
                    let message = with_sources(&error);
                    self.stats.segmentation_failures += 1;
                    self.failures
                        .push(format!("keyframe {observation}: {message}"));
                    events.push(Event::SegmentationFailed {
                        observation,
                        message,
                    });
                }
            }
        }
    }

    /// Segments every keyframe still waiting, re-anchors the map to the final keyframe poses,
    /// and returns the result.
    pub fn finish(mut self) -> Result<PipelineOutput> {
        self.feed(0)?;
        // Everything is queued: the final re-anchor covers every observation of this run (those
        // before a resumed checkpoint stay where it left them: the map file holds no anchors).
        if let Some(jobs) = &self.jobs {
            jobs.send(Job::Reanchor(self.slam.keyframe_poses()))
                .map_err(|_| PipelineError::WorkerStopped)?;
        }
        self.stats.reanchors += 1;
        self.jobs = None;
        let output = match self.worker.take().map(|h| h.join()) {
            Some(Ok(out)) => out,
            Some(Err(_)) => return Err(PipelineError::WorkerPanicked),
            None => return Err(PipelineError::WorkerStopped),
        };
        let mut finish_events = Vec::new();
        self.drain(&mut finish_events);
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
            finish_events,
        })
    }
}

/// An error's message followed by those of its sources that it does not already include.
fn with_sources(error: &dyn std::error::Error) -> String {
    let mut message = error.to_string();
    let mut source = error.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !message.contains(&text) {
            message = format!("{message}: {text}");
        }
        source = s.source();
    }
    message
}
