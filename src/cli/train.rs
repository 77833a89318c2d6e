//! `pvmap train`: trains the Pixel-Voxel network on synthetic worlds (the paper's three stages)
//! and writes weights with their model card.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use pvmap::core::PinholeCamera;
use pvmap::pvnet::burn::tensor::Device;
use pvmap::pvnet::data::{prepare, Prepared};
use pvmap::pvnet::fusion::FusionKind;
use pvmap::pvnet::train::{evaluate, Stage, TrainConfig, Trainer};
use pvmap::pvnet::weights::{self, ModelCard};
use pvmap::pvnet::{Branch, PvNetConfig};
use pvmap::semantics::{class_weights, LabelSet, CLASS_WEIGHT_DELTA};

/// Arguments of `pvmap train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Rooms to train on (synthetic presets), comma separated.
    #[arg(long, default_value = "living-room,bedroom")]
    scenes: String,
    /// Rooms held out for validation (mIoU each epoch).
    #[arg(long, default_value = "office")]
    val_scenes: String,
    /// Frames rendered per room (spread along its loop trajectory, Kinect noise).
    #[arg(long, default_value_t = 60)]
    frames_per_scene: usize,
    /// Stages, comma separated, run in order: pixel, voxel, fusion; or all (the three).
    #[arg(long, default_value = "all")]
    stage: String,
    /// Epochs per stage.
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    /// Samples per step (paper: 10).
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Base learning rate (paper: 1e-3 with pretrained trunks; training from scratch on few
    /// frames wants more).
    #[arg(long, default_value_t = 0.01)]
    learning_rate: f64,
    /// Network input size ROWSxCOLUMNS (multiples of 32).
    #[arg(long, default_value = "224x288")]
    size: String,
    /// Fusion stacks: softmax (the paper's) or equal (the baseline). With --init, a different
    /// kind than the weights' replaces their fusion stacks (new ones, to train with
    /// `--stage fusion`).
    #[arg(long)]
    fusion: Option<String>,
    /// Start from these weights (a .bpk with its .toml card) instead of random ones.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Output folder: pvnet.bpk + pvnet.toml, and checkpoint.bpk after every epoch.
    #[arg(long, default_value = "pvnet_out")]
    out: PathBuf,
    /// Seed of the worlds, sample order and flips.
    #[arg(long, default_value_t = 7)]
    seed: u64,
}

/// Renders `frames` labelled frames of each named room.
fn render_rooms(
    names: &str,
    frames: usize,
    seed: u64,
    config: &PvNetConfig,
) -> Result<Vec<Prepared>> {
    use pvmap::sim::{
        generate_trajectory, render_with_sensor, ScenePreset, SynthConfig, TrajectoryKind,
    };
    use rayon::prelude::*;
    let labels = LabelSet::sun_rgbd_37();
    let mut out = Vec::new();
    for name in names.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let Some(preset) = ScenePreset::from_name(name) else {
            bail!("room {name}: choose living-room, bedroom, office or random");
        };
        let synth = SynthConfig {
            scene: preset,
            seed,
            ..SynthConfig::default()
        };
        let scene = preset.build(seed);
        // Frames spread over a 900-frame loop (30 s of handheld motion).
        let poses = generate_trajectory(
            TrajectoryKind::Loop,
            &scene.free_space(),
            &scene.interior(),
            900,
            synth.frame_rate_hz,
            &synth.motion,
            seed,
            &pvmap::sim::interior_raycast(scene.interior()),
        );
        let step = (poses.len() / frames.max(1)).max(1);
        let picked: Vec<usize> = (0..poses.len()).step_by(step).take(frames).collect();
        let camera: PinholeCamera = synth.camera;
        let prepared: Vec<Result<Prepared>> = picked
            .par_iter()
            .map(|&i| {
                let previous = poses[i.saturating_sub(1)];
                let (rendered, frame) = render_with_sensor(&synth, &scene, &previous, &poses[i], i);
                Ok(prepare(
                    &frame,
                    &camera,
                    Some(&rendered.labels),
                    labels.void(),
                    config,
                )?)
            })
            .collect();
        for p in prepared {
            out.push(p?);
        }
    }
    Ok(out)
}

fn parse_size(text: &str) -> Result<[usize; 2]> {
    let (r, c) = text
        .split_once('x')
        .with_context(|| format!("--size {text}: expected ROWSxCOLUMNS, e.g. 224x288"))?;
    Ok([r.trim().parse()?, c.trim().parse()?])
}

/// Runs `pvmap train`.
pub fn run(args: &TrainArgs) -> Result<ExitCode> {
    let labels = LabelSet::sun_rgbd_37();
    let device = Device::flex();
    // Initial weights are drawn from burn's generator: seeded for reruns that agree.
    device.seed(args.seed);
    let fusion = match args.fusion.as_deref() {
        None => None,
        Some("softmax") => Some(FusionKind::SoftmaxWeighted),
        Some("equal") => Some(FusionKind::EqualWeight),
        Some(other) => bail!("--fusion {other}: choose softmax or equal"),
    };
    let (mut net, config) = match &args.init {
        Some(path) => {
            let (mut net, mut config, _) = weights::load(path, &device)?;
            if let Some(kind) = fusion.filter(|&k| k != config.fusion) {
                use pvmap::pvnet::fusion::Fusion;
                let c = config.classes();
                config.fusion = kind;
                net.fuse16 = Fusion::new(kind, 3, c, &device);
                net.fuse8 = Fusion::new(kind, 3, c, &device);
                net.fuse4 = Fusion::new(kind, 3, c, &device);
            }
            (net, config)
        }
        None => {
            let mut config = PvNetConfig::small(labels.len());
            config.input_size = parse_size(&args.size)?;
            config.fusion = fusion.unwrap_or(FusionKind::SoftmaxWeighted);
            (config.init(&device)?, config)
        }
    };
    let mut stages = Vec::new();
    for name in args.stage.split(',').map(str::trim) {
        match name {
            "all" => stages.extend([Stage::Pixel, Stage::Voxel, Stage::Fusion]),
            "pixel" => stages.push(Stage::Pixel),
            "voxel" => stages.push(Stage::Voxel),
            "fusion" => stages.push(Stage::Fusion),
            other => bail!("--stage {other}: choose pixel, voxel, fusion or all"),
        }
    }
    ensure!(
        args.epochs > 0 && args.batch > 0,
        "--epochs and --batch must be at least 1"
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let start = Instant::now();
    let train = render_rooms(&args.scenes, args.frames_per_scene, args.seed, &config)?;
    let val = render_rooms(
        &args.val_scenes,
        args.frames_per_scene.div_ceil(3),
        args.seed + 1,
        &config,
    )?;
    ensure!(!train.is_empty(), "--scenes gave no training frames");
    eprintln!(
        "rendered {} training and {} validation frames at {}x{} in {:.1} s",
        train.len(),
        val.len(),
        config.input_size[0],
        config.input_size[1],
        start.elapsed().as_secs_f64()
    );
    let mut counts = vec![0u64; labels.len()];
    for s in &train {
        if let Some((ids, mask)) = &s.labels {
            for (&id, &m) in ids.iter().zip(mask) {
                if m > 0.0 {
                    if let Some(c) = counts.get_mut(id as usize) {
                        *c += 1;
                    }
                }
            }
        }
    }
    let class_w: Vec<f32> = class_weights(&counts, labels.void(), CLASS_WEIGHT_DELTA)
        .iter()
        .map(|&w| w as f32)
        .collect();
    let trained_on = format!(
        "pvmap synthetic rooms {} ({} frames each, seed {}), validated on {}",
        args.scenes, args.frames_per_scene, args.seed, args.val_scenes
    );
    let card = ModelCard::describe(&config, "small", &trained_on);
    for stage in stages {
        let mut train_config = TrainConfig::paper(stage, args.epochs);
        train_config.batch_size = args.batch;
        train_config.learning_rate = args.learning_rate;
        train_config.seed = args.seed;
        let mut trainer = Trainer::new(net, train_config, &class_w, device.clone().autodiff())?;
        for _ in 0..args.epochs {
            let report = trainer.epoch(&train)?;
            let current = trainer
                .net(&device)
                .context("the trainer lost its network")?;
            let confusion = evaluate(
                &current,
                &val,
                stage.branch(),
                labels.len(),
                labels.void(),
                &device,
            )?;
            println!(
                "stage {stage:?} epoch {} loss {:.4} lr {:.2e} {:.1} s val mIoU(present) {:.4} pixel accuracy {:.4}",
                report.epoch + 1,
                report.mean_loss,
                report.learning_rate,
                report.seconds,
                confusion.mean_iou_present().unwrap_or(0.0),
                confusion.pixel_accuracy().unwrap_or(0.0)
            );
            weights::save(&current, &card, &args.out.join("checkpoint.bpk"))?;
        }
        net = trainer
            .net(&device)
            .context("the trainer lost its network")?;
        weights::save(&net, &card, &args.out.join("pvnet.bpk"))?;
    }
    // The final table: each branch on the validation rooms.
    for branch in [Branch::Pixel, Branch::Voxel, Branch::Fused] {
        let confusion = evaluate(&net, &val, branch, labels.len(), labels.void(), &device)?;
        println!(
            "final {branch:?}: val mIoU(present) {:.4} mIoU {:.4} pixel accuracy {:.4}",
            confusion.mean_iou_present().unwrap_or(0.0),
            confusion.mean_iou().unwrap_or(0.0),
            confusion.pixel_accuracy().unwrap_or(0.0)
        );
    }
    println!("weights in {}", args.out.join("pvnet.bpk").display());
    Ok(ExitCode::SUCCESS)
}
