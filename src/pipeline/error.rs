//! [`PipelineError`]: what can go wrong in a pipeline, each cause typed with its source.

use super::checkpoint::CheckpointFault;
use super::memory;
use super::FrameIndex;

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PipelineError {
    /// A config file is not valid TOML for [`PipelineConfig`](super::PipelineConfig).
    #[error("{}: {source}", .file.display())]
    ConfigFile {
        /// The config file.
        file: std::path::PathBuf,
        /// The parser's error (line, column and what it expected).
        #[source]
        source: toml::de::Error,
    },
    /// The map a run resumes does not have the segmenter's classes.
    #[error(
        "the checkpoint's map has {map_classes} classes but the segmenter {segmenter_classes}"
    )]
    ClassMismatch {
        /// Classes of the resumed map.
        map_classes: usize,
        /// Classes of the segmenter.
        segmenter_classes: usize,
    },
    /// A setting is out of range (named by its path in the config, and the file it came from
    /// where there is one).
    #[error("{}config: {setting}", .file.as_ref().map(|f| format!("{}: ", f.display())).unwrap_or_default())]
    Setting {
        /// Which setting and why (in the message, so not also a source).
        setting: pvmap_core::config::InvalidSetting,
        /// The config file.
        file: Option<std::path::PathBuf>,
    },
    /// SLAM failed.
    #[error(transparent)]
    Slam(#[from] pvmap_slam::SlamError),
    /// The map failed.
    #[error(transparent)]
    Map(#[from] pvmap_map::MapError),
    /// The segmenter failed.
    #[error(transparent)]
    Semantics(#[from] pvmap_semantics::SemanticsError),
    /// A keyframe's ground-truth labels (for the 2D scores) do not fit its prediction.
    #[error("ground-truth labels: {0}")]
    Truth(#[source] pvmap_semantics::SemanticsError),
    /// The segmentation worker thread panicked.
    #[error("the segmentation worker panicked")]
    WorkerPanicked,
    /// The segmentation worker thread stopped before the pipeline did.
    #[error("the segmentation worker stopped")]
    WorkerStopped,
    /// A thread of the run could not be started.
    #[error("cannot start the {what} thread: {source}")]
    Spawn {
        /// Which thread.
        what: &'static str,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The tracker anchored a frame to a keyframe its graph does not hold (a tracker fault).
    #[error(
        "the tracker anchored frame {frame} to keyframe {keyframe} that its graph does not hold"
    )]
    UnknownKeyframe {
        /// The frame.
        frame: FrameIndex,
        /// The keyframe it named.
        keyframe: pvmap_slam::KeyframeId,
    },
    /// A checkpoint could not be written or read.
    #[error("checkpoint {}: {source}", .path.display())]
    Checkpoint {
        /// The checkpoint folder or file.
        path: std::path::PathBuf,
        /// What went wrong.
        #[source]
        source: CheckpointFault,
    },
    /// The run's per-keyframe buffers cannot fit the memory budget
    /// ([`PipelineConfig::memory_limit_gb`](super::PipelineConfig::memory_limit_gb)).
    #[error(
        "{detail}: {needed} in all, but the memory limit is {limit}; raise it (memory_limit_gb \
         in the config, pvmap map --memory-limit GB) or lower mapping.max_kept_keyframes, raise \
         mapping.pixel_stride or give the segmenter a smaller input size",
        needed = memory::gb(*needed_bytes),
        limit = memory::gb(*limit_bytes)
    )]
    Memory {
        /// Bytes the plan needs.
        needed_bytes: u64,
        /// The budget, bytes.
        limit_bytes: u64,
        /// What needs them.
        detail: String,
    },
}

/// Result alias of the pipeline.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;
