//! `pvmap synth`: render a synthetic RGB-D sequence with exact ground truth.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use pvmap::sim::{
    synthesize, CaptureEffects, ScenePreset, SensorModel, SynthConfig, TrajectoryKind,
};

/// Arguments of `pvmap synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Room: living-room, bedroom, office, or random (laid out from the seed).
    #[arg(long, default_value = "living-room")]
    scene: String,
    /// Number of frames (30 per second).
    #[arg(long, default_value_t = 900)]
    frames: usize,
    /// Seed of everything random.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Output folder (a TUM-format sequence).
    #[arg(long)]
    out: PathBuf,
    /// Sensor model: kinect or none (exact depth and colour).
    #[arg(long, default_value = "kinect")]
    noise: String,
    /// Camera path: loop, sweep, hard (fast spin, blank view, too close to a wall) or
    /// fast-rotation (60–100 °/s, as TUM fr1/rpy).
    #[arg(long, default_value = "loop")]
    trajectory: String,
    /// Motion blur: colour averaged over this many sub-frames of the motion (1: none).
    #[arg(long, default_value_t = 1)]
    motion_blur: u32,
    /// Real sensor effects, comma separated: rolling-shutter, exposure, vignetting,
    /// time-offset, misregistration, distortion, or all (each at a hand-held Kinect v1's
    /// size; see pvmap_sim::CaptureEffects::kinect).
    #[arg(long, default_value = "")]
    effects: String,
    /// Image size WIDTHxHEIGHT: the PrimeSense camera (640x480) scaled to it.
    #[arg(long, default_value = "640x480")]
    size: String,
    /// Ground-truth cloud spacing in metres (0: no cloud).
    #[arg(long, default_value_t = 0.01)]
    gt_spacing_m: f32,
}

/// The config these arguments describe.
pub fn config(args: &SynthArgs) -> Result<SynthConfig> {
    let scene = ScenePreset::from_name(&args.scene).ok_or_else(|| {
        anyhow!(
            "--scene {}: choose living-room, bedroom, office or random",
            args.scene
        )
    })?;
    let mut sensor = match args.noise.as_str() {
        "kinect" => SensorModel::kinect(),
        "none" => SensorModel::none(),
        other => return Err(anyhow!("--noise {other}: choose kinect or none")),
    };
    if args.motion_blur == 0 {
        return Err(anyhow!("--motion-blur must be at least 1"));
    }
    sensor.motion_blur_samples = args.motion_blur;
    let trajectory = TrajectoryKind::from_name(&args.trajectory).ok_or_else(|| {
        anyhow!(
            "--trajectory {}: choose loop, sweep, hard or fast-rotation",
            args.trajectory
        )
    })?;
    let (width, height) = args
        .size
        .split_once(['x', 'X'])
        .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
        .ok_or_else(|| anyhow!("--size {}: expected WIDTHxHEIGHT, as 640x480", args.size))?;
    let camera = pvmap::core::CameraPreset::PrimeSense
        .camera()
        .scaled_to(width, height)
        .with_context(|| format!("--size {}", args.size))?;
    Ok(SynthConfig {
        scene,
        camera,
        frames: args.frames,
        seed: args.seed,
        sensor,
        trajectory,
        capture: parse_effects(&args.effects)?,
        gt_cloud_spacing_m: (args.gt_spacing_m > 0.0).then_some(args.gt_spacing_m),
        ..SynthConfig::default()
    })
}

/// The capture effects a comma-separated `--effects` list names (empty: none).
pub fn parse_effects(list: &str) -> Result<CaptureEffects> {
    let kinect = CaptureEffects::kinect();
    let mut effects = CaptureEffects::default();
    for name in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        match name {
            "all" => effects = kinect,
            "rolling-shutter" => {
                effects.rolling_shutter_readout_s = kinect.rolling_shutter_readout_s
            }
            "exposure" => effects.exposure_gain_amplitude = kinect.exposure_gain_amplitude,
            "vignetting" => effects.vignetting = kinect.vignetting,
            "time-offset" => effects.color_time_offset_s = kinect.color_time_offset_s,
            "misregistration" => effects.depth_from_color = kinect.depth_from_color,
            "distortion" => effects.distortion = kinect.distortion,
            other => {
                return Err(anyhow!(
                    "--effects {other}: choose rolling-shutter, exposure, vignetting, \
                     time-offset, misregistration, distortion or all"
                ))
            }
        }
    }
    Ok(effects)
}

/// Runs `pvmap synth`.
pub fn run(args: &SynthArgs) -> Result<ExitCode> {
    let config = config(args)?;
    let bar = ProgressBar::new(config.frames as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames, {per_sec}, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let summary = synthesize(&config, &args.out, &mut |done, _| {
        bar.set_position(done as u64)
    })
    .with_context(|| format!("writing {}", args.out.display()))?;
    bar.finish_and_clear();
    println!(
        "{} frames of {} ({} objects) written to {} in {:.1} s; gt_cloud.ply has {} points",
        summary.frames,
        config.scene.name(),
        summary.objects,
        summary.root.display(),
        start.elapsed().as_secs_f64(),
        summary.gt_points
    );
    Ok(ExitCode::SUCCESS)
}
