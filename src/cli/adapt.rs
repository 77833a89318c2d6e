//! `pvmap adapt RUN...`: trains the Pixel-Voxel network on the shipped real trunk
//! (`pvmap_pvnet::adapted`) from finished runs' fused maps: each run's labels projected into
//! its keyframes (`pvmap_map::targets`) are the targets; the trunk stays frozen, its features
//! computed once per keyframe by the engine; the pixel branch's correction, VoxelNet and the
//! fusion stack are trained in turn with a checkpoint after every epoch (`--resume` carries on).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use pvmap::map::targets::{project_labels, TargetRule};
use pvmap::pvnet::adapted::train::{
    agreement, cell_targets, target_class_weights, target_counts, AdaptOptions, AdaptSample,
    AdaptStage, Adapter,
};
use pvmap::pvnet::adapted::trunk::{cell_pixels, cell_points};
use pvmap::pvnet::adapted::weights::{self, AdaptedCard};
use pvmap::pvnet::adapted::{AdaptedConfig, PointFrame, Trunk};
use pvmap::pvnet::infer::CpuAdapted;
use pvmap::pvnet::Branch;
use serde_json::json;

use super::targets::RunFolder;

/// Arguments of `pvmap adapt`.
#[derive(Debug, Args)]
pub struct AdaptArgs {
    /// Run folders written by `pvmap map SEQ --remap sunrgbd37 --input-size 513` (their
    /// map.pvmap, labels.tsv, keyframes.tum and report.json naming the sequence).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// The weights to write: OUT.bpk and its card OUT.toml.
    #[arg(long, default_value = "pvnet-real-sun37.bpk")]
    out: PathBuf,
    /// Checkpoint folder, written after every epoch (default: OUT without extension +
    /// `.checkpoint`).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Carry on from the checkpoint folder.
    #[arg(long)]
    resume: bool,
    /// Epochs of the pixel, voxel and fusion stages.
    #[arg(long, default_value_t = PerStage(AdaptOptions::default().epochs))]
    epochs: PerStage<usize>,
    /// Adam's learning rates of the pixel, voxel and fusion stages.
    #[arg(long, default_value_t = PerStage(AdaptOptions::default().learning_rate))]
    learning_rates: PerStage<f64>,
    /// The trunk's input size (the runs' teacher size).
    #[arg(long, default_value_t = 513)]
    input_size: usize,
    /// Every Nth keyframe of each training run is held out of training and scores each epoch
    /// (0: none).
    #[arg(long, default_value_t = 5)]
    held_out_every: usize,
    /// Runs held out whole: they only score each epoch (how far the adaptation carries to
    /// another scene).
    #[arg(long, num_args = 1..)]
    validate: Vec<PathBuf>,
    /// The pixel branch's correction moves probability only among the classes holding at least
    /// this share of the training targets (the others keep the trunk's probability); 0: all
    /// classes.
    #[arg(long, default_value_t = 0.001)]
    corrected_share: f64,
    /// L2 weight decay.
    #[arg(long, default_value_t = AdaptOptions::default().weight_decay)]
    weight_decay: f32,
    /// Weight of the pixel stage's distillation term (the cross-entropy from the trunk's own
    /// remapped probabilities, on every cell; 0: none).
    #[arg(long, default_value_t = AdaptOptions::default().distill)]
    distill: f32,
    /// Whether the pixel stage weighs its targets by class (`true` or `false`).
    #[arg(long, action = clap::ArgAction::Set, default_value_t = AdaptOptions::default().pixel_class_weighted)]
    pixel_class_weighted: bool,
    /// The least fused probability of a voxel's label for it to be a target.
    #[arg(long, default_value_t = TargetRule::default().min_confidence)]
    min_confidence: f32,
    /// The fewest observations fused into a voxel for it to be a target.
    #[arg(long, default_value_t = TargetRule::default().min_observations)]
    min_observations: u16,
    /// Seed of the sample order and mirrors.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// The frame of VoxelNet's points: `gravity` (aligned from each frame's own geometry),
    /// `surface` (the normal along up, the height and the horizontal distance: what carries
    /// between rooms) or `camera`.
    #[arg(long, default_value_t = PointFrame::Surface)]
    points: PointFrame,
    /// The voxel scores the fusion stack learns from: `out-of-scene` (each run's from a
    /// VoxelNet trained on the other runs, as on a new scene; one more VoxelNet training a run)
    /// or `in-scene` (the trained VoxelNet's own).
    #[arg(long, value_enum, default_value_t = FusionVoxel::OutOfScene)]
    fusion_voxel: FusionVoxel,
    /// Where the report goes (default: OUT without extension + `.report.json`).
    #[arg(long)]
    report: Option<PathBuf>,
}

/// The voxel scores the fusion stage learns from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum FusionVoxel {
    /// Each run's from a VoxelNet trained on the other runs.
    OutOfScene,
    /// The trained VoxelNet's own.
    InScene,
}

impl FusionVoxel {
    fn name(self) -> &'static str {
        match self {
            Self::OutOfScene => "out-of-scene",
            Self::InScene => "in-scene",
        }
    }
}

/// One value per stage (pixel, voxel, fusion), written `a,b,c`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PerStage<T>([T; 3]);

impl<T: std::fmt::Display> std::fmt::Display for PerStage<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [a, b, c] = &self.0;
        write!(f, "{a},{b},{c}")
    }
}

impl<T: std::str::FromStr> std::str::FromStr for PerStage<T> {
    type Err = String;

    fn from_str(text: &str) -> std::result::Result<Self, String> {
        let values: Vec<T> = text
            .split(',')
            .map(|v| v.trim().parse::<T>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| format!("{text:?}: a number per stage (pixel, voxel, fusion)"))?;
        <[T; 3]>::try_from(values)
            .map(Self)
            .map_err(|_| format!("{text:?}: three values (pixel, voxel, fusion)"))
    }
}

fn with_suffix(path: &Path, suffix: &str) -> PathBuf {
    let mut s = path.with_extension("").into_os_string();
    s.push(suffix);
    PathBuf::from(s)
}

/// Runs `pvmap adapt`.
pub fn run(args: &AdaptArgs) -> Result<ExitCode> {
    let started = Instant::now();
    let epochs = args.epochs.0;
    if args.held_out_every == 1 {
        bail!("--held-out-every 1 would hold out everything (0: none)");
    }
    let checkpoint = args
        .checkpoint
        .clone()
        .unwrap_or_else(|| with_suffix(&args.out, ".checkpoint"));
    if args.resume && !Adapter::has_saved_state(&checkpoint) {
        bail!("--resume: {} holds no saved state", checkpoint.display());
    }
    let learning_rate = args.learning_rates.0;
    if learning_rate.iter().any(|r| !(r.is_finite() && *r > 0.0)) {
        bail!(
            "--learning-rates {}: each rate positive",
            args.learning_rates
        );
    }
    let options = AdaptOptions {
        epochs,
        learning_rate,
        seed: args.seed,
        weight_decay: args.weight_decay,
        distill: args.distill,
        pixel_class_weighted: args.pixel_class_weighted,
        ..AdaptOptions::default()
    };
    let size = [args.input_size, args.input_size];
    let mut train = Vec::new();
    let mut held_out = Vec::new();
    let mut label_set = None;
    let mut trunk: Option<Trunk> = None;
    let mut per_run = Vec::new();
    let all_runs = args.runs.iter().map(|r| (r, false));
    for (scene, (run, validation)) in all_runs
        .chain(args.validate.iter().map(|r| (r, true)))
        .enumerate()
    {
        let folder = RunFolder::open(run, None)?;
        let labels = folder.builtin_labels()?;
        match &label_set {
            None => label_set = Some(labels.clone()),
            Some(l) if l.name() != labels.name() => bail!(
                "{}: mapped in {}, the first run in {}: adapt to one label set",
                run.display(),
                labels.name(),
                l.name()
            ),
            Some(_) => {}
        }
        let trunk = match &trunk {
            Some(t) => t.clone(),
            None => {
                let t = Trunk::ade20k(pvmap::models::shipped_ade20k()?, &labels)?
                    .with_input_size(size)?;
                trunk = Some(t.clone());
                t
            }
        };
        let rule = TargetRule {
            min_confidence: args.min_confidence,
            min_observations: args.min_observations,
            void: labels.void(),
        };
        let camera = *folder.sequence.camera();
        let keyframes = folder.keyframe_frames()?;
        let bar = indicatif::ProgressBar::new(keyframes.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} {bar:30} {pos}/{len} keyframes {elapsed}<{eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_prefix(format!("trunk features, {}", run.display()));
        let (mut cells, mut kept, mut differ, mut depth_pixels, mut kept_pixels) =
            (0usize, 0usize, 0usize, 0usize, 0usize);
        for (k, (index, world_from_camera)) in keyframes.iter().enumerate() {
            let frame = folder.sequence.load_frame(*index)?;
            let targets = project_labels(
                &folder.map,
                &frame.depth_m,
                &camera,
                world_from_camera,
                &rule,
            )?;
            depth_pixels += targets.depth_pixels;
            kept_pixels += targets.kept_pixels;
            let out = trunk.run(&frame.rgb)?;
            let pixels = cell_pixels(out.grid, out.input_size, frame.width(), frame.height());
            let mut cloud = cell_points(&frame, &camera, out.grid, &pixels)?;
            args.points.apply(&mut cloud);
            let cell_labels = cell_targets(&targets.labels, &pixels)?;
            // The teacher's own label of a cell: the argmax of the remapped trunk.
            let c = out.classes;
            for (i, &t) in cell_labels.iter().enumerate() {
                cells += 1;
                if t == 0 {
                    continue;
                }
                kept += 1;
                let own = out.remap_log[i * c..(i + 1) * c]
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map_or(0, |(j, _)| j);
                differ += usize::from(own != usize::from(t));
            }
            let sample = AdaptSample {
                trunk: out,
                cloud,
                targets: cell_labels,
                name: format!("{}#{index:06}", run.display()),
                scene,
            };
            if validation
                || (args.held_out_every > 1 && k % args.held_out_every == args.held_out_every - 1)
            {
                held_out.push(sample);
            } else {
                train.push(sample);
            }
            bar.inc(1);
        }
        bar.finish_and_clear();
        let summary = json!({
            "run": run.display().to_string(),
            "validation_only": validation,
            "sequence": folder.sequence_path.display().to_string(),
            "keyframes": keyframes.len(),
            "kept_share_of_depth_pixels": (depth_pixels > 0).then(|| kept_pixels as f64 / depth_pixels as f64),
            "cells": cells,
            "targeted_cells": kept,
            "teacher_disagreement": (kept > 0).then(|| differ as f64 / kept as f64),
        });
        println!("{}", serde_json::to_string(&summary)?);
        per_run.push(summary);
    }
    let (Some(labels), Some(_)) = (label_set, trunk) else {
        bail!("no run given");
    };
    if train.is_empty() {
        bail!("no keyframe to train on");
    }
    let classes = labels.len();
    let counts = target_counts(&train, classes);
    let targeted: u64 = counts.iter().skip(1).sum();
    let mut config = AdaptedConfig::new(classes, train[0].trunk.feature_channels);
    config.points = args.points;
    if args.corrected_share > 0.0 {
        config.corrected_classes = (1..classes)
            .filter(|&c| counts[c] as f64 >= args.corrected_share * targeted as f64)
            .collect();
    }
    println!(
        "the correction acts on {}",
        if config.corrected_classes.is_empty() {
            "every class".to_string()
        } else {
            config
                .corrected_classes
                .iter()
                .map(|&c| labels.classes()[c].name.clone())
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
    let class_weights = target_class_weights(&train, classes);
    let card = |trained_on: String| AdaptedCard {
        trunk: "ade20k".into(),
        label_set: labels.name().to_string(),
        input_size: size,
        network: config.clone(),
        trained_on,
    };
    let record = checkpoint.join("adapted.bpk");
    // VoxelNet's and the fusion stack's initial weights come from burn's generator: seeded, so
    // that a rerun makes the same weights.
    burn_cpu().seed(args.seed);
    let mut adapter = if args.resume {
        let (net, saved) = weights::load(&record, &burn_cpu())?;
        if saved.network != config {
            bail!(
                "--resume: {} was trained with another network shape or corrected classes \
                 (other runs or --corrected-share?)",
                record.display()
            );
        }
        Adapter::resume(net, options.clone(), class_weights, &checkpoint)?
    } else {
        Adapter::new(config.init(&burn_cpu())?, options.clone(), class_weights)?
    };
    if args.fusion_voxel == FusionVoxel::OutOfScene {
        // The out-of-scene VoxelNets start from their own seeded weights, on either path.
        burn_cpu().seed(args.seed.wrapping_add(1));
        adapter = adapter.with_out_of_scene_fusion(config.init(&burn_cpu())?);
    }
    let teacher = CpuAdapted::compile(&config.init(&burn_cpu())?)?;
    let teacher_agreement = agreement(&teacher, &held_out, Branch::Pixel)?;
    println!(
        "{} training and {} held-out keyframes; the teacher labels {} of the held-out targets as they are",
        train.len(),
        held_out.len(),
        teacher_agreement.map_or("none".into(), |a| format!("{:.1} %", 100.0 * a))
    );
    let mut history = Vec::new();
    while !adapter.finished() {
        let (stage, epoch) = adapter.progress();
        if stage == AdaptStage::Fusion && epoch == 0 && args.fusion_voxel == FusionVoxel::OutOfScene
        {
            println!(
                "fusion: one VoxelNet per run trained on the other runs first (its voxel scores)"
            );
        }
        let bar = indicatif::ProgressBar::new(1);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} {bar:30} {pos}/{len} steps {elapsed}<{eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_prefix(format!(
            "{} {}/{}",
            stage.name(),
            epoch + 1,
            options.epochs[AdaptStage::ALL
                .iter()
                .position(|s| *s == stage)
                .unwrap_or(0)]
        ));
        let report = adapter.epoch(&train, &held_out, &mut |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })?;
        bar.finish_and_clear();
        let net = adapter.net()?;
        std::fs::create_dir_all(&checkpoint)
            .with_context(|| format!("cannot create {}", checkpoint.display()))?;
        weights::save(&net, &card("checkpoint".into()), &record)?;
        adapter.save(&checkpoint)?;
        println!(
            "{} epoch {}: loss {:.4}, held-out target agreement {}, {:.1} s",
            report.stage.name(),
            report.epoch + 1,
            report.mean_loss,
            report
                .held_out_agreement
                .map_or("-".into(), |a| format!("{:.1} %", 100.0 * a)),
            report.seconds
        );
        history.push(json!({
            "stage": report.stage.name(),
            "epoch": report.epoch + 1,
            "mean_loss": report.mean_loss,
            "held_out_agreement": report.held_out_agreement,
            "seconds": report.seconds,
        }));
    }
    let net = adapter.net()?;
    let engine = CpuAdapted::compile(&net)?;
    let branches = json!({
        "teacher": teacher_agreement,
        "pixel": agreement(&engine, &held_out, Branch::Pixel)?,
        "voxel": agreement(&engine, &held_out, Branch::Voxel)?,
        "fused": agreement(&engine, &held_out, Branch::Fused)?,
    });
    let runs: Vec<String> = args.runs.iter().map(|r| r.display().to_string()).collect();
    let trained_on = format!(
        "targets from the fused maps of {} (pvmap map SEQ --remap {} --input-size {} with the shipped ade20k teacher); \
         pvmap adapt RUN... --epochs {} --learning-rates {} --seed {} --distill {} --pixel-class-weighted {} --points {} --fusion-voxel {} ({} training keyframes, every {}th held out); trunk frozen",
        runs.join(", "),
        labels.name(),
        args.input_size,
        args.epochs,
        args.learning_rates,
        args.seed,
        args.distill,
        args.pixel_class_weighted,
        args.points,
        args.fusion_voxel.name(),
        train.len(),
        args.held_out_every
    );
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    weights::save(&net, &card(trained_on), &args.out)?;
    let report = json!({
        "runs": per_run,
        "corrected_classes": config.corrected_classes,
        "training_keyframes": train.len(),
        "held_out_keyframes": held_out.len(),
        "held_out_target_agreement": branches,
        "epochs": history,
        "seconds": started.elapsed().as_secs_f64(),
    });
    let report_path = args
        .report
        .clone()
        .unwrap_or_else(|| with_suffix(&args.out, ".report.json"));
    pvmap::core::io::write_atomic(
        &report_path,
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    println!(
        "held-out target agreement: {}",
        serde_json::to_string(&report["held_out_target_agreement"])?
    );
    println!(
        "wrote {} and {} ({:.0} s); report {}",
        args.out.display(),
        pvmap::pvnet::weights::card_path(&args.out).display(),
        started.elapsed().as_secs_f64(),
        report_path.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn burn_cpu() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}
