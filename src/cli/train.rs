//! `pvmap train`: trains the Pixel-Voxel network on synthetic worlds (the paper's three stages)
//! and writes weights with their model card.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use burn::tensor::Device;
use clap::Args;
use pvmap::datasets::SyntheticRooms;
use pvmap::pvnet::data::{prepare, Prepared, ResizeKind};
use pvmap::pvnet::dataset::{load_frames_with, LabelledRgbdDataset, LoadOptions, NyuV2, SunRgbd};
use pvmap::pvnet::net::FusionKind;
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
    /// Colour resize to the input size: bilinear or bilateral (the paper's edge-preserving
    /// resize). Ignored with --init (the weights' card says).
    #[arg(long, default_value = "bilinear")]
    resize: String,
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
    /// Train on a labelled dataset instead of synthetic rooms: sunrgbd:DIR (SUN RGB-D, 37
    /// classes), nyuv2-40:DIR or nyuv2-13:DIR (see `pvmap_pvnet::dataset` for the layouts).
    #[arg(long)]
    dataset: Option<String>,
    /// Validate on a labelled dataset (same kinds) instead of --val-scenes.
    #[arg(long)]
    val_dataset: Option<String>,
    /// Continue the interrupted run in --out (its checkpoint.bpk, optimizer.bpk and
    /// trainer.toml, written after every epoch) at the stage and epoch it reached, with the same
    /// other arguments as the first run.
    #[arg(long, conflicts_with = "init")]
    resume: bool,
    /// Dataset frames with a smaller fraction of valid depth are left out (the paper excludes
    /// frames whose depth is mostly invalid).
    #[arg(long, default_value_t = 0.5)]
    min_valid_depth: f32,
}

/// Opens a dataset named `KIND:DIR`.
fn open_dataset(spec: &str) -> Result<Box<dyn LabelledRgbdDataset>> {
    let Some((kind, dir)) = spec.split_once(':') else {
        bail!("dataset {spec}: expected KIND:DIR with KIND sunrgbd, nyuv2-40 or nyuv2-13");
    };
    Ok(match kind {
        "sunrgbd" => Box::new(SunRgbd::open(dir)?),
        "nyuv2-40" => Box::new(NyuV2::open(dir, LabelSet::nyuv2_40())?),
        "nyuv2-13" => Box::new(NyuV2::open(dir, LabelSet::nyuv2_13())?),
        other => bail!("dataset kind {other}: choose sunrgbd, nyuv2-40 or nyuv2-13"),
    })
}

/// Reads and preprocesses a dataset's frames, saying what was left out.
fn prepare_dataset(
    dataset: &dyn LabelledRgbdDataset,
    min_valid_depth: f32,
    config: &PvNetConfig,
) -> Result<Vec<Prepared>> {
    let options = LoadOptions {
        min_valid_depth,
        skip_unreadable: true,
    };
    let void = dataset.label_set().void();
    let loaded = load_frames_with(dataset, &options, |f| {
        prepare(&f.frame, &f.camera, Some(&f.labels), void, config)
    })?;
    if !loaded.invalid_depth.is_empty() {
        eprintln!(
            "{}: left out {} of {} frames whose depth is mostly invalid (< {:.0} % valid), e.g. {}",
            dataset.name(),
            loaded.invalid_depth.len(),
            dataset.len(),
            min_valid_depth * 100.0,
            loaded.invalid_depth[0].0
        );
    }
    for (index, error) in &loaded.unreadable {
        eprintln!("{}: left out frame {index}: {error}", dataset.name());
    }
    Ok(loaded.frames)
}

fn parse_size(text: &str) -> Result<[usize; 2]> {
    let (r, c) = text
        .split_once('x')
        .with_context(|| format!("--size {text}: expected ROWSxCOLUMNS, e.g. 224x288"))?;
    Ok([r.trim().parse()?, c.trim().parse()?])
}

/// Runs `pvmap train`.
pub fn run(args: &TrainArgs) -> Result<ExitCode> {
    let train_set = args.dataset.as_deref().map(open_dataset).transpose()?;
    let val_set = args.val_dataset.as_deref().map(open_dataset).transpose()?;
    let labels = train_set
        .as_ref()
        .or(val_set.as_ref())
        .map_or_else(LabelSet::sun_rgbd_37, |d| d.label_set().clone());
    for d in [&train_set, &val_set].into_iter().flatten() {
        ensure!(
            d.label_set().len() == labels.len(),
            "{} has {} classes but training uses {}",
            d.name(),
            d.label_set().len(),
            labels.len()
        );
    }
    let device = Device::flex();
    // Initial weights are drawn from burn's generator: seeded for reruns that agree.
    device.seed(args.seed);
    let fusion = match args.fusion.as_deref() {
        None => None,
        Some("softmax") => Some(FusionKind::SoftmaxWeighted),
        Some("equal") => Some(FusionKind::EqualWeight),
        Some(other) => bail!("--fusion {other}: choose softmax or equal"),
    };
    let resume_from = if args.resume {
        let (stage, done) = Trainer::saved_progress(&args.out)?;
        let (net, config, _) = weights::load(&args.out.join("checkpoint.bpk"), &device)?;
        eprintln!(
            "resuming {} after {done} epochs of stage {}",
            args.out.display(),
            stage.name()
        );
        Some((stage, net, config))
    } else {
        None
    };
    let resume_stage = resume_from.as_ref().map(|r| r.0);
    let init = resume_from.map(|(_, net, config)| (net, config));
    let (mut net, config) = match (init, &args.init) {
        (Some(resumed), _) => resumed,
        (None, Some(path)) => {
            let (mut net, mut config, _) = weights::load(path, &device)?;
            if let Some(kind) = fusion.filter(|&k| k != config.fusion) {
                use pvmap::pvnet::net::Fusion;
                let c = config.classes();
                config.fusion = kind;
                net.fuse16 = Fusion::new(kind, 3, c, &device);
                net.fuse8 = Fusion::new(kind, 3, c, &device);
                net.fuse4 = Fusion::new(kind, 3, c, &device);
            }
            ensure!(
                config.classes() == labels.len(),
                "{} scores {} classes but the training labels have {}",
                path.display(),
                config.classes(),
                labels.len()
            );
            (net, config)
        }
        (None, None) => {
            let mut config = PvNetConfig::small(labels.len());
            config.input_size = parse_size(&args.size)?;
            config.fusion = fusion.unwrap_or(FusionKind::SoftmaxWeighted);
            config.resize = ResizeKind::parse(&args.resize).with_context(|| {
                format!("--resize {}: choose bilinear or bilateral", args.resize)
            })?;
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
    let train = match &train_set {
        Some(d) => prepare_dataset(d.as_ref(), args.min_valid_depth, &config)?,
        None => prepare_dataset(
            &SyntheticRooms::from_names(&args.scenes, args.frames_per_scene, args.seed)?,
            0.0,
            &config,
        )?,
    };
    let val = match &val_set {
        Some(d) => prepare_dataset(d.as_ref(), args.min_valid_depth, &config)?,
        None => prepare_dataset(
            &SyntheticRooms::from_names(
                &args.val_scenes,
                args.frames_per_scene.div_ceil(3),
                args.seed + 1,
            )?,
            0.0,
            &config,
        )?,
    };
    ensure!(!train.is_empty(), "no training frames");
    eprintln!(
        "prepared {} training and {} validation frames at {}x{} in {:.1} s",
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
    // What a source was: the dataset and its KIND:DIR, or the synthetic rooms.
    let source = |set: &Option<Box<dyn LabelledRgbdDataset>>,
                  spec: &Option<String>,
                  scenes: &str| match set {
        Some(d) => format!("{} ({})", d.name(), spec.as_deref().unwrap_or_default()),
        None => format!("pvmap synthetic rooms {scenes}"),
    };
    let trained_on = format!(
        "{} ({} frames, seed {}), validated on {}",
        source(&train_set, &args.dataset, &args.scenes),
        train.len(),
        args.seed,
        source(&val_set, &args.val_dataset, &args.val_scenes),
    );
    let card = ModelCard::describe(&config, "small", &trained_on);
    if let Some(stage) = resume_stage {
        let Some(at) = stages.iter().position(|&s| s == stage) else {
            bail!(
                "--resume: the saved run is in stage {}, which --stage {} does not include",
                stage.name(),
                args.stage
            );
        };
        stages.drain(..at);
    }
    for stage in stages {
        let mut train_config = TrainConfig::paper(stage, args.epochs);
        train_config.batch_size = args.batch;
        train_config.learning_rate = args.learning_rate;
        train_config.seed = args.seed;
        let mut trainer = if resume_stage == Some(stage) {
            Trainer::resume(
                net,
                train_config,
                &class_w,
                device.clone().autodiff(),
                &args.out,
            )?
        } else {
            Trainer::new(net, train_config, &class_w, device.clone().autodiff())?
        };
        for epoch in trainer.epochs_done()..args.epochs {
            let bar = indicatif::ProgressBar::new(trainer.steps_per_epoch(train.len()) as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} {bar:30} {pos}/{len} steps {elapsed}<{eta} {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar.set_prefix(format!("{stage:?} {}/{}", epoch + 1, args.epochs));
            let report = trainer.epoch_with(&train, &mut |step| {
                bar.set_position(step.step as u64);
                bar.set_message(format!(
                    "loss {:.4} (mean {:.4}) lr {:.2e}",
                    step.loss, step.mean_loss, step.learning_rate
                ));
            })?;
            bar.finish_and_clear();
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
            trainer.save_state(&args.out)?;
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
