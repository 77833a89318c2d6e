//! `pvmap bench track`: the SLAM front end (and loop closure) on synthetic or real sequences:
//! accuracy against ground truth (ATE, RPE over 1 s, per-pair errors on short sequences) and
//! time per frame.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use pvmap::core::trajectory::StampedPose;
use pvmap::core::{PinholeCamera, RgbdFrame, Trajectory};
use pvmap::slam::dense::DenseMode;
use pvmap::slam::eval::{absolute_trajectory_error, associate, relative_pose_error};
use pvmap::slam::{Slam, SlamConfig, TrackingState};

use super::sequence_args::SequenceArgs;

/// Arguments of `pvmap bench track`.
#[derive(Debug, Args)]
pub struct TrackArgs {
    /// A real sequence folder; without it, synthetic sequences of --scenes are rendered.
    #[arg(long)]
    sequence: Option<PathBuf>,
    /// Intrinsics for --sequence (preset or camera.toml; default as `pvmap info`).
    #[arg(long)]
    camera: Option<String>,
    /// Synthetic rooms, comma separated.
    #[arg(long, default_value = "living-room,bedroom,office")]
    scenes: String,
    /// Frames per synthetic sequence (default 900); with --sequence, the first this many
    /// (default all).
    #[arg(long)]
    frames: Option<usize>,
    /// Synthetic path: loop, sweep, hard or fast-rotation.
    #[arg(long, default_value = "loop")]
    trajectory: String,
    /// Real sensor effects on the synthetic frames, as `pvmap synth --effects` (rolling-shutter,
    /// exposure, vignetting, time-offset, misregistration, distortion, all); distorted frames
    /// are undistorted before tracking, as a sequence reader does.
    #[arg(long, default_value = "")]
    effects: String,
    /// Motion blur of the synthetic frames: sub-frames averaged (1: none).
    #[arg(long, default_value_t = 1)]
    motion_blur: u32,
    /// The colour camera's rolling-shutter readout the tracker compensates, seconds (default:
    /// the simulated one with `--effects rolling-shutter`, else none; 0: none).
    #[arg(long)]
    rolling_shutter_s: Option<f64>,
    /// Seed of the synthetic worlds.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Replace frames FROM..FROM+COUNT by blank ones (black, no depth), e.g. `400:30`, to
    /// exercise relocalisation.
    #[arg(long)]
    blank: Option<String>,
    /// Also run with loop closure and report both.
    #[arg(long)]
    loop_closure: bool,
    /// Dense refinement modes to run, comma separated: every-frame (the default), keyframes,
    /// off; with more than one, each runs on the same frames (an A/B of the refinement).
    #[arg(long, default_value = "every-frame")]
    dense: String,
    /// Feature extractor: pvmap (pure Rust) or opencv (needs the `opencv` build feature).
    #[arg(long, default_value = "pvmap")]
    extractor: String,
    /// Keyframe reuse fraction (0: off; default the tracker's, 0.5).
    #[arg(long)]
    keyframe_reuse: Option<f64>,
}

fn make_slam(extractor: &str, camera: &PinholeCamera, config: SlamConfig) -> Result<Slam> {
    match extractor {
        "pvmap" => Ok(Slam::new(*camera, config)?),
        #[cfg(feature = "opencv")]
        "opencv" => {
            let orb = pvmap::slam::opencv_orb::OpencvOrb::new(&config.orb)?;
            Ok(Slam::with_extractor(*camera, config, Box::new(orb))?)
        }
        #[cfg(not(feature = "opencv"))]
        "opencv" => bail!("--extractor opencv: this pvmap was built without the `opencv` feature"),
        other => bail!("--extractor {other}: choose pvmap or opencv"),
    }
}

/// A sequence to track: label, camera, frames, ground truth, frame rate.
type Run = (
    String,
    PinholeCamera,
    Vec<RgbdFrame>,
    Option<Trajectory>,
    f64,
);

struct RunResult {
    label: String,
    frames: usize,
    tracked: usize,
    lost: usize,
    relocalisations: usize,
    keyframes: usize,
    loops: usize,
    false_loops: usize,
    ate_m: Option<f64>,
    rpe_median_m: Option<f64>,
    track_ms: Vec<f64>,
    mapping_ms: Vec<f64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn p90(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[(v.len() * 9 / 10).min(v.len() - 1)]
}

fn parse_blank(spec: &Option<String>) -> Result<Option<(usize, usize)>> {
    let Some(s) = spec else { return Ok(None) };
    let (a, b) = s
        .split_once(':')
        .with_context(|| format!("--blank {s}: expected FROM:COUNT"))?;
    Ok(Some((
        a.parse()
            .with_context(|| format!("--blank {s}: FROM is not a number"))?,
        b.parse()
            .with_context(|| format!("--blank {s}: COUNT is not a number"))?,
    )))
}

fn blank_frame(frame: &RgbdFrame) -> RgbdFrame {
    let (w, h) = (frame.width(), frame.height());
    RgbdFrame {
        timestamp_s: frame.timestamp_s,
        rgb: pvmap::core::RgbImage::filled(w, h, [0, 0, 0]),
        depth_m: pvmap::core::DepthImage::filled(w, h, 0.0),
    }
}

/// What one run switches on.
#[derive(Debug, Clone, Copy)]
struct RunMode {
    loop_closure: bool,
    dense: DenseMode,
    keyframe_reuse: Option<f64>,
    rolling_shutter_readout_s: Option<f64>,
}

/// Tracks `frames` (one thread for the front end; the measured times are per frame).
fn run_slam(
    extractor: &str,
    label: &str,
    camera: &PinholeCamera,
    frames: &[RgbdFrame],
    ground_truth: Option<&Trajectory>,
    frame_rate_hz: f64,
    mode: RunMode,
) -> Result<RunResult> {
    let mut config = SlamConfig::default();
    config.loop_closure.enabled = mode.loop_closure;
    config.dense.mode = mode.dense;
    if let Some(f) = mode.keyframe_reuse {
        config.keyframe.reuse_fraction = f;
    }
    config.rolling_shutter_readout_s = mode.rolling_shutter_readout_s;
    if let Some(gt) = ground_truth {
        // Start in the ground truth's frame so the per-pair and loop checks can compare.
        if let Some(first) = frames.first().and_then(|f| gt.nearest(f.timestamp_s, 0.02)) {
            config.initial_world_from_camera = first.world_from_camera;
        }
    }
    let mut slam = make_slam(extractor, camera, config)?;
    let mut track_ms = Vec::new();
    let mut mapping_ms = Vec::new();
    for frame in frames {
        let outcome = slam.track(frame)?;
        track_ms.push(outcome.timings.features_ms + outcome.timings.tracking_ms);
        mapping_ms.push(outcome.timings.mapping_ms);
        tracing::debug!(
            "frame {}: {} features ms, matches {} inliers {} keyframe {:?}",
            outcome.frame_index,
            outcome.timings.features_ms,
            outcome.matches,
            outcome.inliers,
            outcome.keyframe
        );
        if let TrackingState::Lost(reason) = &outcome.state {
            tracing::info!("frame {}: lost ({reason})", outcome.frame_index);
        }
    }
    let trajectory = slam.trajectory();
    let stats = slam.stats();
    let mut result = RunResult {
        label: label.to_string(),
        frames: stats.frames,
        tracked: stats.tracked,
        lost: stats.lost,
        relocalisations: stats.relocalisations,
        keyframes: stats.keyframes,
        loops: stats.loop_closures,
        false_loops: 0,
        ate_m: None,
        rpe_median_m: None,
        track_ms,
        mapping_ms,
    };
    if let Some(gt) = ground_truth {
        let pairs = associate(gt, &trajectory, 0.01);
        if pairs.len() >= 3 {
            result.ate_m = absolute_trajectory_error(&pairs, false)
                .ok()
                .map(|(s, _)| s.rmse);
            let delta = frame_rate_hz.round().max(1.0) as usize;
            result.rpe_median_m = relative_pose_error(&pairs, delta).ok().map(|s| s.median);
        }
        // A loop closure is false when its measured relative pose is more than 10 cm or 5°
        // from the ground truth's.
        let keyframes = slam.keyframes();
        for closure in slam.loop_closures() {
            let (Some(a), Some(b)) = (
                gt.nearest(keyframes[closure.matched.0].timestamp_s, 0.01),
                gt.nearest(keyframes[closure.keyframe.0].timestamp_s, 0.01),
            ) else {
                continue;
            };
            let truth = a.world_from_camera.inverse() * b.world_from_camera;
            let edge = slam
                .graph()
                .edges()
                .iter()
                .find(|e| e.from == closure.matched.0 && e.to == closure.keyframe.0);
            if let Some(e) = edge {
                let err = truth.inverse() * e.measurement;
                if err.translation.vector.norm() > 0.10 || err.rotation.angle().to_degrees() > 5.0 {
                    result.false_loops += 1;
                }
            }
        }
        if frames.len() <= 20 {
            print_pairs(&trajectory, gt);
        }
    }
    Ok(result)
}

fn print_pairs(estimate: &Trajectory, gt: &Trajectory) {
    let pairs = associate(gt, estimate, 0.01);
    for (i, w) in pairs.windows(2).enumerate() {
        let truth = w[0].0.inverse() * w[1].0;
        let est = w[0].1.inverse() * w[1].1;
        let err = truth.inverse() * est;
        println!(
            "pair {i}->{}: motion {:.4} m {:.3} deg, error {:.2} mm {:.3} deg",
            i + 1,
            truth.translation.vector.norm(),
            truth.rotation.angle().to_degrees(),
            err.translation.vector.norm() * 1e3,
            err.rotation.angle().to_degrees()
        );
    }
}

fn print_result(r: &RunResult) {
    let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{:.4}", x));
    println!(
        "{}: frames {} tracked {} lost {} relocalised {} keyframes {} loops {} (false {}) \
         ATE_m {} RPE1s_median_m {} track_ms median {:.2} p90 {:.2} mapping_ms median {:.3} max {:.2}",
        r.label,
        r.frames,
        r.tracked,
        r.lost,
        r.relocalisations,
        r.keyframes,
        r.loops,
        r.false_loops,
        fmt(r.ate_m),
        fmt(r.rpe_median_m),
        median(r.track_ms.clone()),
        p90(r.track_ms.clone()),
        median(r.mapping_ms.clone()),
        r.mapping_ms.iter().copied().fold(0.0, f64::max),
    );
}

/// Runs `pvmap bench track`.
pub fn run(args: &TrackArgs) -> Result<ExitCode> {
    let blank = parse_blank(&args.blank)?;
    let mut runs: Vec<Run> = Vec::new();
    if let Some(path) = &args.sequence {
        let sequence = SequenceArgs::defaults(path.clone(), args.camera.clone()).open()?;
        let mut frames = Vec::with_capacity(sequence.len());
        for (i, f) in sequence
            .frames()
            .enumerate()
            .take(args.frames.unwrap_or(usize::MAX))
        {
            match f {
                Ok(f) => frames.push(f),
                Err(e) => eprintln!("skipping frame {i}: {e}"),
            }
        }
        let rate = sequence.frame_rate_hz().unwrap_or(30.0);
        runs.push((
            path.display().to_string(),
            *sequence.camera(),
            frames,
            sequence.ground_truth().cloned(),
            rate,
        ));
    } else {
        use pvmap::sim::{
            generate_trajectory, render_on_path, ScenePreset, SynthConfig, TrajectoryKind,
        };
        use rayon::prelude::*;
        let frame_count = args.frames.unwrap_or(900);
        ensure!(frame_count >= 2, "--frames must be at least 2");
        ensure!(args.motion_blur >= 1, "--motion-blur must be at least 1");
        let kind = TrajectoryKind::from_name(&args.trajectory).with_context(|| {
            format!(
                "--trajectory {}: choose loop, sweep, hard or fast-rotation",
                args.trajectory
            )
        })?;
        let capture = crate::cli::synth::parse_effects(&args.effects)?;
        for name in args
            .scenes
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
        {
            let Some(preset) = ScenePreset::from_name(name) else {
                bail!("--scenes {name}: choose living-room, bedroom, office or random");
            };
            let mut config = SynthConfig {
                scene: preset,
                frames: frame_count,
                seed: args.seed,
                trajectory: kind,
                capture,
                ..SynthConfig::default()
            };
            config.sensor.motion_blur_samples = args.motion_blur;
            let undistortion = capture
                .distortion
                .map(|d| pvmap::core::UndistortionMap::new(&config.camera, &d));
            let scene = preset.build(args.seed);
            let poses = generate_trajectory(
                kind,
                &scene.free_space(),
                &scene.interior(),
                frame_count,
                config.frame_rate_hz,
                &config.motion,
                args.seed,
                &pvmap::sim::interior_raycast(scene.interior()),
            );
            let frames: Vec<RgbdFrame> = (0..poses.len())
                .into_par_iter()
                .map(|i| {
                    let frame = render_on_path(&config, &scene, &poses, i).1;
                    match &undistortion {
                        Some(map) => RgbdFrame::new(
                            frame.timestamp_s,
                            map.undistort_rgb(&frame.rgb)?,
                            map.undistort_depth(&frame.depth_m)?,
                        ),
                        None => Ok(frame),
                    }
                })
                .collect::<std::result::Result<_, _>>()?;
            let gt = Trajectory::new(
                frames
                    .iter()
                    .zip(&poses)
                    .map(|(f, p)| StampedPose {
                        timestamp_s: f.timestamp_s,
                        world_from_camera: *p,
                    })
                    .collect(),
            )?;
            runs.push((
                format!("{}/{}", preset.name(), args.trajectory),
                config.camera,
                frames,
                Some(gt),
                config.frame_rate_hz,
            ));
        }
    }
    let simulated_readout_s =
        crate::cli::synth::parse_effects(&args.effects)?.rolling_shutter_readout_s;
    let readout_s = match args.rolling_shutter_s {
        Some(s) if s > 0.0 => Some(s),
        Some(_) => None,
        None if args.sequence.is_none() => simulated_readout_s,
        None => None,
    };
    let modes: Vec<(&str, DenseMode)> = args
        .dense
        .split(',')
        .map(|m| match m.trim() {
            "every-frame" => Ok(("every-frame", DenseMode::EveryFrame)),
            "keyframes" => Ok(("keyframes", DenseMode::Keyframes)),
            "off" => Ok(("off", DenseMode::Off)),
            other => bail!("--dense {other}: choose every-frame, keyframes or off"),
        })
        .collect::<Result<_>>()?;
    println!(
        "pvmap bench track: front end on one thread ({} rayon threads for the rest)",
        rayon::current_num_threads()
    );
    for (label, camera, mut frames, gt, rate) in runs {
        if let Some((from, count)) = blank {
            for f in frames.iter_mut().skip(from).take(count) {
                *f = blank_frame(f);
            }
        }
        for &(mode_name, mode) in &modes {
            let suffix = if modes.len() > 1 {
                format!(" [dense {mode_name}]")
            } else {
                String::new()
            };
            let odometry = run_slam(
                &args.extractor,
                &format!("{label} odometry{suffix}"),
                &camera,
                &frames,
                gt.as_ref(),
                rate,
                RunMode {
                    loop_closure: false,
                    dense: mode,
                    keyframe_reuse: args.keyframe_reuse,
                    rolling_shutter_readout_s: readout_s,
                },
            )?;
            print_result(&odometry);
            if args.loop_closure {
                let closed = run_slam(
                    &args.extractor,
                    &format!("{label} loop-closure{suffix}"),
                    &camera,
                    &frames,
                    gt.as_ref(),
                    rate,
                    RunMode {
                        loop_closure: true,
                        dense: mode,
                        keyframe_reuse: args.keyframe_reuse,
                        rolling_shutter_readout_s: readout_s,
                    },
                )?;
                print_result(&closed);
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
