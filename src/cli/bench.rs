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

fn p90_ms(mut samples: Vec<f64>) -> f64 {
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

fn run_map(args: &MapArgs) -> Result<ExitCode> {
    use pvmap::map::{evaluate, LabelStorage, MapConfig, SemanticVoxelMap};
    use pvmap::semantics::{ConfusionMatrix, LabelSet, OracleConfig, OracleSegmenter};
    use pvmap::sim::{generate_trajectory, render_with_sensor, ScenePreset, SynthConfig};
    ensure!(args.keyframes > 0, "--keyframes must be at least 1");
    let preset = ScenePreset::from_name(&args.scene).ok_or_else(|| {
        anyhow::anyhow!(
            "--scene {}: choose living-room, bedroom, office or random",
            args.scene
        )
    })?;
    let config = SynthConfig {
        scene: preset,
        seed: args.seed,
        ..SynthConfig::default()
    };
    let scene = preset.build(args.seed);
    let labels = LabelSet::sun_rgbd_37();
    let classes = labels.len();
    let poses = generate_trajectory(
        config.trajectory,
        &scene.free_space(),
        &scene.interior(),
        args.keyframes * 10,
        config.frame_rate_hz,
        &config.motion,
        args.seed,
        &pvmap::sim::interior_raycast(scene.interior()),
    );
    let oracle = OracleSegmenter::new(
        labels.clone(),
        OracleConfig {
            seed: args.seed,
            label_noise: args.label_noise,
            boundary_blobs: args.boundary_blobs,
            ..OracleConfig::default()
        },
        Box::new(|_| None),
    );
    let storages = [
        ("full", LabelStorage::Full),
        ("topk4", LabelStorage::TopK(4)),
    ];
    let mut maps: Vec<SemanticVoxelMap> = storages
        .iter()
        .map(|(_, s)| {
            SemanticVoxelMap::new(
                MapConfig {
                    storage: *s,
                    // Every pixel of the frame (the figure is per full 640×480 frame).
                    pixel_stride: 1,
                    ..MapConfig::default()
                },
                classes,
            )
        })
        .collect::<Result<_, _>>()?;
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); storages.len()];
    let mut confusion_2d = ConfusionMatrix::new(classes, labels.void());
    for k in 0..args.keyframes {
        let pose = poses[k * 10];
        let (rendered, frame) = render_with_sensor(&config, &scene, &pose, &pose, k);
        let (predicted, probabilities) = oracle.corrupt(&rendered.labels, k as u64)?;
        confusion_2d.add_images(&rendered.labels, &predicted)?;
        for (m, map) in maps.iter_mut().enumerate() {
            let start = Instant::now();
            map.integrate(k as u64, &pose, &frame, &config.camera, &probabilities)?;
            times[m].push(start.elapsed().as_secs_f64());
        }
    }
    let gt = pvmap::sim::ground_truth_cloud(&scene, &labels, 0.01);
    println!(
        "{} keyframes of {} at 640x480, {classes} classes, 2 cm voxels, {} threads",
        args.keyframes,
        preset.name(),
        rayon::current_num_threads()
    );
    println!(
        "oracle_2d pixel_accuracy {:.3} mIoU {:.3} (FCN: classes in GT or prediction), mIoU_present {:.3} (classes in GT)",
        confusion_2d.pixel_accuracy().unwrap_or(0.0),
        confusion_2d.mean_iou().unwrap_or(0.0),
        confusion_2d.mean_iou_present().unwrap_or(0.0)
    );
    for ((name, _), (map, t)) in storages.iter().zip(maps.iter().zip(times)) {
        if let (Some(path), LabelStorage::TopK(_)) = (&args.write_ply, map.config().storage) {
            map.write_ply(path, &labels, pvmap::map::PointColors::Label)?;
        }
        let eval = evaluate(map, &gt, labels.void())?;
        // mIoU over the ground truth the map observed (a missed point is not a label error).
        let observed: pvmap::core::PointCloud = {
            let voxel = map.config().voxel_size_m;
            let keep: Vec<usize> = (0..gt.len())
                .filter(|&i| {
                    let p = gt.positions[i];
                    map.query(&p).is_some()
                        || [-1.0f32, 1.0].iter().any(|d| {
                            map.query(&(p + nalgebra::Vector3::new(d * voxel, 0.0, 0.0)))
                                .is_some()
                                || map
                                    .query(&(p + nalgebra::Vector3::new(0.0, d * voxel, 0.0)))
                                    .is_some()
                                || map
                                    .query(&(p + nalgebra::Vector3::new(0.0, 0.0, d * voxel)))
                                    .is_some()
                        })
                })
                .collect();
            pvmap::core::PointCloud {
                positions: keep.iter().map(|&i| gt.positions[i]).collect(),
                colors: None,
                properties: gt
                    .properties
                    .iter()
                    .map(|p| pvmap::core::PointProperty {
                        values: keep.iter().map(|&i| p.values[i]).collect(),
                        ..p.clone()
                    })
                    .collect(),
            }
        };
        let eval_observed = evaluate(map, &observed, labels.void())?;
        if args.per_class {
            let iou2 = confusion_2d.class_iou();
            for (c, (a, b)) in iou2
                .iter()
                .zip(eval_observed.confusion.class_iou())
                .enumerate()
            {
                if a.is_some() || b.is_some() {
                    println!(
                        "  class {c:2} {:<14} 2d {:>6} 3d {:>6}",
                        labels.class(c as u16).map_or("", |l| l.name.as_str()),
                        a.map_or("-".into(), |v| format!("{v:.3}")),
                        b.map_or("-".into(), |v| format!("{v:.3}"))
                    );
                }
            }
        }
        let voxels = map.voxel_count();
        println!(
            "{name}: integrate_ms_median {:.2} (p90 {:.2}); voxels {voxels}; label_bytes_per_voxel {}; \
             voxel_bytes_per_voxel {:.1} (geometry, labels, blocks, table)",
            median_ms(t.clone()),
            p90_ms(t.clone()),
            map.label_bytes_per_voxel(),
            map.voxel_memory_bytes() as f64 / voxels.max(1) as f64
        );
        println!(
            "{name}: kept observations {:.2} MB per keyframe (for re-anchoring)",
            map.observation_bytes() as f64 / 1e6 / args.keyframes as f64
        );
        println!(
            "{name}: mIoU_3d_observed {:.3} (present {:.3}), mIoU_3d_all {:.3}, completeness {:.3}, accuracy_mm {:.2}",
            eval_observed.mean_iou.unwrap_or(0.0),
            eval_observed.confusion.mean_iou_present().unwrap_or(0.0),
            eval.mean_iou.unwrap_or(0.0),
            eval.completeness,
            eval.accuracy_m * 1e3
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn run_posegraph(args: &PosegraphArgs) -> Result<ExitCode> {
    use anyhow::Context;
    use pvmap::slam::g2o::{read_g2o, InformationPolicy};
    use pvmap::slam::SolverConfig;
    let Some(file) = &args.file else {
        if let Some(out) = &args.write_synthetic {
            use pvmap::slam::synthetic::{sphere_graph, SphereGraphConfig};
            let [nodes] = args.synthetic.as_slice() else {
                anyhow::bail!("--write-synthetic takes one --synthetic size");
            };
            let g = sphere_graph(&SphereGraphConfig {
                nodes: *nodes,
                translation_sigma_m: args.translation_noise_m,
                rotation_sigma_rad: args.rotation_noise_rad,
                seed: args.seed,
                ..SphereGraphConfig::default()
            });
            pvmap::slam::g2o::G2oGraph::from_pose_graph(g.graph).write(out)?;
            println!(
                "wrote {} ({nodes} nodes, noise {} m / {} rad, seed {})",
                out.display(),
                args.translation_noise_m,
                args.rotation_noise_rad,
                args.seed
            );
            return Ok(ExitCode::SUCCESS);
        }
        return run_posegraph_scaling(args);
    };
    let policy = if args.repair {
        InformationPolicy::Repair
    } else {
        InformationPolicy::Reject
    };
    let start = Instant::now();
    let mut g = read_g2o(file, policy).with_context(|| format!("reading {}", file.display()))?;
    let read_s = start.elapsed().as_secs_f64();
    let (chi2_before, cost_before) = (g.g2o_chi2(), g.graph.cost());
    let start = Instant::now();
    if args.chordal {
        pvmap::slam::chordal_initialize(&mut g.graph)?;
        println!(
            "chordal initialisation {:.3} s, g2o_chi2 {:.6}",
            start.elapsed().as_secs_f64(),
            g.g2o_chi2()
        );
    }
    let report = g.graph.optimize(&SolverConfig {
        max_iterations: args.max_iterations,
        ..SolverConfig::default()
    })?;
    let solve_s = start.elapsed().as_secs_f64();
    println!(
        "{}: {} poses, {} edges ({} repaired), read in {:.3} s",
        file.display(),
        g.graph.poses.len(),
        g.graph.edges.len(),
        g.repaired,
        read_s
    );
    println!(
        "status {:?}, iterations {}, solve_s {:.3}",
        report.status, report.iterations, solve_s
    );
    println!(
        "g2o_chi2 {chi2_before:.6} -> {:.6} (sum e'We, e = [dt; q_vec])",
        g.g2o_chi2()
    );
    println!("pvmap_cost {cost_before:.6} -> {:.6} (1/2 sum r'Wr, r = Log(Z^-1 Ti^-1 Tj) = [rho; omega])", g.graph.cost());
    if let Some(out) = &args.out {
        g.write(out)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Time per iteration against graph size on synthetic sphere graphs.
fn run_posegraph_scaling(args: &PosegraphArgs) -> Result<ExitCode> {
    use pvmap::slam::synthetic::{sphere_graph, SphereGraphConfig};
    use pvmap::slam::SolverConfig;
    println!(
        "synthetic sphere graphs, 50 nodes a ring, noise 0.05 m / 0.01 rad, LM from the chained \
         odometry, {} threads",
        rayon::current_num_threads()
    );
    println!(
        "| nodes | edges | iterations | setup s | per iteration ms | per iteration per node µs \
         | factor entries | final χ²/dof | status |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    for &nodes in &args.synthetic {
        ensure!(
            nodes >= 2,
            "--synthetic: a graph needs at least 2 nodes, got {nodes}"
        );
        let mut g = sphere_graph(&SphereGraphConfig {
            nodes,
            translation_sigma_m: args.translation_noise_m,
            rotation_sigma_rad: args.rotation_noise_rad,
            seed: args.seed,
            ..SphereGraphConfig::default()
        })
        .graph;
        let start = Instant::now();
        let report = g.optimize(&SolverConfig {
            max_iterations: args.max_iterations,
            ..SolverConfig::default()
        })?;
        let total_s = start.elapsed().as_secs_f64();
        let per_iteration_s = (total_s - report.setup_seconds) / report.iterations.max(1) as f64;
        let dof = 6.0 * (g.edges.len() as f64 - (nodes as f64 - 1.0));
        println!(
            "| {nodes} | {} | {} | {:.3} | {:.2} | {:.2} | {} | {:.3} | {:?} |",
            g.edges.len(),
            report.iterations,
            report.setup_seconds,
            per_iteration_s * 1e3,
            per_iteration_s * 1e6 / nodes as f64,
            report.factor_entries,
            2.0 * g.cost() / dof,
            report.status
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn parse_pair(text: &str, what: &str) -> Result<[usize; 2]> {
    use anyhow::Context;
    let (a, b) = text
        .split_once('x')
        .with_context(|| format!("{what} {text}: expected AxB, e.g. 224x288"))?;
    Ok([a.trim().parse()?, b.trim().parse()?])
}

/// `--kernels NAME`: the named kernels, or the best this CPU has (`with_kernels` refuses
/// ones the CPU lacks).
fn kernels_arg(name: Option<&str>) -> Result<pvmap::pvnet::infer::Kernels> {
    use pvmap::pvnet::infer::Kernels;
    match name {
        None => Ok(Kernels::detect()),
        Some(n) => Kernels::parse(n)
            .ok_or_else(|| anyhow::anyhow!("--kernels {n}: choose portable, avx2-fma or avx512")),
    }
}

/// Forward times of the Pixel-Voxel network.
fn run_pvnet(args: &PvnetArgs) -> Result<ExitCode> {
    if let Some(dir) = &args.torch {
        return super::torch_compare::run(
            dir,
            !args.no_burn,
            kernels_arg(args.kernels.as_deref())?,
        );
    }
    use pvmap::core::{DepthImage, PinholeCamera, RgbImage, RgbdFrame};
    use pvmap::pvnet::backbone::BackboneKind;

    use pvmap::pvnet::data::{batch, prepare};
    use pvmap::pvnet::infer::{CpuCloud, CpuPvNet};
    use pvmap::pvnet::{Branch, PvNetConfig, PvNetSegmenter};
    use pvmap::semantics::{LabelSet, Segmenter};
    let labels = LabelSet::sun_rgbd_37();
    let mut config = match args.model.as_str() {
        "small" => PvNetConfig::small(labels.len()),
        other => {
            let Some(kind) = other.strip_prefix("paper-").and_then(BackboneKind::parse) else {
                anyhow::bail!(
                    "--model {other}: choose small or paper-vgg16/resnet18/resnet34/resnet101"
                );
            };
            PvNetConfig::paper(kind, labels.len())
        }
    };
    if let Some(size) = &args.size {
        config.input_size = parse_pair(size, "--size")?;
    }
    let [fw, fh] = parse_pair(&args.frame, "--frame")?;
    let device = pvmap::pvnet::Backend::Cpu.device();
    let net = config.init(&device)?;
    // A synthetic frame: a tilted plane with a colour gradient.
    let camera = PinholeCamera::new(
        fw as f64 * 0.82,
        fw as f64 * 0.82,
        fw as f64 / 2.0,
        fh as f64 / 2.0,
        fw as u32,
        fh as u32,
    )?;
    let rgb = RgbImage::from_fn(fw as u32, fh as u32, |x, y| {
        [(x % 256) as u8, (y % 256) as u8, 128]
    });
    let depth = DepthImage::from_fn(fw as u32, fh as u32, |_, y| 1.5 + y as f32 / fh as f32);
    let frame = RgbdFrame::new(0.0, rgb, depth)?;
    let prepared = prepare(&frame, &camera, None, None, &config)?;
    let time = |f: &mut dyn FnMut()| {
        f();
        let samples: Vec<f64> = (0..args.repeats.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect();
        median_ms(samples)
    };
    let [h, w] = config.input_size;
    let kernels = kernels_arg(args.kernels.as_deref())?;
    println!(
        "pvmap bench pvnet: {} at {h}x{w}, {} threads, median of {}; CPU engine (on {kernels} \
         kernels, faer GEMM {}) and burn flex",
        args.model,
        rayon::current_num_threads(),
        args.repeats.max(1),
        pvmap::pvnet::infer::Kernels::faer_gemm()
    );
    // A network the engine cannot compile is timed on burn alone.
    let engine = match CpuPvNet::compile(&net) {
        Ok(e) => Some(e.with_kernels(kernels)?),
        Err(_) => None,
    };
    let clouds = prepared.clouds.each_ref().map(|g| CpuCloud {
        points: &g.points,
        valid: &g.valid,
        grid: g.grid,
    });
    for branch in [Branch::Pixel, Branch::Voxel, Branch::Fused] {
        let burn_ms = (!args.no_burn).then(|| {
            time(&mut || {
                if let Ok((input, _)) = batch(&[&prepared], &device) {
                    let out = net.forward(input, branch);
                    let _ = out.into_data();
                }
            })
        });
        let engine_ms = engine.as_ref().map(|e| {
            time(&mut || {
                let _ = e.forward(&prepared.rgb, prepared.size, clouds, branch);
            })
        });
        let note = match branch {
            Branch::Voxel => format!(" ({} points)", (h / 4) * (w / 4)),
            _ => String::new(),
        };
        match (engine_ms, burn_ms) {
            (Some(ms), Some(burn_ms)) => println!(
                "{branch:?}_ms {ms:.1} (engine), {burn_ms:.1} (burn), {:.2}x{note}",
                burn_ms / ms
            ),
            (Some(ms), None) => println!("{branch:?}_ms {ms:.1} (engine){note}"),
            (None, Some(burn_ms)) => {
                println!("{branch:?}_ms {burn_ms:.1} (burn; the engine cannot compile this network){note}")
            }
            (None, None) => println!("{branch:?}_ms: the engine does not run this network"),
        }
    }
    let mut segmenter = PvNetSegmenter::new(net, config, labels, device)?;
    let ms = time(&mut || {
        let _ = segmenter.segment(&frame, &camera);
    });
    println!(
        "segment_{fw}x{fh}_ms {ms:.1} ({:.2} Hz, {})",
        1e3 / ms,
        if segmenter.uses_engine() {
            "engine"
        } else {
            "burn"
        }
    );
    Ok(ExitCode::SUCCESS)
}

fn run_onnx(args: &OnnxArgs) -> Result<ExitCode> {
    ensure!(args.repeats > 0, "--repeats must be at least 1");
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()?;
    }
    let segmenter =
        super::map::onnx_segmenter(args.model.as_deref(), args.input_size.as_deref(), None)?;
    let rgb = match &args.image {
        Some(p) => pvmap::core::io::images::read_rgb(p)?,
        None => pvmap::core::RgbImage::from_fn(640, 480, |x, y| {
            [(x % 256) as u8, (y % 256) as u8, ((x + y) % 256) as u8]
        }),
    };
    let [h, w] = segmenter.input_size();
    let input = segmenter.input_for(&rgb)?;
    let time = |f: &mut dyn FnMut() -> Result<()>| -> Result<Vec<f64>> {
        f()?;
        let mut t = Vec::with_capacity(args.repeats);
        for _ in 0..args.repeats {
            let s = Instant::now();
            f()?;
            t.push(s.elapsed().as_secs_f64() * 1e3);
        }
        t.sort_by(f64::total_cmp);
        Ok(t)
    };
    // The output buffer goes back to the engine's pool, as `OnnxSegmenter` does.
    let forward = time(&mut || {
        let scores = segmenter.model().run(&input, [h, w])?;
        segmenter.model().recycle(scores.data);
        Ok(())
    })?;
    // As the pipeline does: each output handed back for the next frame.
    let mut segmenter = segmenter;
    let segment = time(&mut || {
        let p = segmenter.probabilities(&rgb)?;
        pvmap::semantics::Segmenter::recycle(&mut segmenter, p);
        Ok(())
    })?;
    if args.profile {
        let (_, steps) = segmenter.model().run_profiled(&input, [h, w])?;
        let mut by_kind: std::collections::BTreeMap<&str, (usize, f64)> = Default::default();
        for t in &steps {
            let e = by_kind.entry(t.kind).or_default();
            e.0 += 1;
            e.1 += t.ms;
        }
        for (kind, (n, ms)) in &by_kind {
            eprintln!("{kind:>12}: {n:3} steps {ms:8.1} ms");
        }
        let mut slow = steps.clone();
        slow.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        for t in slow.iter().take(12) {
            eprintln!(
                "  {:7.1} ms {:>12} -> {:?} {}",
                t.ms, t.kind, t.output_shape, t.node
            );
        }
    }
    let out = serde_json::json!({
        "model": pvmap::semantics::Segmenter::name(&segmenter),
        "input_size": [h, w],
        "threads": rayon::current_num_threads(),
        "forward_ms_median": forward[forward.len() / 2],
        "forward_ms_min": forward[0],
        "segment_ms_median": segment[segment.len() / 2],
        "frame": [rgb.width(), rgb.height()],
        "repeats": args.repeats,
    });
    println!("{out}");
    Ok(ExitCode::SUCCESS)
}
