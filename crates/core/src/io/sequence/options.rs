//! How a sequence is opened: its layout, where its camera comes from, and the options.

use std::fmt;
use std::path::PathBuf;

use super::DEFAULT_FRAME_RATE_HZ;
use crate::camera::{CameraPreset, PinholeCamera};
use crate::io::tum::DEFAULT_MAX_TIME_DIFFERENCE_S;

/// The on-disk layout of a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SequenceLayout {
    /// TUM RGB-D benchmark.
    Tum,
    /// Redwood / Open3D (and the ICL-NUIM folders of the same shape).
    Redwood,
    /// 3DMatch / 7-Scenes.
    ThreeDMatch,
    /// ScanNet's exported frames (`color/`, `depth/`, `pose/`, `intrinsic/`).
    ScanNet,
    /// A ROS 1 bag.
    RosBag,
    /// An MCAP file (ROS 2, or ROS 1 messages).
    Mcap,
}

impl fmt::Display for SequenceLayout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SequenceLayout::Tum => "TUM RGB-D",
            SequenceLayout::Redwood => "Redwood / ICL-NUIM",
            SequenceLayout::ThreeDMatch => "3DMatch / 7-Scenes",
            SequenceLayout::ScanNet => "ScanNet",
            SequenceLayout::RosBag => "ROS 1 bag",
            SequenceLayout::Mcap => "MCAP",
        })
    }
}

/// How the caller wants the intrinsics chosen.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum CameraChoice {
    /// camera.toml, then the layout's file, then a preset from the name, then PrimeSense.
    #[default]
    Auto,
    /// This preset.
    Preset(CameraPreset),
    /// This camera file.
    File(PathBuf),
    /// These intrinsics.
    Camera(PinholeCamera),
}

/// Where a sequence's intrinsics came from.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSource {
    /// Given by the caller.
    Explicit,
    /// A preset the caller chose.
    ChosenPreset(CameraPreset),
    /// A camera file (`camera.toml` beside the sequence, or one the caller named).
    CameraFile(PathBuf),
    /// The layout's own intrinsics file (3DMatch `camera-intrinsics.txt`, ScanNet
    /// `intrinsic/intrinsic_depth.txt`).
    LayoutFile(PathBuf),
    /// A TUM preset implied by the sequence's name.
    PresetFromName(CameraPreset),
    /// A recording's `sensor_msgs/CameraInfo` topic.
    Recording {
        /// The recording file.
        path: PathBuf,
        /// The `CameraInfo` topic.
        topic: String,
    },
    /// Nothing said otherwise: the PrimeSense default.
    Default,
}

impl fmt::Display for CameraSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CameraSource::Explicit => write!(f, "given explicitly"),
            CameraSource::ChosenPreset(p) => write!(f, "preset {} (chosen)", p.name()),
            CameraSource::CameraFile(p) => write!(f, "{}", p.display()),
            CameraSource::LayoutFile(p) => write!(f, "{}", p.display()),
            CameraSource::Recording { path, topic } => {
                write!(f, "{} topic {topic}", path.display())
            }
            CameraSource::PresetFromName(p) => {
                write!(f, "preset {} (from the sequence name)", p.name())
            }
            CameraSource::Default => write!(
                f,
                "PrimeSense default (no camera.toml and no sensor in the name; pass --camera)"
            ),
        }
    }
}

/// Options for [`Sequence::open`](super::Sequence::open); `Default` gives the documented defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceOptions {
    /// How intrinsics are chosen (default: [`CameraChoice::Auto`]).
    pub camera: CameraChoice,
    /// Raw depth units per metre; `None` takes camera.toml's, else the layout's default.
    pub depth_factor: Option<f32>,
    /// Largest colour–depth time difference for TUM association (default 0.02 s).
    pub max_time_difference_s: f64,
    /// Frame rate for layouts without timestamps (default 30 Hz).
    pub frame_rate_hz: f64,
    /// Leave out bad list lines and missing images, recording each in
    /// [`Sequence::skipped_entries`](super::Sequence::skipped_entries), instead of failing on
    /// the first (default false).
    pub skip_bad_entries: bool,
    /// A recording's colour topic; `None` finds it by message type and encoding.
    pub rgb_topic: Option<String>,
    /// A recording's depth topic; `None` finds it by message type and encoding.
    pub depth_topic: Option<String>,
}

impl Default for SequenceOptions {
    fn default() -> Self {
        Self {
            camera: CameraChoice::Auto,
            depth_factor: None,
            max_time_difference_s: DEFAULT_MAX_TIME_DIFFERENCE_S,
            frame_rate_hz: DEFAULT_FRAME_RATE_HZ,
            skip_bad_entries: false,
            rgb_topic: None,
            depth_topic: None,
        }
    }
}
