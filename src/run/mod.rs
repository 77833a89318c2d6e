//! A whole run in the library: what `pvmap map` does, for code that embeds pvmap.
//!
//! A [`Runner`] owns the sequence, a frame loader (a second thread decoding a few frames
//! ahead), the [`Pipeline`], a [`CheckpointPolicy`] and a stop flag. [`Runner::run`] pushes
//! every frame, keeps what it skipped and lost, writes checkpoints, and returns a
//! [`RunOutcome`]; [`RunOutcome::write`] writes the trajectory, the keyframes, the map, the
//! pictures and the [`RunReport`] (`report.json`, `report.md`) into a folder.
//!
//! Resuming: with [`RunOptions::resume`] the runner goes on from the checkpoint in the policy's
//! folder. The checkpoint carries the runner's [`ResumeState`] (where in the sequence it was
//! taken, what was skipped and lost before) in its `run` field, which the pipeline stores
//! unread, so the resumed run's report covers the whole sequence, each frame once.
//!
//! Frame indices ([`FrameIndex`]) are positions in the sequence, counted from 0 over every
//! resumed run.
//!
//! ```no_run
//! use pvmap::core::{Sequence, SequenceOptions};
//! use pvmap::run::{CheckpointPolicy, RunOptions, Runner};
//!
//! let sequence = Sequence::open("my_sequence", &SequenceOptions::default())?;
//! let segmenter = pvmap::models::shipped_ade20k()?;
//! let options = RunOptions {
//!     checkpoints: CheckpointPolicy::every("out/checkpoint", 1000),
//!     ..RunOptions::default()
//! };
//! let runner = Runner::new(sequence, Box::new(segmenter), options)?;
//! let outcome = runner.run(|_progress| {})?;
//! let report = outcome.write("out")?;
//! println!("{}", report.to_markdown());
//! # Ok::<(), anyhow::Error>(())
//! ```

mod report;

use std::collections::HashMap;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use pvmap_core::{LabelImage, RgbdFrame, Sequence};
use pvmap_map::SemanticMesh;
use pvmap_semantics::{LabelSet, Segmenter};
use serde::{Deserialize, Serialize};

pub use crate::pipeline::FrameIndex;
use crate::pipeline::{
    Event, LabelTruth, Pipeline, PipelineConfig, PipelineError, PipelineOutput, PipelineStats,
};

pub use report::{
    class_fractions, ClassFraction, MapReport, MapScores, MeshReport, RunReport, Scores2d,
    SegmentationReport, SkippedEntryReport, Summary, TrackingReport, TrajectoryScores,
};

/// Errors of a run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunError {
    /// The pipeline failed (its message names the stage).
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// Reading or writing a file failed.
    #[error(transparent)]
    Core(#[from] pvmap_core::Error),
    /// The map could not be saved or written.
    #[error(transparent)]
    Map(#[from] pvmap_map::MapError),
    /// A picture could not be written.
    #[error(transparent)]
    Picture(#[from] crate::pictures::PictureError),
    /// The sequence has no frames.
    #[error("{path}: the sequence has no frames")]
    EmptySequence {
        /// The sequence folder.
        path: PathBuf,
    },
    /// A checkpoint cannot be resumed with this sequence.
    #[error("cannot resume from {}: {source}", .path.display())]
    Resume {
        /// The checkpoint folder.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: ResumeFault,
    },
    /// The map could not be meshed.
    #[error("no mesh: {source}")]
    Mesh {
        /// Why (kept by the outcome, which meshes once).
        #[source]
        source: Arc<pvmap_map::MapError>,
    },
    /// The frame loader thread could not be started.
    #[error("cannot start the frame loader: {source}")]
    Loader {
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The report could not be encoded.
    #[error("{path}: {source}")]
    Report {
        /// The report file.
        path: PathBuf,
        /// The encoder's error.
        #[source]
        source: serde_json::Error,
    },
}

/// Why a checkpoint cannot be resumed by a [`Runner`].
#[derive(Debug, thiserror::Error)]
pub enum ResumeFault {
    /// The checkpoint was not taken by a runner (no [`ResumeState`] in it).
    #[error("the checkpoint does not say where in the sequence it was taken")]
    NoRunState,
    /// Its run state is not a [`ResumeState`].
    #[error("its run state: {0}")]
    RunState(#[source] serde_json::Error),
    /// It was taken past the end of this sequence.
    #[error("taken at frame {frame} but {} has {frames} frames: another sequence?", .sequence.display())]
    PastTheEnd {
        /// The frame it was taken at.
        frame: FrameIndex,
        /// This sequence's folder.
        sequence: PathBuf,
        /// This sequence's frames.
        frames: usize,
    },
}

/// Result alias of a run.
pub type Result<T, E = RunError> = std::result::Result<T, E>;

/// When and where a run writes checkpoints.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckpointPolicy {
    /// The checkpoint folder (created when the first checkpoint is written).
    pub dir: PathBuf,
    /// A checkpoint after this many frames pushed since the last one (taken at the next
    /// tracked frame); `None`: never.
    pub every_frames: Option<NonZeroUsize>,
}

impl CheckpointPolicy {
    /// No checkpoints.
    pub fn never() -> Self {
        Self {
            dir: PathBuf::new(),
            every_frames: None,
        }
    }

    /// A checkpoint into `dir` every `frames` frames (`0`: never).
    pub fn every(dir: impl Into<PathBuf>, frames: usize) -> Self {
        Self {
            dir: dir.into(),
            every_frames: NonZeroUsize::new(frames),
        }
    }
}

impl Default for CheckpointPolicy {
    fn default() -> Self {
        Self::never()
    }
}

/// How a [`Runner`] runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The pipeline's settings.
    pub config: PipelineConfig,
    /// Checkpoints.
    pub checkpoints: CheckpointPolicy,
    /// Go on from the checkpoint in [`CheckpointPolicy::dir`] instead of starting over.
    pub resume: bool,
    /// Start at the ground truth's first pose, so the map lives in the ground truth's world
    /// (where the sequence has ground truth).
    pub start_at_ground_truth: bool,
    /// Score the segmenter in 2D on keyframes whose `labels/` image exists (only when the
    /// segmenter's label set is the one `labels/` holds, SUN RGB-D 37).
    pub score_2d: bool,
    /// Frames the loader decodes ahead of tracking (at least 1).
    pub prefetch_frames: usize,
    /// Each [`Event::Segmented`] carries the keyframe's label image (for a viewer, such as
    /// `pvmap::viewer` with the `rerun` feature; see [`Pipeline::set_keyframe_labels`]).
    pub keyframe_labels: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            config: PipelineConfig::default(),
            checkpoints: CheckpointPolicy::never(),
            resume: false,
            start_at_ground_truth: true,
            score_2d: true,
            prefetch_frames: 8,
            keyframe_labels: false,
        }
    }
}

/// Consecutive lost frames, with the first one's reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LostRun {
    /// The first lost frame.
    #[serde(rename = "first_frame", alias = "first")]
    pub first: FrameIndex,
    /// The last lost frame of the run.
    #[serde(rename = "last_frame", alias = "last")]
    pub last: FrameIndex,
    /// The first frame's timestamp, seconds.
    pub first_timestamp_s: f64,
    /// Why the first frame was lost.
    pub reason: String,
}

/// What a checkpoint keeps of the run that took it, beside the pipeline's state: where in the
/// sequence it was taken and what was skipped and lost before.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ResumeState {
    /// The frame at which it was taken (the last frame pushed, tracked); a resumed run pushes
    /// it again.
    pub sequence_index: FrameIndex,
    /// The sequence folder.
    pub sequence: String,
    /// Frames that could not be loaded or tracked, each with why.
    pub skipped: Vec<String>,
    /// Runs of lost frames.
    pub lost: Vec<LostRun>,
}

impl ResumeState {
    fn push_lost(&mut self, frame: FrameIndex, sequence: &Sequence, reason: String) {
        if let Some(run) = self.lost.last_mut() {
            if run.last.0 + 1 == frame.0 {
                run.last = frame;
                return;
            }
        }
        let first_timestamp_s = sequence
            .entries()
            .get(frame.0)
            .map_or(f64::NAN, |e| e.timestamp_s);
        self.lost.push(LostRun {
            first: frame,
            last: frame,
            first_timestamp_s,
            reason,
        });
    }
}

/// Time spent in each stage of a run (`report.json` `timing`). Loading runs on its own
/// thread and segmentation and fusion on the pipeline's worker, beside `push` (tracking and
/// queueing keyframes); `finish` drains the worker and re-anchors the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Wall time from the first frame to the finished map, seconds.
    pub wall_s: f64,
    /// Reading and decoding, per frame (`None` when the loader thread failed).
    pub load_ms_per_frame: Option<f64>,
    /// `Pipeline::push`, per frame.
    pub push_ms_per_frame: f64,
    /// `Pipeline::finish`, seconds.
    pub finish_s: f64,
    /// The segmenter, per segmented keyframe.
    pub segment_ms_per_keyframe: f64,
    /// Fusion into the map, per segmented keyframe.
    pub fuse_ms_per_keyframe: f64,
    /// What the figures cover.
    pub note: String,
}

/// Where a run is, after each frame.
#[derive(Debug)]
pub struct Progress<'a> {
    /// The frame just pushed.
    pub frame: FrameIndex,
    /// Frames in the sequence.
    pub frames: usize,
    /// Counters so far.
    pub stats: PipelineStats,
    /// What happened on it (empty when it could not be loaded or tracked).
    pub events: &'a [Event],
}

/// What watches a run as it goes (a viewer, a logger): it sees every frame as loaded, before
/// the pipeline takes it, and what happened on it after. Both methods do nothing by default.
/// [`Runner::run`] takes a closure for the second alone.
pub trait RunObserver {
    /// Frame `index`, loaded, before it is pushed (not called for a frame that could not be
    /// loaded).
    fn frame(&mut self, index: FrameIndex, frame: &RgbdFrame) {
        let _ = (index, frame);
    }

    /// After frame `progress.frame` was pushed (or skipped).
    fn progress(&mut self, progress: &Progress<'_>) {
        let _ = progress;
    }

    /// After the pipeline finished: what happened while it did
    /// ([`PipelineOutput::finish_events`]: the keyframes segmented after the last frame).
    fn finished(&mut self, events: &[Event]) {
        let _ = events;
    }
}

/// A closure as the observer of [`Runner::run`].
struct ProgressFn<F>(F);

impl<F: FnMut(&Progress<'_>)> RunObserver for ProgressFn<F> {
    fn progress(&mut self, progress: &Progress<'_>) {
        (self.0)(progress)
    }
}

/// A run: a sequence through a [`Pipeline`], with loader, checkpoints and a stop flag.
pub struct Runner {
    sequence: Sequence,
    pipeline: Pipeline,
    segmenter_name: String,
    state: ResumeState,
    notes: Vec<String>,
    checkpoints: CheckpointPolicy,
    prefetch_frames: usize,
    stop: Arc<AtomicBool>,
}

impl std::fmt::Debug for Runner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runner")
            .field("sequence", &self.sequence.root())
            .field("first_frame", &self.state.sequence_index)
            .finish_non_exhaustive()
    }
}

/// The `labels/` images of a sequence, by the colour image's timestamp (bits of the f64).
#[derive(Debug, Clone)]
pub struct LabelFiles {
    by_timestamp: HashMap<u64, PathBuf>,
}

impl LabelFiles {
    /// The sequence's `labels/` folder, `None` without one.
    pub fn of(sequence: &Sequence) -> Option<Self> {
        let dir = sequence.root().join("labels");
        if !dir.is_dir() {
            return None;
        }
        let by_timestamp = sequence
            .entries()
            .iter()
            .filter_map(|e| {
                let p = dir.join(e.rgb.path().file_name()?);
                p.is_file().then(|| (e.timestamp_s.to_bits(), p))
            })
            .collect();
        Some(Self { by_timestamp })
    }

    /// The label image of a frame (`None` where it has none or it cannot be read; a read
    /// error is logged naming the file).
    pub fn lookup(self) -> impl FnMut(&RgbdFrame) -> Option<LabelImage> + Send {
        move |frame: &RgbdFrame| {
            let path = self.by_timestamp.get(&frame.timestamp_s.to_bits())?;
            match pvmap_core::io::images::read_labels(path) {
                Ok(l) => Some(l),
                Err(e) => {
                    tracing::warn!("{e}");
                    None
                }
            }
        }
    }
}

impl Runner {
    /// A run of `sequence` through `segmenter`. With [`RunOptions::resume`] it reads the
    /// checkpoint and goes on from it; otherwise it starts at frame 0.
    pub fn new(
        sequence: Sequence,
        segmenter: Box<dyn Segmenter>,
        options: RunOptions,
    ) -> Result<Self> {
        if sequence.is_empty() {
            return Err(RunError::EmptySequence {
                path: sequence.root().to_path_buf(),
            });
        }
        let mut notes = Vec::new();
        let segmenter_name = segmenter.name().to_string();
        let labels = LabelFiles::of(&sequence);
        if labels.is_none() {
            notes.push("no labels/ folder: 2D segmentation scores are off".to_string());
        }
        // The labels/ of pvmap's sequences are SUN RGB-D 37 ids: they score a segmenter of
        // that set only.
        let sun = LabelSet::sun_rgbd_37();
        let predicts = segmenter.label_set().name().to_string();
        let truth = match labels {
            Some(_) if predicts != sun.name() => {
                notes.push(format!(
                    "the segmenter predicts {predicts}, labels/ holds {}: 2D segmentation scores are off",
                    sun.name()
                ));
                None
            }
            Some(files) if options.score_2d => Some(Box::new(files.lookup()) as LabelTruth),
            _ => None,
        };
        let checkpoint_dir = options.checkpoints.dir.clone();
        let (pipeline, state) = if options.resume {
            let bad = |source: ResumeFault| RunError::Resume {
                path: checkpoint_dir.clone(),
                source,
            };
            let (mut pipeline, checkpoint) = Pipeline::resume(
                *sequence.camera(),
                options.config,
                segmenter,
                truth,
                &checkpoint_dir,
            )?;
            pipeline.set_keyframe_labels(options.keyframe_labels);
            let Some(state) = checkpoint.run else {
                return Err(bad(ResumeFault::NoRunState));
            };
            let state: ResumeState =
                serde_json::from_value(state).map_err(|e| bad(ResumeFault::RunState(e)))?;
            let index = state.sequence_index;
            if index.0 >= sequence.len() {
                return Err(bad(ResumeFault::PastTheEnd {
                    frame: index,
                    sequence: sequence.root().to_path_buf(),
                    frames: sequence.len(),
                }));
            }
            notes.push(format!(
                "resumed from the checkpoint at frame {index} ({} frames pushed before)",
                checkpoint.frames_pushed
            ));
            (pipeline, state)
        } else {
            let mut pipeline =
                Pipeline::with_truth(*sequence.camera(), options.config, segmenter, truth)?;
            pipeline.set_keyframe_labels(options.keyframe_labels);
            if options.start_at_ground_truth {
                if let Some(pose) = sequence.ground_truth_pose(0, 0.02) {
                    pipeline.set_initial_pose(pose);
                }
            }
            let state = ResumeState {
                sequence: sequence.root().display().to_string(),
                ..ResumeState::default()
            };
            (pipeline, state)
        };
        Ok(Self {
            sequence,
            pipeline,
            segmenter_name,
            state,
            notes,
            checkpoints: options.checkpoints,
            prefetch_frames: options.prefetch_frames.max(1),
            stop: Arc::new(AtomicBool::new(false)),
        })
    }

    /// The first frame this run pushes (0, or a resumed checkpoint's frame).
    pub fn first_frame(&self) -> FrameIndex {
        self.state.sequence_index
    }

    /// The sequence.
    pub fn sequence(&self) -> &Sequence {
        &self.sequence
    }

    /// Notes so far (they go into the report).
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// Adds a note to the report.
    pub fn add_note(&mut self, note: impl Into<String>) {
        self.notes.push(note.into());
    }

    /// The stop flag: set it (from a signal handler or another thread) and the run stops
    /// before its next frame, finishing the map with what was pushed.
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Pushes every frame from [`Runner::first_frame`] on, calling `progress` after each, and
    /// finishes the pipeline. A frame that cannot be loaded or tracked is skipped and named in
    /// the outcome; a checkpoint that cannot be written is noted and the run goes on.
    pub fn run(self, progress: impl FnMut(&Progress<'_>)) -> Result<RunOutcome> {
        self.run_observed(&mut ProgressFn(progress))
    }

    /// [`Runner::run`] with an observer that also sees each frame before it is pushed.
    pub fn run_observed(mut self, observer: &mut dyn RunObserver) -> Result<RunOutcome> {
        let (tx, rx) = std::sync::mpsc::sync_channel(self.prefetch_frames);
        let loader_sequence = self.sequence.clone();
        let first = self.state.sequence_index.0;
        // The loader returns the seconds it spent reading and decoding.
        let loader = std::thread::Builder::new()
            .name("pvmap-load".into())
            .spawn(move || {
                let mut load_s = 0.0;
                for i in first..loader_sequence.len() {
                    let started = Instant::now();
                    let frame = loader_sequence.load_frame(i);
                    load_s += started.elapsed().as_secs_f64();
                    if tx.send((i, frame)).is_err() {
                        break;
                    }
                }
                load_s
            })
            .map_err(|source| RunError::Loader { source })?;
        let start = Instant::now();
        let mut since_checkpoint = 0usize;
        let mut push_s = 0.0;
        let mut interrupted = false;
        let frames = self.sequence.len();
        for (i, frame) in rx {
            let index = FrameIndex(i);
            if self.stop.load(Ordering::SeqCst) {
                self.notes.push(format!(
                    "interrupted at frame {i}: outputs hold what was done"
                ));
                interrupted = true;
                break;
            }
            let mut events = Vec::new();
            match frame {
                Ok(frame) => {
                    observer.frame(index, &frame);
                    let started = Instant::now();
                    let pushed = self.pipeline.push(frame);
                    push_s += started.elapsed().as_secs_f64();
                    match pushed {
                        Ok(e) => {
                            events = e;
                            since_checkpoint += 1;
                        }
                        Err(PipelineError::Slam(e)) => {
                            self.state.skipped.push(format!("frame {i}: {e}"))
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
                Err(e) => self.state.skipped.push(format!("frame {i}: {e}")),
            }
            let mut tracked = false;
            for event in &events {
                match event {
                    Event::Lost { reason, .. } => {
                        self.state
                            .push_lost(index, &self.sequence, reason.to_string())
                    }
                    Event::Tracked { .. } => tracked = true,
                    _ => {}
                }
            }
            if let Some(every) = self.checkpoints.every_frames {
                if since_checkpoint >= every.get() && tracked {
                    self.state.sequence_index = index;
                    // The pipeline stores the run's state unread.
                    let taken = serde_json::to_value(&self.state)
                        .map_err(|e| e.to_string())
                        .and_then(|state| {
                            self.pipeline
                                .checkpoint(&self.checkpoints.dir, Some(state))
                                .map_err(|e| e.to_string())
                        });
                    if let Err(e) = taken {
                        tracing::warn!("no checkpoint this time: {e}");
                    }
                    since_checkpoint = 0;
                }
            }
            observer.progress(&Progress {
                frame: index,
                frames,
                stats: self.pipeline.stats(),
                events: &events,
            });
        }
        let load_s = loader.join().ok();
        let finishing = Instant::now();
        let output = self.pipeline.finish()?;
        let finish_s = finishing.elapsed().as_secs_f64();
        observer.finished(&output.finish_events);
        let wall_s = start.elapsed().as_secs_f64();
        let s = output.stats;
        let per_frame = 1e3 / s.slam.frames.max(1) as f64;
        let per_keyframe = 1e-3 / s.segmented.max(1) as f64;
        let timing = Timing {
            wall_s,
            load_ms_per_frame: load_s.map(|l| l * per_frame),
            push_ms_per_frame: push_s * per_frame,
            finish_s,
            segment_ms_per_keyframe: s.segment_us as f64 * per_keyframe,
            fuse_ms_per_keyframe: s.fuse_us as f64 * per_keyframe,
            note: "load runs on its own thread and the segmenter and fusion on the worker, \
                   beside push (tracking and queueing keyframes); finish drains the worker and \
                   re-anchors the map"
                .into(),
        };
        Ok(RunOutcome {
            sequence: self.sequence,
            output,
            segmenter: self.segmenter_name,
            skipped: self.state.skipped,
            lost: self.state.lost,
            notes: self.notes,
            timing,
            interrupted,
            mesh: std::sync::OnceLock::new(),
        })
    }
}

/// What a run produced.
#[derive(Debug)]
pub struct RunOutcome {
    /// The sequence.
    pub sequence: Sequence,
    /// The pipeline's output: trajectory, keyframes, map, counters, 2D scores.
    pub output: PipelineOutput,
    /// The segmenter's name.
    pub segmenter: String,
    /// Frames that could not be loaded or tracked, each with why.
    pub skipped: Vec<String>,
    /// Runs of lost frames.
    pub lost: Vec<LostRun>,
    /// Notes for the report.
    pub notes: Vec<String>,
    /// Time of each stage.
    pub timing: Timing,
    /// Whether the stop flag ended the run early.
    pub interrupted: bool,
    /// The map's semantic mesh, once extracted (or why it could not be).
    mesh: std::sync::OnceLock<std::result::Result<SemanticMesh, Arc<pvmap_map::MapError>>>,
}

impl RunOutcome {
    /// Writes `trajectory.tum`, `keyframes.tum`, `map.pvmap`, `labels.tsv` (the label set),
    /// `map.ply`, `mesh.ply` (the semantic mesh), the pictures
    /// (`trajectory.png`, `map.png`, `confusion.png`), `report.json` and `report.md` into
    /// `out` (created if needed), and returns the report.
    pub fn write(&self, out: impl AsRef<Path>) -> Result<RunReport> {
        report::write_outputs(out.as_ref(), self)
    }

    /// The report, without writing anything (no pictures; the 3D scores read
    /// `gt_cloud.ply` where the sequence has one).
    pub fn report(&self) -> RunReport {
        report::build(self).0
    }

    /// The map's semantic mesh at the map's own TSDF settings
    /// ([`SemanticVoxelMap::semantic_mesh`](pvmap_map::SemanticVoxelMap::semantic_mesh)),
    /// extracted by the first call (or by [`RunOutcome::write`]) and kept. A map that cannot be
    /// meshed (one resumed from a version-4 checkpoint that froze keyframes) says why.
    pub fn semantic_mesh(&self) -> Result<&SemanticMesh> {
        let map = &self.output.map;
        self.mesh
            .get_or_init(|| map.semantic_mesh(&map.tsdf_config()).map_err(Arc::new))
            .as_ref()
            .map_err(|source| RunError::Mesh {
                source: Arc::clone(source),
            })
    }
}
