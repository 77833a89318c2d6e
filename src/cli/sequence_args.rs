//! Arguments shared by every command that opens a sequence.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use pvmap::core::{CameraChoice, CameraPreset, Sequence, SequenceOptions};

/// How to open a sequence.
#[derive(Debug, Clone, Args)]
pub struct SequenceArgs {
    /// The sequence: a folder (TUM, Redwood/ICL-NUIM, 3DMatch/7-Scenes or ScanNet layout), or
    /// a robot recording (a ROS 1 `.bag` or an `.mcap` file).
    pub sequence: PathBuf,
    /// Intrinsics: a preset (freiburg1, freiburg2, freiburg3, primesense) or a camera.toml
    /// path. Default: camera.toml beside the sequence, the layout's own file, a preset named
    /// by the sequence, then primesense.
    #[arg(long)]
    pub camera: Option<String>,
    /// Raw depth units per metre (default: camera.toml's, else 5000 for TUM, 1000 otherwise).
    #[arg(long)]
    pub depth_factor: Option<f32>,
    /// Largest colour-depth time difference when pairing TUM images, in seconds.
    #[arg(long, default_value_t = 0.02)]
    pub max_time_difference_s: f64,
    /// Frame rate for layouts without timestamps, in Hz.
    #[arg(long, default_value_t = 30.0)]
    pub frame_rate_hz: f64,
    /// Fail on the first bad list line, timestamp out of order or missing image, instead of
    /// leaving it out (what is left out is printed and reported).
    #[arg(long)]
    pub strict: bool,
    /// A recording's colour topic (default: the one colour image topic, found by type and
    /// encoding).
    #[arg(long)]
    pub rgb_topic: Option<String>,
    /// A recording's depth topic (default: the one depth image topic, found by type and
    /// encoding).
    #[arg(long)]
    pub depth_topic: Option<String>,
}

impl SequenceArgs {
    /// The defaults of the flags for the sequence at `path` with intrinsics `camera` (for
    /// commands that open a sequence they did not take these flags for).
    pub fn defaults(path: PathBuf, camera: Option<String>) -> Self {
        Self {
            sequence: path,
            camera,
            depth_factor: None,
            max_time_difference_s: 0.02,
            frame_rate_hz: 30.0,
            strict: false,
            rgb_topic: None,
            depth_topic: None,
        }
    }

    /// Opens the sequence these arguments describe.
    pub fn open(&self) -> Result<Sequence> {
        let camera = match &self.camera {
            None => CameraChoice::Auto,
            Some(name) => match CameraPreset::from_name(name) {
                Some(preset) => CameraChoice::Preset(preset),
                None => {
                    let path = PathBuf::from(name);
                    if !path.is_file() {
                        bail!(
                            "--camera {name}: neither a preset (freiburg1, freiburg2, freiburg3, \
                             primesense) nor an existing camera file"
                        );
                    }
                    CameraChoice::File(path)
                }
            },
        };
        let options = SequenceOptions {
            camera,
            depth_factor: self.depth_factor,
            max_time_difference_s: self.max_time_difference_s,
            frame_rate_hz: self.frame_rate_hz,
            skip_bad_entries: !self.strict,
            rgb_topic: self.rgb_topic.clone(),
            depth_topic: self.depth_topic.clone(),
        };
        let sequence = Sequence::open(&self.sequence, &options)
            .with_context(|| format!("cannot open sequence {}", self.sequence.display()))?;
        for entry in sequence.skipped_entries() {
            eprintln!("left out: {entry}");
        }
        Ok(sequence)
    }
}
