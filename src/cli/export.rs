//! `pvmap export`: a sequence as pvmap loads it, written as a TUM-format folder.
//!
//! Frames come out as the tracker sees them: colour registered into the depth camera (7-Scenes,
//! ScanNet, a `[color]` table), lens distortion removed, depth in the depth factor 5000, with
//! `camera.toml`, `groundtruth.txt` (where the sequence has one) and the frame timestamps. Peers
//! measured against pvmap (`bench/compare_odometry.py`) read this folder, so both see the same
//! frames.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;
use pvmap::core::io::tum::TUM_DEPTH_FACTOR;
use pvmap::core::{StampedPose, Trajectory, TumWriter};

use super::sequence_args::SequenceArgs;

/// Arguments of `pvmap export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    #[command(flatten)]
    sequence: SequenceArgs,
    /// Output folder (a TUM-format sequence).
    #[arg(long)]
    out: PathBuf,
    /// Export only the first this many frames (default all).
    #[arg(long)]
    frames: Option<usize>,
}

/// Runs `pvmap export`.
pub fn run(args: &ExportArgs) -> Result<ExitCode> {
    let sequence = args.sequence.open()?;
    let count = args.frames.unwrap_or(sequence.len()).min(sequence.len());
    let mut writer = TumWriter::create(&args.out, *sequence.camera(), TUM_DEPTH_FACTOR)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut ground_truth = Vec::new();
    for i in 0..count {
        let frame = sequence.load_frame(i)?;
        let name = writer.write_images(&frame)?;
        writer.record(frame.timestamp_s, &name)?;
        // Exact for per-frame layouts; TUM's 100 Hz ground truth interpolated over 20 ms.
        if let Some(pose) = sequence.ground_truth_pose(i, 0.02) {
            ground_truth.push(StampedPose {
                timestamp_s: frame.timestamp_s,
                world_from_camera: pose,
            });
        }
    }
    let ground_truth = (!ground_truth.is_empty())
        .then(|| Trajectory::new(ground_truth))
        .transpose()?;
    let root = writer.finish(ground_truth.as_ref())?;
    println!(
        "{count} frames of {} ({}) written to {} as TUM{}",
        sequence.root().display(),
        sequence.layout(),
        root.display(),
        if ground_truth.is_some() {
            " with groundtruth.txt"
        } else {
            ""
        }
    );
    Ok(ExitCode::SUCCESS)
}
