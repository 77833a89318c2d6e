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
    /// Rendering synthetic frames along a trajectory, and the sensor model.
    Render(RenderArgs),
}

/// Arguments of `pvmap bench render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Room: living-room, bedroom, office, random.
    #[arg(long, default_value = "living-room")]
    scene: String,
    /// Frames along the loop trajectory to time (spread over 30 s of motion).
    #[arg(long, default_value_t = 60)]
    frames: usize,
    /// Seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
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
        BenchCommand::Render(args) => run_render(args),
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

fn run_render(args: &RenderArgs) -> Result<ExitCode> {
    use pvmap::sim::{
        generate_trajectory, render, MotionConfig, ScenePreset, SensorModel, TrajectoryKind,
    };
    ensure!(args.frames > 0, "--frames must be at least 1");
    let preset = ScenePreset::from_name(&args.scene).ok_or_else(|| {
        anyhow::anyhow!(
            "--scene {}: choose living-room, bedroom, office or random",
            args.scene
        )
    })?;
    let scene = preset.build(args.seed);
    let camera = pvmap::core::CameraPreset::PrimeSense.camera();
    // 900 frames is 30 s at 30 Hz; time an evenly spaced subset of them.
    let all = generate_trajectory(
        TrajectoryKind::Loop,
        &scene.free_space(),
        &scene.interior(),
        900,
        30.0,
        &MotionConfig::default(),
        args.seed,
        &pvmap::sim::interior_raycast(scene.interior()),
    );
    let step = (all.len() / args.frames).max(1);
    let poses: Vec<_> = all.iter().step_by(step).take(args.frames).collect();
    let sensor = SensorModel::kinect();
    render(&scene, &camera, poses[0]); // warm-up
    let (mut render_s, mut sensor_s) = (Vec::new(), Vec::new());
    for (i, pose) in poses.iter().enumerate() {
        let start = Instant::now();
        let frame = render(&scene, &camera, pose);
        render_s.push(start.elapsed().as_secs_f64());
        let start = Instant::now();
        let _ = sensor.apply(&frame, args.seed, i as u64);
        sensor_s.push(start.elapsed().as_secs_f64());
    }
    let p90 = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v[(v.len() * 9 / 10).min(v.len() - 1)] * 1e3
    };
    println!(
        "{} frames of {} at 640x480 ({} objects), {} threads",
        poses.len(),
        preset.name(),
        scene.objects().len(),
        rayon::current_num_threads()
    );
    println!(
        "render_ms_median {:.2} (p90 {:.2})",
        median_ms(render_s.clone()),
        p90(&render_s)
    );
    println!(
        "sensor_ms_median {:.2} (p90 {:.2})",
        median_ms(sensor_s.clone()),
        p90(&sensor_s)
    );
    Ok(ExitCode::SUCCESS)
}
