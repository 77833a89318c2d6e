//! `pvmap map`: the main job — a sequence (or, with none, the built-in synthetic living room) in,
//! a trajectory, a semantic map, pictures and a report out. `pvmap eval` scores a finished run.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use nalgebra::Vector3;
use pvmap::core::{RgbdFrame, Sequence, Trajectory};
use pvmap::map::{evaluate, PointColors, SemanticVoxelMap};
use pvmap::pipeline::{Pipeline, PipelineConfig, PipelineOutput};
use pvmap::semantics::{
    ConfusionMatrix, FnSegmenter, LabelSet, OracleConfig, OracleSegmenter, ProbabilityImage,
    Segmenter,
};
use pvmap::slam::eval::{
    absolute_trajectory_error, aligned_errors, associate, relative_pose_error,
};
use serde_json::{json, Value};

use super::sequence_args::SequenceArgs;

/// Arguments of `pvmap map`.
#[derive(Debug, Args)]
pub struct MapArgs {
    /// The sequence folder; without it the built-in synthetic living room is rendered into
    /// OUT/sequence and mapped.
    sequence: Option<PathBuf>,
    /// Segmenter: oracle (ground-truth labels with its default error model; needs labels/),
    /// none (geometry only), pvnet (the Pixel-Voxel network; the shipped small model, trained on
    /// synthetic rooms, unless --weights) or ade20k (the shipped DeepLabv3-MobileNetV2 trained
    /// on real ADE20K images, 150 classes). Default: oracle where the sequence has labels/,
    /// else ade20k. --model CARD uses an ONNX model of one's own instead.
    #[arg(long)]
    segmenter: Option<String>,
    /// An ONNX segmentation model's card (TOML naming the .onnx file, its input and its label
    /// set; see README "Bring your own model").
    #[arg(long, conflicts_with = "segmenter")]
    model: Option<PathBuf>,
    /// Input size ROWSxCOLUMNS (or N for NxN) for an ONNX segmenter, instead of its card's
    /// (ade20k: any 8k+1; 385 by default in `pvmap map`, 513 as released is slower).
    #[arg(long)]
    input_size: Option<String>,
    /// Map in another label set's classes (nyuv2_13, nyuv2_40, sunrgbd37): an ONNX
    /// segmenter's probabilities summed by class name (ADE20K through a documented table).
    /// With sunrgbd37 a synthetic sequence's labels/ score the run.
    #[arg(long)]
    remap: Option<String>,
    /// Weights for --segmenter pvnet (FILE.bpk with its FILE.toml model card, as `pvmap train`
    /// writes them).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// A TOML config (see --print-config for every field and its default).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "pvmap_out")]
    out: PathBuf,
    /// Print the default config and exit.
    #[arg(long)]
    print_config: bool,
    /// Frames of the built-in synthetic sequence.
    #[arg(long, default_value_t = 900)]
    frames: usize,
    /// Intrinsics (preset or camera.toml) for a sequence without its own.
    #[arg(long)]
    camera: Option<String>,
    /// Fail on the first bad list line, timestamp out of order or missing image, instead of
    /// leaving it out and reporting it.
    #[arg(long)]
    strict: bool,
    /// Write a checkpoint (OUT/checkpoint/) every this many frames (0: never). A run killed
    /// at any moment can go on from its last checkpoint with --resume.
    #[arg(long, default_value_t = 1000)]
    checkpoint_every: usize,
    /// Go on from the checkpoint in OUT/checkpoint/ (same sequence and settings) instead of
    /// starting over.
    #[arg(long)]
    resume: bool,
}

/// Arguments of `pvmap eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A folder written by `pvmap map`.
    #[arg(long)]
    run: PathBuf,
    /// Ground truth: a sequence folder (groundtruth.txt, labels/, gt_cloud.ply where present),
    /// a folder holding only groundtruth.txt, or a bare TUM trajectory file.
    #[arg(long)]
    gt: PathBuf,
}

fn open_sequence(path: &Path, camera: &Option<String>, strict: bool) -> Result<Sequence> {
    SequenceArgs {
        sequence: path.to_path_buf(),
        camera: camera.clone(),
        depth_factor: None,
        max_time_difference_s: 0.02,
        frame_rate_hz: 30.0,
        strict,
    }
    .open()
}

/// Label images of a sequence, by the colour image's timestamp (bits of the f64).
fn label_index(sequence: &Sequence) -> Option<HashMap<u64, PathBuf>> {
    let dir = sequence.root().join("labels");
    if !dir.is_dir() {
        return None;
    }
    Some(
        sequence
            .entries()
            .iter()
            .filter_map(|e| {
                let name = e.rgb_path.file_name()?;
                let p = dir.join(name);
                p.is_file().then(|| (e.timestamp_s.to_bits(), p))
            })
            .collect(),
    )
}

fn truth_lookup(
    index: HashMap<u64, PathBuf>,
) -> impl FnMut(&RgbdFrame) -> Option<pvmap::core::LabelImage> + Send {
    move |frame: &RgbdFrame| {
        let path = index.get(&frame.timestamp_s.to_bits())?;
        match pvmap::core::io::images::read_labels(path) {
            Ok(l) => Some(l),
            Err(e) => {
                tracing::warn!("{e}");
                None
            }
        }
    }
}

/// `pipeline.push(frame)`, its time added to `push_s`.
fn timed_push(
    pipeline: &mut Pipeline,
    frame: RgbdFrame,
    push_s: &mut f64,
) -> std::result::Result<Vec<pvmap::pipeline::Event>, pvmap::pipeline::PipelineError> {
    let started = Instant::now();
    let pushed = pipeline.push(frame);
    *push_s += started.elapsed().as_secs_f64();
    pushed
}

/// Parses `ROWSxCOLUMNS` or `N`.
pub(crate) fn parse_input_size(text: &str) -> Result<[usize; 2]> {
    let parse = |v: &str| -> Result<usize> {
        v.trim()
            .parse()
            .with_context(|| format!("input size {text:?}: {v:?} is not a number"))
    };
    Ok(match text.split_once(['x', 'X']) {
        Some((h, w)) => [parse(h)?, parse(w)?],
        None => [parse(text)?; 2],
    })
}

/// An ONNX segmenter: the shipped ADE20K model (`card = None`) or a user's card, at the card's
/// input size unless `input_size` says otherwise.
pub(crate) fn onnx_segmenter(
    card: Option<&Path>,
    input_size: Option<&str>,
    remap: Option<&str>,
) -> Result<pvmap::onnx::OnnxSegmenter> {
    let mut segmenter = match card {
        None => pvmap::models::shipped_ade20k()?,
        Some(path) => pvmap::onnx::OnnxSegmenter::from_card(path)?,
    };
    if let Some(size) = input_size {
        segmenter = segmenter.with_input_size(parse_input_size(size)?)?;
    }
    if let Some(name) = remap {
        let Some(target) = LabelSet::builtin_named(name) else {
            bail!(
                "--remap {name}: not a built-in label set ({})",
                pvmap::semantics::BUILTIN_LABEL_SETS.join(", ")
            );
        };
        segmenter = segmenter.with_remap(target)?;
    }
    Ok(segmenter)
}

fn make_segmenter(
    name: &str,
    args: &MapArgs,
    labels_index: &Option<HashMap<u64, PathBuf>>,
) -> Result<Box<dyn Segmenter>> {
    let weights = &args.weights;
    let labels = LabelSet::sun_rgbd_37();
    if (args.input_size.is_some() || args.remap.is_some()) && !matches!(name, "ade20k" | "onnx") {
        bail!("--input-size and --remap are for ONNX segmenters (ade20k or --model), not {name}");
    }
    match name {
        "ade20k" => {
            let default = pvmap::models::ADE20K_MAPPING_INPUT_SIZE.to_string();
            let size = args.input_size.as_deref().unwrap_or(&default);
            Ok(Box::new(onnx_segmenter(
                None,
                Some(size),
                args.remap.as_deref(),
            )?))
        }
        "onnx" => Ok(Box::new(onnx_segmenter(
            args.model.as_deref(),
            args.input_size.as_deref(),
            args.remap.as_deref(),
        )?)),
        "oracle" => {
            let Some(index) = labels_index.clone() else {
                bail!("--segmenter oracle needs the sequence's labels/ folder, which is missing");
            };
            Ok(Box::new(OracleSegmenter::new(
                labels,
                OracleConfig::default(),
                Box::new(truth_lookup(index)),
            )))
        }
        "none" => {
            let classes = labels.len();
            Ok(Box::new(FnSegmenter::new(
                "none",
                labels,
                move |f: &RgbdFrame, _: &_| {
                    ProbabilityImage::uniform(f.width(), f.height(), classes)
                },
            )))
        }
        "pvnet" => {
            let Some(path) = weights else {
                return Ok(Box::new(pvmap::models::shipped_pvnet()?));
            };
            let device = pvmap::pvnet::burn::tensor::Device::flex();
            let (net, config, _) = pvmap::pvnet::weights::load(path, &device)?;
            Ok(Box::new(pvmap::pvnet::PvNetSegmenter::new(
                net, config, labels, device,
            )?))
        }
        other => {
            bail!("--segmenter {other}: choose oracle, none, pvnet or ade20k (or --model CARD)")
        }
    }
}

/// What a run skipped, lost and noted, for the report.
struct RunLog {
    skipped: Vec<String>,
    lost: LostRuns,
    notes: Vec<String>,
    /// Time of each stage (report.json `timing`).
    timing: Value,
}

/// Runs of consecutive lost frames, each with the first frame's reason, for the report.
#[derive(Debug, Default)]
struct LostRuns {
    runs: Vec<LostRun>,
}

#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct LostRun {
    first: usize,
    last: usize,
    first_timestamp_s: f64,
    reason: String,
}

impl LostRuns {
    fn push(&mut self, frame: usize, sequence: &Sequence, reason: String) {
        if let Some(run) = self.runs.last_mut() {
            if run.last + 1 == frame {
                run.last = frame;
                return;
            }
        }
        let first_timestamp_s = sequence
            .entries()
            .get(frame)
            .map_or(f64::NAN, |e| e.timestamp_s);
        self.runs.push(LostRun {
            first: frame,
            last: frame,
            first_timestamp_s,
            reason,
        });
    }

    fn to_json(&self) -> Value {
        self.runs
            .iter()
            .map(|r| {
                json!({
                    "first_frame": r.first,
                    "last_frame": r.last,
                    "first_timestamp_s": r.first_timestamp_s,
                    "reason": r.reason,
                })
            })
            .collect()
    }

    fn lines(&self) -> impl Iterator<Item = String> + '_ {
        self.runs.iter().map(|r| {
            if r.first == r.last {
                format!(
                    "- frame {} (t = {:.3} s) lost: {}\n",
                    r.first, r.first_timestamp_s, r.reason
                )
            } else {
                format!(
                    "- frames {}–{} (from t = {:.3} s) lost: {}\n",
                    r.first, r.last, r.first_timestamp_s, r.reason
                )
            }
        })
    }
}

/// The pipeline config in `path` (the defaults without one).
pub fn read_config(path: Option<&Path>) -> Result<PipelineConfig> {
    let Some(p) = path else {
        return Ok(PipelineConfig::default());
    };
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("cannot read config {}", p.display()))?;
    Ok(PipelineConfig::from_toml(&text, p)?)
}

/// Runs `pvmap map`.
pub fn run(args: &MapArgs) -> Result<ExitCode> {
    if args.print_config {
        print!("{}", PipelineConfig::default_toml());
        return Ok(ExitCode::SUCCESS);
    }
    let config = read_config(args.config.as_deref())?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let sequence_path = match &args.sequence {
        Some(p) => p.clone(),
        None => synthesize_default(&args.out.join("sequence"), args.frames)?,
    };
    let sequence = open_sequence(&sequence_path, &args.camera, args.strict)?;
    if sequence.is_empty() {
        bail!("{}: the sequence has no frames", sequence_path.display());
    }
    let labels_index = label_index(&sequence);
    let segmenter_name = match (&args.segmenter, &args.model) {
        (Some(s), _) => s.clone(),
        (None, Some(_)) => "onnx".into(),
        (None, None) if labels_index.is_some() => "oracle".into(),
        (None, None) => "ade20k".into(),
    };
    let mut notes: Vec<String> = Vec::new();
    if labels_index.is_none() {
        notes.push("no labels/ folder: 2D segmentation scores are off".into());
    }
    let segmenter = make_segmenter(&segmenter_name, args, &labels_index)?;
    // The labels/ of pvmap's sequences are SUN RGB-D 37 ids: they score a segmenter of that
    // set only.
    let segmenter_labels = segmenter.label_set().name().to_string();
    let labels_index = match labels_index {
        Some(_) if segmenter_labels != LabelSet::sun_rgbd_37().name() => {
            notes.push(format!(
                "the segmenter predicts {segmenter_labels}, labels/ holds {}: 2D segmentation scores are off",
                LabelSet::sun_rgbd_37().name()
            ));
            None
        }
        other => other,
    };
    let truth = labels_index
        .clone()
        .map(|i| Box::new(truth_lookup(i)) as pvmap::pipeline::LabelTruth);
    let checkpoint_dir = args.out.join("checkpoint");
    let mut skipped: Vec<String> = Vec::new();
    let mut lost = LostRuns::default();
    let (mut pipeline, first_frame) = if args.resume {
        let (pipeline, checkpoint) = Pipeline::resume(
            *sequence.camera(),
            config,
            segmenter,
            truth,
            &checkpoint_dir,
        )
        .with_context(|| format!("cannot resume from {}", checkpoint_dir.display()))?;
        let extra = &checkpoint.extra;
        let Some(index) = extra["sequence_index"].as_u64().map(|i| i as usize) else {
            bail!(
                "{}: the checkpoint does not say where in the sequence it was taken",
                checkpoint_dir.display()
            );
        };
        if index >= sequence.len() {
            bail!(
                "{}: taken at frame {index} but {} has {} frames: another sequence?",
                checkpoint_dir.display(),
                sequence_path.display(),
                sequence.len()
            );
        }
        skipped = serde_json::from_value(extra["skipped"].clone()).unwrap_or_default();
        lost.runs = serde_json::from_value(extra["lost"].clone()).unwrap_or_default();
        notes.push(format!(
            "resumed from the checkpoint at frame {index} ({} frames pushed before)",
            checkpoint.frames_pushed
        ));
        eprintln!(
            "resuming at frame {index} from {}",
            checkpoint_dir.display()
        );
        (pipeline, index)
    } else {
        let mut pipeline = Pipeline::with_truth(*sequence.camera(), config, segmenter, truth)?;
        // Start at the ground truth's first pose so the map lives in the ground truth's world.
        if let Some(pose) = sequence.ground_truth_pose(0, 0.02) {
            pipeline.set_initial_pose(pose);
        }
        (pipeline, 0)
    };

    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        // A second handler cannot be installed (e.g. in tests calling run twice): ignore.
        let _ = ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst));
    }
    // Frames are decoded on a second thread, a few ahead.
    let (tx, rx) = std::sync::mpsc::sync_channel(8);
    let loader_sequence = sequence.clone();
    // The loader returns the seconds it spent reading and decoding.
    let loader = std::thread::spawn(move || {
        let mut load_s = 0.0;
        for i in first_frame..loader_sequence.len() {
            let started = Instant::now();
            let frame = loader_sequence.load_frame(i);
            load_s += started.elapsed().as_secs_f64();
            if tx.send((i, frame)).is_err() {
                break;
            }
        }
        load_s
    });
    let progress = indicatif::ProgressBar::new(sequence.len() as u64);
    progress.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    progress.set_position(first_frame as u64);
    let start = Instant::now();
    let mut pushed_since_checkpoint = 0usize;
    let mut push_s = 0.0;
    for (i, frame) in rx {
        if interrupted.load(Ordering::SeqCst) {
            notes.push(format!(
                "interrupted at frame {i}: outputs hold what was done"
            ));
            break;
        }
        match frame {
            Ok(frame) => match timed_push(&mut pipeline, frame, &mut push_s) {
                Ok(events) => {
                    let mut tracked = false;
                    for event in events {
                        match event {
                            pvmap::pipeline::Event::Lost { reason, .. } => {
                                lost.push(i, &sequence, reason);
                            }
                            pvmap::pipeline::Event::Tracked { .. } => tracked = true,
                            _ => {}
                        }
                    }
                    pushed_since_checkpoint += 1;
                    if args.checkpoint_every > 0
                        && pushed_since_checkpoint >= args.checkpoint_every
                        && tracked
                    {
                        let extra = json!({
                            "sequence_index": i,
                            "sequence": sequence.root().display().to_string(),
                            "skipped": skipped,
                            "lost": lost.runs,
                        });
                        if let Err(e) = pipeline.checkpoint(&checkpoint_dir, extra) {
                            eprintln!("no checkpoint this time: {e}");
                        }
                        pushed_since_checkpoint = 0;
                    }
                }
                Err(pvmap::pipeline::PipelineError::Slam(e)) => {
                    skipped.push(format!("frame {i}: {e}"));
                }
                Err(e) => return Err(e.into()),
            },
            Err(e) => skipped.push(format!("frame {i}: {e}")),
        }
        let s = pipeline.stats();
        progress.set_position(i as u64 + 1);
        progress.set_message(format!(
            "{} keyframes {} loops {} lost",
            s.slam.keyframes, s.slam.loop_closures, s.slam.lost
        ));
    }
    let load_s = loader.join().unwrap_or(f64::NAN);
    progress.finish_and_clear();
    let finishing = Instant::now();
    let output = pipeline.finish()?;
    let finish_s = finishing.elapsed().as_secs_f64();
    let wall_s = start.elapsed().as_secs_f64();
    let s = output.stats;
    let frames = s.slam.frames.max(1) as f64;
    let timing = json!({
        "wall_s": wall_s,
        "load_ms_per_frame": load_s * 1e3 / frames,
        "push_ms_per_frame": push_s * 1e3 / frames,
        "finish_s": finish_s,
        "segment_ms_per_keyframe": s.segment_us as f64 / 1e3 / s.segmented.max(1) as f64,
        "fuse_ms_per_keyframe": s.fuse_us as f64 / 1e3 / s.segmented.max(1) as f64,
        "note": "load runs on its own thread and the segmenter and fusion on the worker, beside push (tracking and queueing keyframes); finish drains the worker and re-anchors the map",
    });
    for s in &skipped {
        eprintln!("skipped {s}");
    }
    let report = write_outputs(
        &args.out,
        &sequence,
        &output,
        wall_s,
        &segmenter_name,
        &RunLog {
            skipped,
            lost,
            notes,
            timing,
        },
    )?;
    println!("{}", serde_json::to_string_pretty(&report["summary"])?);
    println!("outputs in {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}

fn synthesize_default(out: &Path, frames: usize) -> Result<PathBuf> {
    use pvmap::sim::{synthesize, SynthConfig};
    if out.join("rgb.txt").is_file() && out.join("gt_cloud.ply").is_file() {
        eprintln!("using the synthetic sequence already in {}", out.display());
        return Ok(out.to_path_buf());
    }
    eprintln!(
        "rendering the built-in synthetic living room ({frames} frames) into {}",
        out.display()
    );
    let config = SynthConfig {
        frames,
        ..SynthConfig::default()
    };
    let bar = indicatif::ProgressBar::new(frames as u64);
    synthesize(&config, out, &mut |done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    Ok(out.to_path_buf())
}

/// The estimate's positions after alignment to the ground truth, with their errors.
type AlignedTrack = (Vec<nalgebra::Point3<f64>>, Vec<f64>);

/// ATE/RPE of `estimate` against `gt` as JSON, and the aligned positions with their errors for
/// the picture.
fn trajectory_scores(
    estimate: &Trajectory,
    gt: &Trajectory,
    rate_hz: f64,
) -> (Value, Option<AlignedTrack>) {
    let pairs = associate(gt, estimate, 0.01);
    if pairs.len() < 3 {
        return (
            json!({"note": "fewer than 3 poses associate with the ground truth"}),
            None,
        );
    }
    let Ok((ate, align)) = absolute_trajectory_error(&pairs, false) else {
        return (json!({"note": "cannot align the trajectory"}), None);
    };
    let positions = pairs
        .iter()
        .map(|(_, e)| align.apply(&nalgebra::Point3::from(e.translation.vector)))
        .collect();
    let errors = aligned_errors(&pairs, &align);
    let delta = rate_hz.round().max(1.0) as usize;
    let rpe = relative_pose_error(&pairs, delta).ok();
    (
        json!({
            "associated_poses": pairs.len(),
            "ate_rmse_m": ate.rmse,
            "ate_median_m": ate.median,
            "ate_max_m": ate.max,
            "rpe_delta_frames": delta,
            "rpe_rmse_m": rpe.map(|r| r.rmse),
            "rpe_median_m": rpe.map(|r| r.median),
        }),
        Some((positions, errors)),
    )
}

/// Per-class IoU by class name, over the classes present in the ground truth.
fn class_ious(confusion: &ConfusionMatrix, labels: &LabelSet) -> Value {
    let mut out = serde_json::Map::new();
    let present = confusion.class_accuracy();
    for (id, iou) in confusion.class_iou().into_iter().enumerate() {
        if let (Some(iou), Some(_)) = (iou, present[id]) {
            let name = labels
                .class(id as u16)
                .map_or_else(|| id.to_string(), |c| c.name.clone());
            out.insert(name, json!(iou));
        }
    }
    Value::Object(out)
}

/// The fraction of the map's voxels whose most probable class is each class, largest first,
/// as `[{"class": name, "id": id, "fraction": f}, …]` (classes of no voxel left out).
fn class_fractions(map: &SemanticVoxelMap, labels: &LabelSet) -> Value {
    let voxels = map.voxels();
    let mut counts = vec![0usize; labels.len().max(1)];
    for v in &voxels {
        if let Some(c) = counts.get_mut(usize::from(v.label)) {
            *c += 1;
        }
    }
    let total = voxels.len().max(1) as f64;
    let mut order: Vec<usize> = (0..counts.len()).filter(|&i| counts[i] > 0).collect();
    order.sort_by(|&a, &b| counts[b].cmp(&counts[a]).then(a.cmp(&b)));
    Value::Array(
        order
            .into_iter()
            .map(|i| {
                let name = labels
                    .class(i as u16)
                    .map_or_else(|| i.to_string(), |c| c.name.clone());
                json!({"class": name, "id": i, "fraction": counts[i] as f64 / total})
            })
            .collect(),
    )
}

fn map_scores(map: &SemanticVoxelMap, gt_cloud: &Path, labels: &LabelSet) -> Value {
    match pvmap::core::read_ply(gt_cloud) {
        Ok(cloud) => match evaluate(map, &cloud, labels.void()) {
            Ok(e) => json!({
                "mean_iou_3d": e.mean_iou,
                "mean_iou_3d_present": e.confusion.mean_iou_present(),
                "accuracy_3d": e.confusion.pixel_accuracy(),
                "mean_iou_3d_observed": e.observed_confusion.mean_iou_present(),
                "accuracy_3d_observed": e.observed_confusion.pixel_accuracy(),
                "class_iou_3d_observed": class_ious(&e.observed_confusion, labels),
                "geometric_accuracy_m": e.accuracy_m,
                "completeness": e.completeness,
            }),
            Err(e) => json!({"note": format!("3D evaluation failed: {e}")}),
        },
        Err(e) => json!({"note": format!("{e}")}),
    }
}

fn confusion_scores(c: &ConfusionMatrix) -> Value {
    json!({
        "pixel_accuracy": c.pixel_accuracy(),
        "mean_iou": c.mean_iou(),
        "mean_iou_present": c.mean_iou_present(),
    })
}

fn write_outputs(
    out: &Path,
    sequence: &Sequence,
    output: &PipelineOutput,
    wall_s: f64,
    segmenter: &str,
    log: &RunLog,
) -> Result<Value> {
    let (skipped, lost, notes) = (&log.skipped, &log.lost, &log.notes);
    output.trajectory.write_tum(out.join("trajectory.tum"))?;
    let keyframes = Trajectory::new(
        output
            .keyframes
            .iter()
            .map(|k| pvmap::core::StampedPose {
                timestamp_s: k.timestamp_s,
                world_from_camera: k.world_from_camera,
            })
            .collect(),
    )?;
    keyframes.write_tum(out.join("keyframes.tum"))?;
    output.map.save(out.join("map.pvmap"))?;
    output
        .map
        .write_ply(out.join("map.ply"), &output.labels, PointColors::Label)?;

    let rate = sequence.frame_rate_hz().unwrap_or(30.0);
    let gt = sequence.ground_truth();
    let (trajectory_json, aligned) = match gt {
        Some(gt) => trajectory_scores(&output.trajectory, gt, rate),
        None => (
            json!({"note": "no ground truth: trajectory metrics are off"}),
            None,
        ),
    };
    let gt_cloud = sequence.root().join("gt_cloud.ply");
    let sun = LabelSet::sun_rgbd_37();
    let map_json = if gt_cloud.is_file() && output.labels.name() != sun.name() {
        json!({"note": format!(
            "the map's labels are {}, gt_cloud.ply's {}: 3D metrics are off",
            output.labels.name(),
            sun.name()
        )})
    } else if gt_cloud.is_file() {
        map_scores(&output.map, &gt_cloud, &output.labels)
    } else {
        json!({"note": "no gt_cloud.ply: 3D metrics are off"})
    };
    let seg_json = output.confusion_2d.as_ref().map_or(
        json!({"note": "no labels: 2D metrics are off"}),
        confusion_scores,
    );

    // Pictures.
    let first = output
        .keyframes
        .first()
        .map(|k| k.world_from_camera)
        .unwrap_or_else(pvmap::core::Se3::identity);
    let up = first.rotation * Vector3::new(0.0, -1.0, 0.0);
    let forward = first.rotation * Vector3::z();
    let (positions, errors) = aligned.unwrap_or_else(|| {
        let raw = output.trajectory.poses().iter();
        (
            raw.map(|p| nalgebra::Point3::from(p.world_from_camera.translation.vector))
                .collect(),
            Vec::new(),
        )
    });
    pvmap::pictures::trajectory_top_view(
        &positions,
        (!errors.is_empty()).then_some(errors.as_slice()),
        gt,
        &up,
        &out.join("trajectory.png"),
    )?;
    pvmap::pictures::render_map(
        &output.map,
        &output.labels,
        &up,
        &forward,
        &out.join("map.png"),
    )?;
    let confusion_classes = match &output.confusion_2d {
        Some(c) => Some(pvmap::pictures::confusion_picture(
            c,
            &out.join("confusion.png"),
        )?),
        None => None,
    };

    let s = output.stats;
    let report = json!({
        "summary": {
            "sequence": sequence.root().display().to_string(),
            "segmenter": segmenter,
            "frames": s.slam.frames,
            "tracked": s.slam.tracked,
            "lost": s.slam.lost,
            "skipped_frames": skipped.len(),
            "skipped_entries": sequence.skipped_entries().len(),
            "keyframes": s.slam.keyframes,
            "loop_closures": s.slam.loop_closures,
            "wall_s": wall_s,
            "frames_per_s": s.slam.frames as f64 / wall_s.max(1e-9),
            "ate_rmse_m": trajectory_json.get("ate_rmse_m"),
            "mean_iou_3d": map_json.get("mean_iou_3d"),
            "mean_iou_3d_present": map_json.get("mean_iou_3d_present"),
            "mean_iou_3d_observed": map_json.get("mean_iou_3d_observed"),
            "completeness": map_json.get("completeness"),
        },
        "tracking": {
            "relocalisations": s.slam.relocalisations,
            "trajectory": trajectory_json,
        },
        "segmentation": {
            "segmented_keyframes": s.segmented,
            "failed_keyframes": output.segmentation_failures,
            "delayed_keyframes": s.delayed,
            "map_reanchors": s.reanchors,
            "scores_2d": seg_json,
            "confusion_png_classes": confusion_classes,
        },
        "map": {
            "voxels": output.map.voxel_count(),
            "voxel_size_m": output.map.config().voxel_size_m,
            "label_set": output.labels.name(),
            "label_names": output.labels.classes().iter().map(|c| c.name.as_str()).collect::<Vec<_>>(),
            "class_fractions": class_fractions(&output.map, &output.labels),
            "scores_3d": map_json,
        },
        "timing": log.timing,
        "skipped": skipped,
        "lost_frames": lost.to_json(),
        "skipped_entries": sequence
            .skipped_entries()
            .iter()
            .map(|e| json!({
                "file": e.path.display().to_string(),
                "line": e.line,
                "reason": e.reason,
            }))
            .collect::<Vec<_>>(),
        "notes": notes,
    });
    pvmap::core::io::write_atomic(
        &out.join("report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    let md = format!(
        "# pvmap run\n\nSequence `{}`, segmenter `{}`.\n\n\
         | | |\n|---|---|\n\
         | frames / tracked / lost / skipped | {} / {} / {} / {} |\n\
         | keyframes / loop closures / relocalisations | {} / {} / {} |\n\
         | wall time | {:.1} s ({:.1} frames/s) |\n\
         | ATE RMSE | {} |\n| RPE over 1 s (median) | {} |\n\
         | 2D mIoU (keyframes, classes present) | {} |\n| 3D mIoU (classes present) | {} |\n\
         | 3D mIoU over observed surfaces / completeness | {} / {} |\n\
         | voxels | {} |\n| keyframes segmented / delayed | {} / {} |\n\
         | per frame: load / track; per keyframe: segment / fuse | {:.1} / {:.1} ms; {:.0} / {:.0} ms |\n\n\
         Pictures: `trajectory.png` (from above: ground truth grey, estimate green → red with \
         its ATE error; the bar is 1 m), `map.png` (the map's voxels in label colours from a \
         virtual camera), `confusion.png` (rows: truth, columns: prediction, over the classes \
         listed in report.json).\n\n{}{}",
        sequence.root().display(),
        segmenter,
        s.slam.frames,
        s.slam.tracked,
        s.slam.lost,
        skipped.len(),
        s.slam.keyframes,
        s.slam.loop_closures,
        s.slam.relocalisations,
        wall_s,
        s.slam.frames as f64 / wall_s.max(1e-9),
        fmt_m(trajectory_json.get("ate_rmse_m")),
        fmt_m(trajectory_json.get("rpe_median_m")),
        fmt_pct(seg_json.get("mean_iou_present")),
        fmt_pct(map_json.get("mean_iou_3d_present")),
        fmt_pct(map_json.get("mean_iou_3d_observed")),
        fmt_pct(map_json.get("completeness")),
        output.map.voxel_count(),
        s.segmented,
        s.delayed,
        log.timing["load_ms_per_frame"].as_f64().unwrap_or(f64::NAN),
        log.timing["push_ms_per_frame"].as_f64().unwrap_or(f64::NAN),
        log.timing["segment_ms_per_keyframe"].as_f64().unwrap_or(f64::NAN),
        log.timing["fuse_ms_per_keyframe"].as_f64().unwrap_or(f64::NAN),
        notes
            .iter()
            .chain(&output.segmentation_failures)
            .map(|n| format!("- {n}\n"))
            .collect::<String>(),
        skipped
            .iter()
            .map(|n| format!("- skipped {n}\n"))
            .chain(
                sequence
                    .skipped_entries()
                    .iter()
                    .map(|e| format!("- left out of the sequence: {e}\n"))
            )
            .chain(lost.lines())
            .collect::<String>(),
    );
    pvmap::core::io::write_atomic(&out.join("report.md"), md.as_bytes())?;
    Ok(report)
}

fn fmt_m(v: Option<&Value>) -> String {
    v.and_then(Value::as_f64)
        .map_or("n/a".into(), |x| format!("{:.2} cm", x * 100.0))
}

fn fmt_pct(v: Option<&Value>) -> String {
    v.and_then(Value::as_f64)
        .map_or("n/a".into(), |x| format!("{:.1} %", x * 100.0))
}

/// Runs `pvmap eval`.
pub fn run_eval(args: &EvalArgs) -> Result<ExitCode> {
    let estimate = Trajectory::read_tum(args.run.join("trajectory.tum"))?;
    let (gt, root) = if args.gt.is_file() {
        (Some(Trajectory::read_tum(&args.gt)?), None)
    } else if args.gt.is_dir() {
        // Any layout pvmap reads; a bare folder with only groundtruth.txt is a trajectory.
        match open_sequence(&args.gt, &None, false) {
            Ok(seq) => (seq.ground_truth().cloned(), Some(args.gt.clone())),
            Err(_) if args.gt.join("groundtruth.txt").is_file() => (
                Some(Trajectory::read_tum(args.gt.join("groundtruth.txt"))?),
                None,
            ),
            Err(e) => {
                return Err(e.context(format!(
                    "--gt {}: neither a sequence with ground truth nor a folder with \
                     groundtruth.txt",
                    args.gt.display()
                )))
            }
        }
    } else {
        bail!(
            "--gt {}: neither a trajectory file nor a folder with groundtruth.txt",
            args.gt.display()
        );
    };
    let dropped = gt
        .as_ref()
        .map_or(0, Trajectory::repeated_timestamps_dropped);
    if dropped > 0 {
        eprintln!(
            "ground truth: {dropped} poses dropped because their timestamp repeated the pose \
             before (the first is kept, as evo does)"
        );
    }
    let mut result = json!({});
    match &gt {
        Some(gt) => {
            result["trajectory"] = trajectory_scores(&estimate, gt, 30.0).0;
            result["trajectory"]["ground_truth_repeated_timestamps_dropped"] = json!(dropped);
        }
        None => result["trajectory"] = json!({"note": "no ground truth trajectory"}),
    }
    if let Some(root) = root {
        let cloud = root.join("gt_cloud.ply");
        let map_path = args.run.join("map.pvmap");
        if cloud.is_file() && map_path.is_file() {
            let map = SemanticVoxelMap::load(&map_path)?;
            result["map"] = map_scores(&map, &cloud, &LabelSet::sun_rgbd_37());
        } else {
            result["map"] = json!({"note": "no gt_cloud.ply or map.pvmap: 3D metrics are off"});
        }
    }
    let text = serde_json::to_string_pretty(&result)?;
    pvmap::core::io::write_atomic(&args.run.join("eval.json"), text.as_bytes())?;
    println!("{text}");
    Ok(ExitCode::SUCCESS)
}
