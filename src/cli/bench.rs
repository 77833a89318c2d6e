//! `pvmap bench`: pvmap's own speed, measured on the user's data.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{ensure, Result};
use clap::{Args, Subcommand};
use pvmap::core::{back_project, BackProjectOptions};

use super::sequence_args::SequenceArgs;

/// What to measure.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Reading + decoding RGB-D pairs and back-projecting them to point clouds.
    Io(IoArgs),
}

/// Arguments of `pvmap bench io`.
#[derive(Debug, Args)]
pub struct IoArgs {
    #[command(flatten)]
    sequence: SequenceArgs,
    /// Timed repetitions (frames are cycled).
    #[arg(long, default_value_t = 50)]
    repeats: usize,
}

fn median_ms(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2] * 1e3
}

/// Runs `pvmap bench ...`.
pub fn run(command: &BenchCommand) -> Result<ExitCode> {
    match command {
        BenchCommand::Io(args) => run_io(args),
    }
}

fn run_io(args: &IoArgs) -> Result<ExitCode> {
    ensure!(args.repeats > 0, "--repeats must be at least 1");
    let sequence = args.sequence.open()?;
    let options = BackProjectOptions::default();
    // Warm up caches and the thread pool.
    let frame = sequence.load_frame(0)?;
    back_project(
        &frame.depth_m,
        Some(&frame.rgb),
        sequence.camera(),
        &options,
    )?;

    let mut read = Vec::with_capacity(args.repeats);
    let mut project = Vec::with_capacity(args.repeats);
    let mut points = 0;
    for k in 0..args.repeats {
        let start = Instant::now();
        let frame = sequence.load_frame(k % sequence.len())?;
        read.push(start.elapsed().as_secs_f64());
        let start = Instant::now();
        let cloud = back_project(
            &frame.depth_m,
            Some(&frame.rgb),
            sequence.camera(),
            &options,
        )?;
        project.push(start.elapsed().as_secs_f64());
        points = cloud.len();
    }
    let camera = sequence.camera();
    println!(
        "frames {}x{}, {} repeats, {} threads",
        camera.width,
        camera.height,
        args.repeats,
        rayon::current_num_threads()
    );
    println!("read_decode_ms_median {:.3}", median_ms(read));
    println!(
        "back_project_ms_median {:.3} ({points} points)",
        median_ms(project)
    );
    Ok(ExitCode::SUCCESS)
}
