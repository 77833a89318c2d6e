//! `pvmap info`: what a sequence holds.

use std::process::ExitCode;

use anyhow::Result;
use clap::Args;
use pvmap::core::{is_valid_depth, Sequence};

use super::sequence_args::SequenceArgs;

/// Arguments of `pvmap info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    #[command(flatten)]
    sequence: SequenceArgs,
    /// Decode at most this many frames, evenly spaced, for the depth statistics (0: all).
    #[arg(long, default_value_t = 100)]
    sample_frames: usize,
}

/// Depth statistics over decoded frames.
struct DepthStats {
    frames_read: usize,
    valid_fraction: f64,
    median_depth_m: Option<f32>,
    failures: Vec<String>,
}

fn sample_indices(len: usize, max: usize) -> Vec<usize> {
    if max == 0 || len <= max {
        return (0..len).collect();
    }
    (0..max).map(|k| k * (len - 1) / (max - 1).max(1)).collect()
}

fn depth_stats(sequence: &Sequence, max_frames: usize) -> DepthStats {
    use rayon::prelude::*;
    let indices = sample_indices(sequence.len(), max_frames);
    let results: Vec<_> = indices
        .par_iter()
        .map(|&i| {
            sequence.load_frame(i).map(|frame| {
                let depth = frame.depth_m.as_slice();
                let valid: Vec<f32> = depth
                    .iter()
                    .copied()
                    .filter(|&d| is_valid_depth(d))
                    .collect();
                (valid.len(), depth.len(), valid)
            })
        })
        .collect();
    let (mut valid, mut total) = (0usize, 0usize);
    let mut sample = Vec::new();
    let mut failures = Vec::new();
    let mut frames_read = 0;
    for r in results {
        match r {
            Ok((v, t, depths)) => {
                valid += v;
                total += t;
                frames_read += 1;
                // A strided subsample keeps the median cheap on long sequences.
                sample.extend(depths.iter().step_by(97).copied());
            }
            Err(e) => failures.push(e.to_string()),
        }
    }
    sample.sort_by(f32::total_cmp);
    DepthStats {
        frames_read,
        valid_fraction: if total > 0 {
            valid as f64 / total as f64
        } else {
            0.0
        },
        median_depth_m: sample.get(sample.len() / 2).copied(),
        failures,
    }
}

/// Runs `pvmap info`.
pub fn run(args: &InfoArgs) -> Result<ExitCode> {
    let sequence = args.sequence.open()?;
    let camera = sequence.camera();
    println!("sequence      {}", sequence.root().display());
    println!("layout        {}", sequence.layout());
    let unpaired = sequence.unpaired_images();
    if unpaired > 0 {
        println!(
            "frames        {} ({unpaired} images without a partner)",
            sequence.len()
        );
    } else {
        println!("frames        {}", sequence.len());
    }
    let synthetic = if sequence.timestamps_synthesised() {
        " (no timestamps in this layout: synthesised at --frame-rate-hz)"
    } else {
        ""
    };
    println!("duration      {:.3} s{synthetic}", sequence.duration_s());
    match sequence.frame_rate_hz() {
        Some(hz) => println!("frame rate    {hz:.2} Hz (median)"),
        None => println!("frame rate    n/a (one frame)"),
    }
    println!("resolution    {}x{}", camera.width, camera.height);
    println!(
        "intrinsics    fx {} fy {} cx {} cy {}",
        camera.fx, camera.fy, camera.cx, camera.cy
    );
    println!("  from        {}", sequence.camera_source());
    if let Some(d) = sequence.distortion() {
        println!(
            "distortion    k1 {} k2 {} p1 {} p2 {} k3 {} (frames are undistorted when loaded)",
            d.k1, d.k2, d.p1, d.p2, d.k3
        );
    }
    if let Some(resample) = sequence.color_to_depth() {
        let (w, h) = resample.color_size();
        println!("colour        {w}x{h}, resampled into the depth camera when loaded");
    }
    println!("depth factor  {} units per metre", sequence.depth_factor());

    let stats = depth_stats(&sequence, args.sample_frames);
    let median = stats
        .median_depth_m
        .map(|d| format!(", median {d:.2} m"))
        .unwrap_or_default();
    println!(
        "valid depth   {:.1} % over {} of {} frames{median}",
        100.0 * stats.valid_fraction,
        stats.frames_read,
        sequence.len()
    );
    match sequence.ground_truth() {
        Some(gt) => {
            let covered = (0..sequence.len())
                .filter(|&i| sequence.ground_truth_pose(i, 0.1).is_some())
                .count();
            println!(
                "ground truth  yes: {} poses over {:.3} s, {covered} of {} frames covered",
                gt.len(),
                gt.duration_s(),
                sequence.len()
            );
            if let Some(deviation) = sequence.ground_truth_rotation_deviation() {
                println!(
                    "  rotations   largest deviation from a rotation {deviation:.2e} \
                     (each replaced by its nearest rotation)"
                );
            }
            let dropped = gt.repeated_timestamps_dropped();
            if dropped > 0 {
                println!(
                    "  repeats     {dropped} poses dropped: their timestamp repeated the pose \
                     before (the first is kept)"
                );
            }
        }
        None => println!("ground truth  none"),
    }
    if stats.failures.is_empty() {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!("{} frames could not be read:", stats.failures.len());
        for f in &stats.failures {
            eprintln!("  {f}");
        }
        Ok(ExitCode::FAILURE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sampling keeps the first and last frame and never exceeds the limit.
    #[test]
    fn sampling() {
        assert_eq!(sample_indices(3, 100), vec![0, 1, 2]);
        let s = sample_indices(1000, 10);
        assert_eq!(s.len(), 10);
        assert_eq!((s[0], s[9]), (0, 999));
        assert_eq!(sample_indices(5, 1), vec![0]);
    }
}
