//! `pvmap bench`: pvmap's own speed, measured on the user's data.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{ensure, Result};
use clap::{Args, Subcommand};
use pvmap::core::{back_project, BackProjectOptions};

use super::sequence_args::SequenceArgs;

mod map;
mod networks;
mod posegraph;

use map::run_map;
use networks::{run_onnx, run_pvnet};
use posegraph::run_posegraph;

/// What to measure.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Reading + decoding RGB-D pairs and back-projecting them to point clouds.
    Io(IoArgs),
    /// Rendering synthetic frames along a trajectory, and the sensor model.
    Render(RenderArgs),
    /// Optimise a g2o pose graph: iterations, time, and the final cost in g2o's and pvmap's
    /// conventions.
    Posegraph(PosegraphArgs),
    /// The semantic map on a synthetic sequence with the oracle segmenter: integration time,
    /// bytes per voxel, and 2D (per frame) against 3D (fused) mIoU, Full and TopK(4).
    Map(MapArgs),
    /// The SLAM front end on synthetic (default: three rooms, 900 frames each) or real
    /// sequences: ATE, RPE over 1 s, lost/relocalised frames, keyframes, loop closures, and
    /// tracking time per frame.
    Track(super::track::TrackArgs),
    /// Memory over a long run: a synthetic loop replayed through the whole pipeline, resident
    /// and peak memory against frames.
    Memory(super::memory::MemoryArgs),
    /// The Pixel-Voxel network's forward time on the CPU: PixelNet, VoxelNet, the fused
    /// network, and a whole `segment` call on a frame.
    Pvnet(PvnetArgs),
    /// An ONNX segmentation model's forward time in pvmap's engine (default: the shipped
    /// ADE20K model at 513×513), on an image stretched to the input size.
    Onnx(OnnxArgs),
}

/// Arguments of `pvmap bench onnx`.
#[derive(Debug, Args)]
pub struct OnnxArgs {
    /// A model card (default: the shipped ade20k).
    #[arg(long)]
    model: Option<std::path::PathBuf>,
    /// Input size ROWSxCOLUMNS or N (default: the card's).
    #[arg(long)]
    input_size: Option<String>,
    /// The most memory an ONNX segmenter's forward may hold, in GB (default: half this
    /// machine's); a larger input size is refused up front, naming what it would need.
    #[arg(long, value_name = "GB")]
    memory_limit: Option<f64>,
    /// The image (default: a synthetic 640×480 pattern).
    #[arg(long)]
    image: Option<std::path::PathBuf>,
    /// Timed repetitions (after one warm-up).
    #[arg(long, default_value_t = 7)]
    repeats: usize,
    /// Threads (default: rayon's, all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Also print the time of each operator kind (one profiled forward after the timing).
    #[arg(long)]
    profile: bool,
}

/// Arguments of `pvmap bench pvnet`.
#[derive(Debug, Args)]
pub struct PvnetArgs {
    /// Architecture: small (the CPU model) or paper-vgg16, paper-resnet18, paper-resnet34,
    /// paper-resnet101 (random weights; speed does not depend on them).
    #[arg(long, default_value = "small")]
    model: String,
    /// Network input ROWSxCOLUMNS (default: 224x288 for small, 512x512 for paper models).
    #[arg(long)]
    size: Option<String>,
    /// Frame size COLUMNSxROWS for the `segment` timing.
    #[arg(long, default_value = "320x240")]
    frame: String,
    /// Timed repetitions (after one warm-up).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Instead: load the PyTorch weights, inputs and outputs that `bench/compare_pvnet.py`
    /// wrote into this folder, time pvmap on the same inputs and compare the outputs.
    #[arg(long)]
    torch: Option<std::path::PathBuf>,
    /// Time the CPU engine only, not burn's forward (several times slower).
    #[arg(long)]
    no_burn: bool,
    /// The engine's kernels: portable, avx2-fma or avx512 (default: the best this CPU has).
    #[arg(long)]
    kernels: Option<String>,
}

/// Arguments of `pvmap bench posegraph`.
#[derive(Debug, Args)]
pub struct PosegraphArgs {
    /// The g2o file (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, FIX).
    #[arg(required_unless_present = "synthetic")]
    file: Option<std::path::PathBuf>,
    /// Instead of a file: synthetic sphere graphs (g2o's create_sphere shape, 50 nodes a
    /// ring) of these sizes, e.g. `1000,5000,10000,50000`; prints time per iteration against
    /// size as a table.
    #[arg(long, value_delimiter = ',', conflicts_with = "file")]
    synthetic: Vec<usize>,
    /// Repair information matrices that are not positive definite instead of refusing them.
    #[arg(long)]
    repair: bool,
    /// Iteration cap.
    #[arg(long, default_value_t = 100)]
    max_iterations: usize,
    /// Write the optimised graph here.
    #[arg(long)]
    out: Option<std::path::PathBuf>,
    /// Start from the chordal initialisation instead of the file's poses.
    #[arg(long)]
    chordal: bool,
    /// Factorise on all threads (faer's parallel kernels) instead of one
    /// (`SolverConfig::parallel_factorisation`).
    #[arg(long)]
    parallel_factorisation: bool,
    /// Chord steps at most after each iteration near the minimum (`SolverConfig::chord_steps`;
    /// 0: plain Levenberg–Marquardt).
    #[arg(long, default_value_t = pvmap::slam::SolverConfig::default().chord_steps)]
    chord_steps: usize,
    /// With --synthetic N (one size): write that sphere graph (its initial estimate the
    /// chained noisy odometry) as a g2o file here instead of timing, e.g. to compare
    /// initialisations on graphs with large rotation noise (`bench/compare_posegraph.py --init`).
    #[arg(long, requires = "synthetic")]
    write_synthetic: Option<std::path::PathBuf>,
    /// Rotation noise of each synthetic measurement, radians (per component).
    #[arg(long, default_value_t = 0.01)]
    rotation_noise_rad: f64,
    /// Translation noise of each synthetic measurement, metres (per component).
    #[arg(long, default_value_t = 0.05)]
    translation_noise_m: f64,
    /// Seed of the synthetic noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Skip the global-optimality certificate after the solve (`pvmap_slam::certificate`).
    #[arg(long)]
    no_certificate: bool,
}

/// Arguments of `pvmap bench map`.
#[derive(Debug, Args)]
pub struct MapArgs {
    /// Room: living-room, bedroom, office, random.
    #[arg(long, default_value = "living-room")]
    scene: String,
    /// Keyframes: every 10th frame of the loop trajectory.
    #[arg(long, default_value_t = 60)]
    keyframes: usize,
    /// Seed of the world, the path and the oracle.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Oracle label noise (fraction of pixels given a random label; with the default blobs
    /// the oracle's per-frame pixel accuracy is about 70 %).
    #[arg(long, default_value_t = 0.18)]
    label_noise: f32,
    /// Oracle boundary blobs per frame.
    #[arg(long, default_value_t = 200)]
    boundary_blobs: usize,
    /// Also print each class's 2D and fused 3D IoU.
    #[arg(long)]
    per_class: bool,
    /// Also write the TopK(4) map as a PLY here (x y z, label colour, label, confidence).
    #[arg(long)]
    write_ply: Option<std::path::PathBuf>,
    /// Probabilities at 1/N of the frame's resolution, as a segmenter at its native
    /// resolution gives them (the shipped networks output 1/4 to 1/5): the oracle's
    /// probabilities sampled at each N×N block's centre pixel, which the map reads by nearest
    /// neighbour. 1: the full 640×480.
    #[arg(long, default_value_t = 1)]
    probability_scale: u32,
    /// Integrate every N-th pixel in each direction (the map's `pixel_stride`; the pipeline's
    /// default is 2). 1: every pixel, the figure per full frame.
    #[arg(long, default_value_t = 1)]
    pixel_stride: usize,
    /// Instead of the synthetic room: real frames, every 10th of this sequence (it needs
    /// ground-truth poses), with synthetic 38-class probabilities (0.7 on a label constant over
    /// 16×16-pixel tiles); prints integration time and voxels only, as there are no labels.
    #[arg(long)]
    sequence: Option<std::path::PathBuf>,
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

pub(super) fn median_ms(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2] * 1e3
}

pub(super) fn p90_ms(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(f64::total_cmp);
    samples[(samples.len() * 9 / 10).min(samples.len() - 1)] * 1e3
}

/// Runs `pvmap bench ...`, after a line naming the CPU the figures are measured on (figures
/// from different CPUs are not comparable).
pub fn run(command: &BenchCommand) -> Result<ExitCode> {
    println!("{}", pvmap::core::cpu::CpuInfo::detect().line());
    match command {
        BenchCommand::Io(args) => run_io(args),
        BenchCommand::Render(args) => run_render(args),
        BenchCommand::Map(args) => run_map(args),
        BenchCommand::Posegraph(args) => run_posegraph(args),
        BenchCommand::Track(args) => super::track::run(args),
        BenchCommand::Pvnet(args) => run_pvnet(args),
        BenchCommand::Onnx(args) => run_onnx(args),
        BenchCommand::Memory(args) => super::memory::run(args),
    }
}

fn run_io(args: &IoArgs) -> Result<ExitCode> {
    ensure!(args.repeats > 0, "--repeats must be at least 1");
    let start = Instant::now();
    let sequence = args.sequence.open()?;
    let open_s = start.elapsed().as_secs_f64();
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
    // Opening lists the frames (a folder) or scans every message (a recording).
    println!(
        "open_ms {:.1} ({} frames, {})",
        open_s * 1e3,
        sequence.len(),
        sequence.layout()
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
        std::hint::black_box(sensor.apply(&frame, args.seed, i as u64));
        sensor_s.push(start.elapsed().as_secs_f64());
    }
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
        p90_ms(render_s)
    );
    println!(
        "sensor_ms_median {:.2} (p90 {:.2})",
        median_ms(sensor_s.clone()),
        p90_ms(sensor_s)
    );
    Ok(ExitCode::SUCCESS)
}
