//! `pvmap bench memory`: memory over a long run — a synthetic loop replayed lap after lap
//! through the whole pipeline (oracle segmenter), with the process's resident and peak memory
//! printed against frames.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{ensure, Result};
use clap::Args;
use pvmap::core::{RgbdFrame, Sequence, SequenceOptions};
use pvmap::pipeline::Pipeline;
use pvmap::semantics::{LabelSet, OracleConfig, OracleSegmenter};

/// Arguments of `pvmap bench memory`.
#[derive(Debug, Args)]
pub struct MemoryArgs {
    /// Frames to run in all (the loop is replayed, timestamps continuing).
    #[arg(long, default_value_t = 20_000)]
    frames: usize,
    /// Frames of the synthetic living-room loop that is replayed.
    #[arg(long, default_value_t = 900)]
    loop_frames: usize,
    /// Print a row every this many frames.
    #[arg(long, default_value_t = 1000)]
    every: usize,
    /// A pipeline config (TOML), e.g. with a keyframe budget.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the loop is rendered (reused when it is already there).
    #[arg(long, default_value = "bench/.cache/memory-loop")]
    work: PathBuf,
}

/// (resident, peak resident) memory of this process in MiB, from /proc/self/status.
pub fn rss_mib() -> (f64, f64) {
    let text = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .map_or(f64::NAN, |kib| kib / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Runs `pvmap bench memory`.
pub fn run(args: &MemoryArgs) -> Result<ExitCode> {
    ensure!(args.loop_frames >= 2, "--loop-frames must be at least 2");
    ensure!(args.every > 0, "--every must be at least 1");
    let config = super::map::read_config(args.config.as_deref())?;
    if !args.work.join("rgb.txt").is_file() {
        eprintln!(
            "rendering a {}-frame living-room loop into {}",
            args.loop_frames,
            args.work.display()
        );
        let synth = pvmap::sim::SynthConfig {
            frames: args.loop_frames,
            gt_cloud_spacing_m: None,
            ..pvmap::sim::SynthConfig::default()
        };
        pvmap::sim::synthesize(&synth, &args.work, &mut |_, _| {})?;
    }
    let sequence = Sequence::open(&args.work, &SequenceOptions::default())?;
    let n = sequence.len();
    let t0 = sequence.entries()[0].timestamp_s;
    let period_s = 1.0 / sequence.frame_rate_hz().unwrap_or(30.0);
    let labels: Vec<PathBuf> = sequence
        .entries()
        .iter()
        .map(|e| {
            sequence
                .root()
                .join("labels")
                .join(e.rgb.path().file_name().unwrap_or_default())
        })
        .collect();
    let truth = move |f: &RgbdFrame| {
        let k = ((f.timestamp_s - t0) / period_s).round().max(0.0) as usize % n;
        pvmap::core::io::images::read_labels(&labels[k]).ok()
    };
    let oracle = OracleSegmenter::new(
        LabelSet::sun_rgbd_37(),
        OracleConfig::default(),
        Box::new(truth),
    );
    let mut pipeline = Pipeline::new(*sequence.camera(), config, Box::new(oracle))?;
    if let Some(pose) = sequence.ground_truth_pose(0, 0.02) {
        pipeline.set_initial_pose(pose);
    }
    // Frames decoded on a second thread, a few ahead.
    let (tx, rx) = std::sync::mpsc::sync_channel(8);
    let total = args.frames;
    let loader_sequence = sequence.clone();
    let loader = std::thread::spawn(move || {
        for k in 0..total {
            let frame = loader_sequence.load_frame(k % n).map(|mut f| {
                f.timestamp_s = t0 + k as f64 * period_s;
                f
            });
            if tx.send(frame).is_err() {
                break;
            }
        }
    });
    println!("| frames | keyframes | loop closures | lost | RSS MiB | peak RSS MiB | frames/s |");
    println!("|---:|---:|---:|---:|---:|---:|---:|");
    let start = Instant::now();
    let mut last = (Instant::now(), 0usize);
    for (k, frame) in rx.into_iter().enumerate() {
        pipeline.push(frame?)?;
        let done = k + 1;
        if done % args.every == 0 || done == total {
            let s = pipeline.stats().slam;
            let (rss, peak) = rss_mib();
            let rate = (done - last.1) as f64 / last.0.elapsed().as_secs_f64().max(1e-9);
            last = (Instant::now(), done);
            println!(
                "| {done} | {} | {} | {} | {rss:.0} | {peak:.0} | {rate:.1} |",
                s.keyframes, s.loop_closures, s.lost
            );
        }
    }
    loader
        .join()
        .map_err(|_| anyhow::anyhow!("the frame loader thread panicked"))?;
    let output = pipeline.finish()?;
    let (rss, peak) = rss_mib();
    println!(
        "finished {} frames in {:.0} s: {} keyframes, map {} voxels ({:.1} MiB, frozen base \
         {:.1} MiB of {} keyframes) + kept observations {:.1} MiB of {} keyframes; RSS \
         {rss:.0} MiB, peak {peak:.0} MiB",
        output.stats.slam.frames,
        start.elapsed().as_secs_f64(),
        output.stats.slam.keyframes,
        output.map.voxel_count(),
        output.map.voxel_memory_bytes() as f64 / 1048576.0,
        output.map.frozen_memory_bytes() as f64 / 1048576.0,
        output.map.frozen_observations().len(),
        output.map.observation_bytes() as f64 / 1048576.0,
        output.map.observation_poses().len(),
    );
    Ok(ExitCode::SUCCESS)
}
