//! `pvmap map`: the main job — a sequence (or, with none, the built-in synthetic living room) in,
//! a trajectory, a semantic map, pictures and a report out. `pvmap eval` scores a finished run.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::Ordering;

use anyhow::{bail, Context, Result};
use clap::Args;
use pvmap::core::{RgbdFrame, Sequence, Trajectory};
use pvmap::map::SemanticVoxelMap;
use pvmap::pipeline::FrameIndex;
use pvmap::pipeline::PipelineConfig;
use pvmap::pvnet::Branch;
use pvmap::run::{
    CheckpointPolicy, LabelFiles, MapScores, Progress, RunObserver, RunOptions, Runner,
    TrajectoryScores,
};
use pvmap::semantics::{
    FnSegmenter, LabelSet, OracleConfig, OracleSegmenter, ProbabilityImage, Segmenter,
};
use serde_json::json;

use super::sequence_args::SequenceArgs;

/// Arguments of `pvmap map`.
#[derive(Debug, Args)]
pub struct MapArgs {
    /// The sequence folder, or a robot recording (ROS 1 `.bag`, `.mcap`); without it the
    /// built-in synthetic living room is rendered into OUT/sequence and mapped.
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
    /// The most memory, in GB, an ONNX segmenter's forward may hold and, separately, the
    /// run's per-keyframe buffers may plan for (default: half this machine's memory each; the
    /// config's memory_limit_gb for the second); what cannot fit is refused up front, naming
    /// what it would need.
    #[arg(long, value_name = "GB")]
    memory_limit: Option<f64>,
    /// Map in another label set's classes (nyuv2_13, nyuv2_40, sunrgbd37): an ONNX
    /// segmenter's probabilities summed by class name (ADE20K through a documented table).
    /// With sunrgbd37 a synthetic sequence's labels/ score the run.
    #[arg(long)]
    remap: Option<String>,
    /// Weights for --segmenter pvnet (FILE.bpk with its FILE.toml model card, as `pvmap train`
    /// or `pvmap adapt` writes them; the card says which). Without it: the real network on real
    /// sequences, the synthetic-room one on sequences with a labels/ folder.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// With --segmenter pvnet: hand the map probabilities at the network's input size
    /// (`native`, the default: 160x128 for the shipped model, each frame pixel read from its
    /// nearest network pixel, no frame-size copy) or resized bilinearly to the frame's size
    /// (`frame`). ONNX segmenters follow their card's output resize; the real network (on the
    /// ADE20K trunk) answers at its trunk's input size, as the trunk does.
    #[arg(long, value_name = "native|frame")]
    pvnet_output: Option<String>,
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
    /// A recording's colour topic (default: the one colour image topic, found by type and
    /// encoding).
    #[arg(long)]
    rgb_topic: Option<String>,
    /// A recording's depth topic (default: the one depth image topic).
    #[arg(long)]
    depth_topic: Option<String>,
    /// Write a checkpoint (OUT/checkpoint/) every this many frames (0: never). A run killed
    /// at any moment can go on from its last checkpoint with --resume.
    #[arg(long, default_value_t = 1000)]
    checkpoint_every: usize,
    /// Go on from the checkpoint in OUT/checkpoint/ (same sequence and settings) instead of
    /// starting over.
    #[arg(long)]
    resume: bool,
    /// Save a rerun recording of the run to this .rrd file: frames, poses, keyframes, loop
    /// closures, keyframe labels, the map and the mesh (`rerun FILE.rrd` shows it; needs the
    /// `rerun` feature).
    #[arg(long, value_name = "FILE.rrd")]
    rerun: Option<PathBuf>,
    /// Stream the run to a running rerun viewer (start it with `rerun`), at ADDR or on this
    /// machine (needs the `rerun` feature).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = RERUN_ADDRESS, conflicts_with = "rerun")]
    rerun_connect: Option<String>,
    /// With --rerun or --rerun-connect: log the colour and depth images of every N-th frame
    /// only (poses and events of every frame).
    #[arg(long, value_name = "N", default_value_t = 1)]
    rerun_every: usize,
}

/// Where `--rerun-connect` streams without an address: a viewer on this machine.
#[cfg(feature = "rerun")]
const RERUN_ADDRESS: &str = pvmap::viewer::DEFAULT_ADDRESS;
#[cfg(not(feature = "rerun"))]
const RERUN_ADDRESS: &str = "rerun+http://127.0.0.1:9876/proxy";

/// What watches `pvmap map`: the progress bar and, with --rerun, the viewer.
struct Watch<'a> {
    bar: &'a indicatif::ProgressBar,
    view: Option<&'a mut dyn RunObserver>,
}

impl RunObserver for Watch<'_> {
    fn frame(&mut self, index: FrameIndex, frame: &RgbdFrame) {
        if let Some(view) = self.view.as_mut() {
            view.frame(index, frame);
        }
    }

    fn progress(&mut self, p: &Progress<'_>) {
        self.bar.set_position(p.frame.0 as u64 + 1);
        self.bar.set_message(format!(
            "{} keyframes {} loops {} lost",
            p.stats.slam.keyframes, p.stats.slam.loop_closures, p.stats.slam.lost
        ));
        if let Some(view) = self.view.as_mut() {
            view.progress(p);
        }
    }

    fn finished(&mut self, events: &[pvmap::pipeline::Event]) {
        if let Some(view) = self.view.as_mut() {
            view.finished(events);
        }
    }
}

/// The rerun view `--rerun` / `--rerun-connect` ask for.
#[cfg(feature = "rerun")]
fn rerun_view(
    args: &MapArgs,
    sequence: &Sequence,
    labels: &LabelSet,
) -> Result<Option<pvmap::viewer::RerunView>> {
    use pvmap::viewer::{RerunView, ViewOptions};
    let options = ViewOptions {
        image_every: std::num::NonZeroUsize::new(args.rerun_every)
            .context("--rerun-every must be at least 1")?,
        ..ViewOptions::default()
    };
    Ok(match (&args.rerun, &args.rerun_connect) {
        (Some(path), _) => Some(RerunView::save(path, sequence, labels, options)?),
        (None, Some(address)) => Some(RerunView::connect(address, sequence, labels, options)?),
        (None, None) => None,
    })
}

/// Arguments of `pvmap eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A folder written by `pvmap map`.
    #[arg(long)]
    run: PathBuf,
    /// Ground truth: a sequence folder (groundtruth.txt, labels/, gt_cloud.ply where present),
    /// a folder holding only groundtruth.txt, a bare TUM trajectory file, or a recording
    /// (ROS 1 bag, MCAP) with /tf.
    #[arg(long)]
    gt: PathBuf,
}

/// The topics a recording's frames are read from (`None`: found by type).
#[derive(Debug, Clone, Default)]
struct Topics {
    rgb: Option<String>,
    depth: Option<String>,
}

fn open_sequence(
    path: &Path,
    camera: &Option<String>,
    strict: bool,
    topics: Topics,
) -> Result<Sequence> {
    SequenceArgs {
        sequence: path.to_path_buf(),
        camera: camera.clone(),
        depth_factor: None,
        max_time_difference_s: 0.02,
        frame_rate_hz: 30.0,
        strict,
        rgb_topic: topics.rgb,
        depth_topic: topics.depth,
    }
    .open()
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
    memory_limit_gb: Option<f64>,
) -> Result<pvmap::onnx::OnnxSegmenter> {
    let mut segmenter = match card {
        None => pvmap::models::shipped_ade20k()?,
        Some(path) => pvmap::onnx::OnnxSegmenter::from_card(path)?,
    };
    if let Some(gb) = memory_limit_gb {
        if !(gb.is_finite() && gb > 0.0) {
            bail!("--memory-limit {gb}: give a positive number of GB");
        }
        segmenter.model().set_memory_limit(Some((gb * 1e9) as u64));
    }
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
    label_files: Option<LabelFiles>,
) -> Result<Box<dyn Segmenter>> {
    let weights = &args.weights;
    let labels = LabelSet::sun_rgbd_37();
    if (args.input_size.is_some() || args.remap.is_some()) && !matches!(name, "ade20k" | "onnx") {
        bail!("--input-size and --remap are for ONNX segmenters (ade20k or --model), not {name}");
    }
    let native = match args.pvnet_output.as_deref() {
        _ if name != "pvnet" && args.pvnet_output.is_some() => {
            bail!("--pvnet-output is for --segmenter pvnet, not {name}")
        }
        Some("frame") => false,
        None | Some("native") => true,
        Some(other) => bail!("--pvnet-output {other}: choose native or frame"),
    };
    match name {
        "ade20k" => {
            let default = pvmap::models::ADE20K_MAPPING_INPUT_SIZE.to_string();
            let size = args.input_size.as_deref().unwrap_or(&default);
            Ok(Box::new(onnx_segmenter(
                None,
                Some(size),
                args.remap.as_deref(),
                args.memory_limit,
            )?))
        }
        "onnx" => Ok(Box::new(onnx_segmenter(
            args.model.as_deref(),
            args.input_size.as_deref(),
            args.remap.as_deref(),
            args.memory_limit,
        )?)),
        "oracle" => {
            let Some(files) = label_files else {
                bail!("--segmenter oracle needs the sequence's labels/ folder, which is missing");
            };
            Ok(Box::new(OracleSegmenter::new(
                labels,
                OracleConfig::default(),
                Box::new(files.lookup()),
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
            // The synthetic world's own network for synthetic sequences (their labels/ folder),
            // the real one for real frames.
            let real = label_files.is_none();
            pvnet_segmenter(real, weights.as_deref(), Branch::Fused, native)
        }
        other => {
            bail!("--segmenter {other}: choose oracle, none, pvnet or ade20k (or --model CARD)")
        }
    }
}

/// Parses `--branch` (fused when absent).
pub fn parse_branch(name: Option<&str>) -> Result<Branch> {
    Ok(match name {
        None | Some("fused") => Branch::Fused,
        Some("pixel") => Branch::Pixel,
        Some("voxel") => Branch::Voxel,
        Some(other) => bail!("--branch {other}: choose fused, pixel or voxel"),
    })
}

/// A Pixel-Voxel network: `weights` (an adapted network's or a whole network's, as its card
/// says) or the shipped real (`real`) or synthetic one; `native`: a whole network answers at its
/// input size.
pub fn pvnet_segmenter(
    real: bool,
    weights: Option<&Path>,
    branch: Branch,
    native: bool,
) -> Result<Box<dyn Segmenter>> {
    let adapted = |s: pvmap::pvnet::adapted::AdaptedSegmenter| -> Box<dyn Segmenter> {
        Box::new(s.with_branch(branch))
    };
    let whole = |s: pvmap::pvnet::PvNetSegmenter| -> Box<dyn Segmenter> {
        Box::new(s.with_native_resolution(native).with_branch(branch))
    };
    Ok(match weights {
        None if real => adapted(pvmap::models::shipped_real_pvnet()?),
        None => whole(pvmap::models::shipped_pvnet()?),
        Some(path) => {
            let card_path = pvmap::pvnet::weights::card_path(path);
            let card = std::fs::read_to_string(&card_path)
                .with_context(|| format!("{}: the weights' model card", card_path.display()))?;
            if pvmap::models::is_adapted_card(&card) {
                let record = std::fs::read(path)
                    .with_context(|| format!("{}: the weights' record", path.display()))?;
                adapted(pvmap::models::adapted_pvnet(&card, &record, path)?)
            } else {
                whole(pvmap::pvnet::PvNetSegmenter::from_weights(
                    path,
                    LabelSet::sun_rgbd_37(),
                    pvmap::pvnet::Backend::Cpu,
                )?)
            }
        }
    })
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

/// Runs `pvmap map`: arguments → options → [`Runner`] → outputs.
pub fn run(args: &MapArgs) -> Result<ExitCode> {
    if args.print_config {
        print!("{}", PipelineConfig::default_toml());
        return Ok(ExitCode::SUCCESS);
    }
    let mut config = read_config(args.config.as_deref())?;
    if let Some(gb) = args.memory_limit {
        config.memory_limit_gb = Some(gb);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let sequence_path = match &args.sequence {
        Some(p) => p.clone(),
        None => synthesize_default(&args.out.join("sequence"), args.frames)?,
    };
    let topics = Topics {
        rgb: args.rgb_topic.clone(),
        depth: args.depth_topic.clone(),
    };
    let sequence = open_sequence(&sequence_path, &args.camera, args.strict, topics)?;
    if sequence.is_empty() {
        bail!("{}: the sequence has no frames", sequence_path.display());
    }
    let label_files = LabelFiles::of(&sequence);
    let segmenter_name = match (&args.segmenter, &args.model) {
        (Some(s), _) => s.clone(),
        (None, Some(_)) => "onnx".into(),
        (None, None) if label_files.is_some() => "oracle".into(),
        (None, None) => "ade20k".into(),
    };
    let wants_view = args.rerun.is_some() || args.rerun_connect.is_some();
    if wants_view && cfg!(not(feature = "rerun")) {
        bail!(
            "--rerun and --rerun-connect need pvmap built with the `rerun` feature \
             (cargo install --path . --features rerun)"
        );
    }
    let segmenter = make_segmenter(&segmenter_name, args, label_files)?;
    #[cfg(feature = "rerun")]
    let mut view = rerun_view(args, &sequence, segmenter.label_set())?;
    let checkpoint_dir = args.out.join("checkpoint");
    let options = RunOptions {
        config,
        checkpoints: CheckpointPolicy::every(&checkpoint_dir, args.checkpoint_every),
        resume: args.resume,
        keyframe_labels: wants_view,
        ..RunOptions::default()
    };
    let runner = Runner::new(sequence, segmenter, options)?;
    if args.resume {
        eprintln!(
            "resuming at frame {} from {}",
            runner.first_frame(),
            checkpoint_dir.display()
        );
    }
    // A second handler cannot be installed (e.g. in tests calling run twice): ignore.
    let stop = runner.stop_flag();
    let _ = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst));
    let progress = indicatif::ProgressBar::new(runner.sequence().len() as u64);
    progress.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    progress.set_position(runner.first_frame().0 as u64);
    let mut watch = Watch {
        bar: &progress,
        view: None,
    };
    #[cfg(feature = "rerun")]
    if let Some(view) = view.as_mut() {
        watch.view = Some(view);
    }
    let mut outcome = runner.run_observed(&mut watch)?;
    progress.finish_and_clear();
    for s in &outcome.skipped {
        eprintln!("skipped {s}");
    }
    outcome.segmenter = segmenter_name;
    let report = outcome.write(&args.out)?;
    println!("{}", serde_json::to_string_pretty(&report.summary)?);
    println!("outputs in {}", args.out.display());
    // After the outputs, which the view's failure must not cost.
    #[cfg(feature = "rerun")]
    if let Some(view) = view {
        view.finish(&outcome)?;
        match (&args.rerun, &args.rerun_connect) {
            (Some(path), _) => println!("rerun recording in {}", path.display()),
            (None, Some(address)) => println!("streamed to {address}"),
            (None, None) => {}
        }
    }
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

/// Runs `pvmap eval`.
pub fn run_eval(args: &EvalArgs) -> Result<ExitCode> {
    let estimate = Trajectory::read_tum(args.run.join("trajectory.tum"))?;
    let recording = args.gt.is_file() && pvmap::core::io::recording::is_recording(&args.gt)?;
    let (gt, root) = if recording {
        let seq = open_sequence(&args.gt, &None, false, Topics::default())?;
        let Some(gt) = seq.ground_truth().cloned() else {
            bail!(
                "--gt {}: the recording has no ground truth (no /tf chain to its colour \
                 images' frame)",
                args.gt.display()
            );
        };
        (Some(gt), None)
    } else if args.gt.is_file() {
        (Some(Trajectory::read_tum(&args.gt)?), None)
    } else if args.gt.is_dir() {
        // Any layout pvmap reads; a bare folder with only groundtruth.txt is a trajectory.
        match open_sequence(&args.gt, &None, false, Topics::default()) {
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
            result["trajectory"] =
                serde_json::to_value(TrajectoryScores::compute(&estimate, gt, 30.0))?;
            result["trajectory"]["ground_truth_repeated_timestamps_dropped"] = json!(dropped);
        }
        None => result["trajectory"] = json!({"note": "no ground truth trajectory"}),
    }
    if let Some(root) = root {
        let cloud = root.join("gt_cloud.ply");
        let map_path = args.run.join("map.pvmap");
        if cloud.is_file() && map_path.is_file() {
            let map = SemanticVoxelMap::load(&map_path)?;
            result["map"] =
                serde_json::to_value(MapScores::compute(&map, &cloud, &LabelSet::sun_rgbd_37()))?;
        } else {
            result["map"] = json!({"note": "no gt_cloud.ply or map.pvmap: 3D metrics are off"});
        }
    }
    let text = serde_json::to_string_pretty(&result)?;
    pvmap::core::io::write_atomic(&args.run.join("eval.json"), text.as_bytes())?;
    println!("{text}");
    Ok(ExitCode::SUCCESS)
}
