//! `pvmap segment`: a segmenter on images or a sequence's frames, its labels as pictures, and
//! its scores against ground-truth label images — the first check that a model works, before
//! mapping with it.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use pvmap::core::{CameraPreset, DepthImage, LabelImage, PinholeCamera, RgbImage, RgbdFrame};
use pvmap::semantics::truth::{read_ground_truth, TruthEncoding};
use pvmap::semantics::{ConfusionMatrix, LabelSet, ProbabilityImage, Segmenter};
use serde_json::json;

/// Arguments of `pvmap segment`.
#[derive(Debug, Args)]
pub struct SegmentArgs {
    /// Images (PNG or JPEG), or one sequence folder (its colour frames are segmented).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// ade20k (the shipped DeepLabv3-MobileNetV2, ADE20K's 150 classes), pvnet (the shipped
    /// real Pixel-Voxel network, SUN RGB-D's 37, on the ADE20K trunk; on images without depth
    /// it runs its pixel branch alone) or pvnet-synthetic (the small network trained on
    /// pvmap's synthetic rooms).
    #[arg(long, default_value = "ade20k", conflicts_with = "model")]
    segmenter: String,
    /// Weights for --segmenter pvnet instead of the shipped ones (FILE.bpk with its FILE.toml
    /// card, from `pvmap adapt` or `pvmap train`).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// The Pixel-Voxel network's branch: fused (default), pixel or voxel.
    #[arg(long)]
    branch: Option<String>,
    /// An ONNX model's card instead (see README "Bring your own model").
    #[arg(long)]
    model: Option<PathBuf>,
    /// Input size ROWSxCOLUMNS (or N) for an ONNX segmenter, instead of its card's.
    #[arg(long)]
    input_size: Option<String>,
    /// The most memory an ONNX segmenter's forward may hold, in GB (default: half this
    /// machine's); a larger input size is refused up front, naming what it would need.
    #[arg(long, value_name = "GB")]
    memory_limit: Option<f64>,
    /// Label in another built-in set's classes (nyuv2_13, nyuv2_40, sunrgbd37), an ONNX
    /// segmenter's probabilities summed by class name.
    #[arg(long)]
    remap: Option<String>,
    /// Output folder: STEM.labels.png (16-bit class ids of the segmenter's label set, at the
    /// image's size), STEM.color.png (label colours), STEM.overlay.png, segment.json.
    #[arg(long, default_value = "pvmap_segment")]
    out: PathBuf,
    /// Ground-truth label images: a folder of STEM.png, or one label file per input image in
    /// order. Pixel accuracy, mean accuracy and mIoU (classes present) per image and over all,
    /// in the segmenter's label set (after --remap).
    #[arg(long, num_args = 1..)]
    gt: Vec<PathBuf>,
    /// How the label files store classes: ids (0 void, classes from 1: pvmap's own, SUN RGB-D
    /// test's label37_1based) or 0based (class k as k-1, 255 void: NYUv2's label40_0based, SUN
    /// RGB-D train's semseg-label37). One for all files, or one per --gt file.
    #[arg(long, num_args = 1.., default_value = "ids", value_name = "ids|0based")]
    gt_encoding: Vec<String>,
    /// The label files' own label set (nyuv2_40, nyuv2_13, sunrgbd37, ade20k), where it is not
    /// the segmenter's: classes go to the segmenter's class of the same name, those without one
    /// (NYU-40's other* in SUN-37) become void and are counted. One for all files, or one per
    /// --gt file.
    #[arg(long, num_args = 1.., value_name = "SET")]
    gt_labels: Vec<String>,
    /// Depth images (16-bit PNG), one per input image, for segmenters that use geometry
    /// (pvnet back-projects them into points); without them pvnet sees colour alone and says
    /// so. A sequence folder brings its own.
    #[arg(long, num_args = 1..)]
    depth: Vec<PathBuf>,
    /// Depth values per metre of the --depth files (NYUv2's depth_5000: 5000; SUN RGB-D's
    /// depth_mm: 1000). One for all files, or one per file.
    #[arg(long, num_args = 1.., default_value = "1000")]
    depth_scale: Vec<f32>,
    /// The images' intrinsics: fx,fy,cx,cy in pixels, a preset (freiburg1, freiburg2,
    /// freiburg3, primesense) scaled to each image, or a camera.toml; one for all images, or
    /// one per image. Default: primesense scaled to the image (a sequence folder brings its
    /// own).
    #[arg(long, num_args = 1..)]
    camera: Vec<String>,
    /// Also write STEM.probabilities.npy (float32, rows × columns × classes).
    #[arg(long)]
    save_probabilities: bool,
    /// At most this many frames of a sequence.
    #[arg(long)]
    frames: Option<usize>,
}

enum Model {
    Onnx(Box<pvmap::onnx::OnnxSegmenter>),
    Other(Box<dyn Segmenter>),
}

impl Model {
    fn labels(&self) -> &LabelSet {
        match self {
            Self::Onnx(s) => s.label_set(),
            Self::Other(s) => s.label_set(),
        }
    }

    fn name(&self) -> String {
        match self {
            Self::Onnx(s) => s.name().to_string(),
            Self::Other(s) => s.name().to_string(),
        }
    }

    /// Labels and, where asked (or where the segmenter only gives them), probabilities.
    fn run(
        &mut self,
        rgb: &RgbImage,
        depth: Option<DepthImage>,
        camera: &PinholeCamera,
        want_probabilities: bool,
    ) -> Result<(LabelImage, Option<ProbabilityImage>)> {
        if let (Self::Onnx(s), false) = (&*self, want_probabilities) {
            return Ok((s.labels(rgb)?, None));
        }
        let (w, h) = rgb.dimensions();
        let depth = depth.unwrap_or_else(|| DepthImage::filled(w, h, 0.0));
        let frame = RgbdFrame::new(0.0, rgb.clone(), depth)?;
        let p = match self {
            Self::Onnx(s) => s.probabilities(rgb)?,
            Self::Other(s) => s.segment(&frame, camera)?,
        };
        // A segmenter may answer at its own resolution; the files are at the image's.
        let p = if p.width() != w || p.height() != h {
            p.resized_nearest(w, h)?
        } else {
            p
        };
        Ok((p.argmax(), Some(p)))
    }
}

struct Item {
    stem: String,
    rgb: RgbImage,
    depth: Option<DepthImage>,
    /// The sequence's camera (images get `--camera`'s).
    camera: Option<PinholeCamera>,
}

/// Reads one input when called (images are read one at a time, not all up front).
type Loader = Box<dyn FnOnce() -> Result<Item>>;

fn items(args: &SegmentArgs) -> Result<Vec<Loader>> {
    if let [dir] = args.inputs.as_slice() {
        if dir.is_dir() {
            let sequence =
                super::sequence_args::SequenceArgs::defaults(dir.clone(), None).open()?;
            let n = args.frames.unwrap_or(usize::MAX).min(sequence.len());
            if n == 0 {
                bail!("{}: the sequence has no frames", dir.display());
            }
            let sequence = std::sync::Arc::new(sequence);
            return Ok((0..n)
                .map(|i| {
                    let sequence = std::sync::Arc::clone(&sequence);
                    Box::new(move || {
                        let frame = sequence.load_frame(i)?;
                        let stem = match sequence.entries()[i].rgb.name() {
                            name if name.is_empty() => format!("{i:06}"),
                            name => name,
                        };
                        Ok(Item {
                            stem,
                            rgb: frame.rgb,
                            depth: Some(frame.depth_m),
                            camera: Some(*sequence.camera()),
                        })
                    }) as Loader
                })
                .collect());
        }
    }
    let stems = unique_stems(&args.inputs);
    if !args.depth.is_empty() && args.depth.len() != args.inputs.len() {
        bail!(
            "--depth: {} depth images for {} colour images (give one per image)",
            args.depth.len(),
            args.inputs.len()
        );
    }
    let scales = &args.depth_scale;
    if scales.len() > 1 && scales.len() != args.depth.len() {
        bail!(
            "--depth-scale: {} values for {} --depth files (give one, or one per file)",
            scales.len(),
            args.depth.len()
        );
    }
    Ok(args
        .inputs
        .iter()
        .zip(stems)
        .enumerate()
        .map(|(i, (path, stem))| {
            let path = path.clone();
            let depth_path = args.depth.get(i).cloned();
            let scale = scales[if scales.len() > 1 { i } else { 0 }];
            Box::new(move || {
                let rgb = pvmap::core::io::images::read_rgb(&path)?;
                let depth = match depth_path {
                    None => None,
                    Some(d) => {
                        let depth = pvmap::core::io::images::read_depth(&d, scale)?;
                        if depth.dimensions() != rgb.dimensions() {
                            bail!(
                                "{}: a {}x{} depth image for the {}x{} colour image {}",
                                d.display(),
                                depth.width(),
                                depth.height(),
                                rgb.width(),
                                rgb.height(),
                                path.display()
                            );
                        }
                        Some(depth)
                    }
                };
                Ok(Item {
                    stem,
                    rgb,
                    depth,
                    camera: None,
                })
            }) as Loader
        })
        .collect())
}

/// The intrinsics of an image of its own (not from a sequence): `--camera` as fx,fy,cx,cy, a
/// preset scaled to the image, or a camera.toml; by default the PrimeSense preset scaled.
fn image_camera(choice: Option<&str>, rgb: &RgbImage) -> Result<PinholeCamera> {
    let (w, h) = rgb.dimensions();
    let Some(text) = choice else {
        return Ok(CameraPreset::PrimeSense.camera().scaled_to(w, h)?);
    };
    if let Some(preset) = CameraPreset::from_name(text) {
        return Ok(preset.camera().scaled_to(w, h)?);
    }
    let numbers: Vec<&str> = text.split(',').map(str::trim).collect();
    if numbers.len() == 4 {
        let v = numbers
            .iter()
            .map(|n| n.parse::<f64>())
            .collect::<std::result::Result<Vec<_>, _>>()
            .with_context(|| format!("--camera {text}: fx,fy,cx,cy must be numbers"))?;
        return PinholeCamera::new(v[0], v[1], v[2], v[3], w, h)
            .with_context(|| format!("--camera {text}"));
    }
    let path = Path::new(text);
    if !path.is_file() {
        bail!("--camera {text}: neither fx,fy,cx,cy, a preset (freiburg1, freiburg2, freiburg3, primesense) nor a camera file");
    }
    let camera = pvmap::core::io::camera_file::CameraFile::read(path)?.camera()?;
    if (camera.width, camera.height) != (w, h) {
        bail!(
            "--camera {text}: a {}x{} camera for a {w}x{h} image",
            camera.width,
            camera.height
        );
    }
    Ok(camera)
}

/// Each image's output name: its file stem, or `PARENT_STEM` where two images share a stem
/// (NYUv2's and SUN RGB-D's frames are all `rgb.png` in their own folders).
fn unique_stems(paths: &[PathBuf]) -> Vec<String> {
    let stem = |p: &Path| {
        p.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "image".into())
    };
    let stems: Vec<String> = paths.iter().map(|p| stem(p)).collect();
    paths
        .iter()
        .zip(&stems)
        .map(|(p, s)| {
            if stems.iter().filter(|t| *t == s).count() < 2 {
                return s.clone();
            }
            match p.parent().and_then(|d| d.file_name()) {
                Some(dir) => format!("{}_{s}", dir.to_string_lossy()),
                None => s.clone(),
            }
        })
        .collect()
}

/// The ground truth of the `index`-th image: `DIR/STEM.png` for a folder, else the
/// `index`-th file (`None` without `--gt`).
fn truth_path(gt: &[PathBuf], index: usize, stem: &str) -> Option<PathBuf> {
    match gt {
        [] => None,
        [dir] if dir.is_dir() => Some(dir.join(format!("{stem}.png"))),
        files => files.get(index).cloned(),
    }
}

/// `NAME.npy`: NumPy's format (version 1.0), float32 little-endian, C order.
fn write_npy(path: &Path, shape: [usize; 3], data: &[f32]) -> Result<()> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}, {}), }}",
        shape[0], shape[1], shape[2]
    );
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * 4);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    let len = u16::try_from(header.len()).context("npy header too long")?;
    bytes.extend_from_slice(&len.to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    pvmap::core::io::write_atomic(path, &bytes)?;
    Ok(())
}

fn scores(c: &ConfusionMatrix) -> serde_json::Value {
    json!({
        "pixel_accuracy": c.pixel_accuracy(),
        "mean_accuracy": c.mean_accuracy(),
        "mean_iou_present": c.mean_iou_present(),
    })
}

/// Runs `pvmap segment`.
pub fn run(args: &SegmentArgs) -> Result<ExitCode> {
    if (args.weights.is_some() || args.branch.is_some())
        && !(args.model.is_none() && args.segmenter.starts_with("pvnet"))
    {
        bail!("--weights and --branch are for --segmenter pvnet");
    }
    let mut model = match (&args.model, args.segmenter.as_str()) {
        (Some(card), _) => Model::Onnx(Box::new(super::map::onnx_segmenter(
            Some(card),
            args.input_size.as_deref(),
            args.remap.as_deref(),
            args.memory_limit,
        )?)),
        (None, "ade20k") => Model::Onnx(Box::new(super::map::onnx_segmenter(
            None,
            args.input_size.as_deref(),
            args.remap.as_deref(),
            args.memory_limit,
        )?)),
        (None, name @ ("pvnet" | "pvnet-synthetic")) => {
            if args.input_size.is_some() || args.remap.is_some() {
                bail!("--input-size and --remap are for ONNX segmenters");
            }
            let branch = super::map::parse_branch(args.branch.as_deref())?;
            Model::Other(super::map::pvnet_segmenter(
                name == "pvnet",
                args.weights.as_deref(),
                branch,
                true,
            )?)
        }
        (None, other) => {
            bail!("--segmenter {other}: choose ade20k, pvnet or pvnet-synthetic (or --model CARD)")
        }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let labels = model.labels().clone();
    let mut total = ConfusionMatrix::new(labels.len(), labels.void());
    let mut results = Vec::new();
    let mut times_ms = Vec::new();
    let encodings = args
        .gt_encoding
        .iter()
        .map(|e| {
            TruthEncoding::parse(e)
                .with_context(|| format!("--gt-encoding {e}: choose ids or 0based"))
        })
        .collect::<Result<Vec<_>>>()?;
    let truth_sets = args
        .gt_labels
        .iter()
        .map(|name| {
            LabelSet::builtin_named(name).with_context(|| {
                format!("--gt-labels {name}: choose nyuv2_40, nyuv2_13, sunrgbd37 or ade20k")
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let loaders = items(args)?;
    if args.camera.len() > 1 && args.camera.len() != loaders.len() {
        bail!(
            "--camera: {} cameras for {} images (give one, or one per image)",
            args.camera.len(),
            loaders.len()
        );
    }
    for (flag, n) in [
        ("--gt-encoding", encodings.len()),
        ("--gt-labels", truth_sets.len()),
    ] {
        if n > 1 && n != args.gt.len() {
            bail!(
                "{flag}: {n} values for {} --gt files (give one, or one per file)",
                args.gt.len()
            );
        }
    }
    match args.gt.as_slice() {
        [] => {}
        [dir] if dir.is_dir() => {}
        files if files.len() == loaders.len() => {
            if let Some(missing) = files.iter().find(|f| !f.is_file()) {
                bail!("--gt {}: no such label file", missing.display());
            }
        }
        files => bail!(
            "--gt: {} label files for {} images (give a folder of STEM.png, or one file per image)",
            files.len(),
            loaders.len()
        ),
    }
    // Segmenters that read the geometry (the Pixel-Voxel network); ONNX models see colour.
    let uses_depth = matches!(model, Model::Other(_));
    for (index, load) in loaders.into_iter().enumerate() {
        let item = load()?;
        let started = Instant::now();
        let camera = match item.camera {
            Some(c) => c,
            None => image_camera(
                args.camera
                    .get(if args.camera.len() > 1 { index } else { 0 })
                    .map(String::as_str),
                &item.rgb,
            )?,
        };
        if uses_depth && item.depth.is_none() {
            eprintln!(
                "{}: {} runs on colour alone (no depth: give --depth, or a sequence folder)",
                item.stem,
                model.name()
            );
        }
        let (predicted, probabilities) =
            model.run(&item.rgb, item.depth, &camera, args.save_probabilities)?;
        let ms = started.elapsed().as_secs_f64() * 1e3;
        times_ms.push(ms);
        // Not `with_extension`: TUM stems are timestamps with a dot in them.
        let file = |suffix: &str| args.out.join(format!("{}.{suffix}", item.stem));
        pvmap::core::io::images::write_labels_png(file("labels.png"), &predicted)?;
        let color = pvmap::pictures::label_colors(&predicted, &labels);
        pvmap::core::io::images::write_rgb_png(file("color.png"), &color)?;
        let overlay = pvmap::pictures::overlay(&item.rgb, &color, 0.5)?;
        pvmap::core::io::images::write_rgb_png(file("overlay.png"), &overlay)?;
        if let Some(p) = &probabilities {
            if args.save_probabilities {
                write_npy(
                    &file("probabilities.npy"),
                    [p.height() as usize, p.width() as usize, p.classes()],
                    p.as_slice(),
                )?;
            }
        }
        let mut entry = json!({"image": item.stem, "segment_ms": ms});
        if let Some(path) = truth_path(&args.gt, index, &item.stem) {
            let pick = |n: usize| if n > 1 { index } else { 0 };
            let encoding = encodings[pick(encodings.len())];
            let truth_set = truth_sets.get(pick(truth_sets.len())).unwrap_or(&labels);
            let decoded = read_ground_truth(&path, encoding, truth_set, &labels)
                .with_context(|| format!("ground truth for {}", item.stem))?;
            let truth = decoded.labels;
            if truth.dimensions() != predicted.dimensions() {
                bail!(
                    "{}: {}x{} labels for a {}x{} image",
                    path.display(),
                    truth.width(),
                    truth.height(),
                    predicted.width(),
                    predicted.height()
                );
            }
            if let Some(bad) = truth
                .as_slice()
                .iter()
                .find(|&&l| usize::from(l) >= labels.len())
            {
                bail!(
                    "{}: class id {bad} is outside the segmenter's label set {} ({} classes)",
                    path.display(),
                    labels.name(),
                    labels.len()
                );
            }
            let mut c = ConfusionMatrix::new(labels.len(), labels.void());
            c.add_images(&truth, &predicted)?;
            total.merge(&c)?;
            entry["scores"] = scores(&c);
            entry["ground_truth"] = json!(path.display().to_string());
            entry["unmatched_truth_pixels"] = json!(decoded.unmatched_pixels);
            if decoded.unmatched_pixels > 0 {
                eprintln!(
                    "{}: {} truth pixels of {} classes without a {} counterpart left out",
                    item.stem,
                    decoded.unmatched_pixels,
                    truth_set.name(),
                    labels.name()
                );
            }
            eprintln!(
                "{}: pixel accuracy {:.3}, mean accuracy {:.3}, mIoU (classes present) {:.3}, {ms:.0} ms",
                item.stem,
                c.pixel_accuracy().unwrap_or(f64::NAN),
                c.mean_accuracy().unwrap_or(f64::NAN),
                c.mean_iou_present().unwrap_or(f64::NAN),
            );
        } else {
            eprintln!("{}: {ms:.0} ms", item.stem);
        }
        results.push(entry);
    }
    let mut sorted = times_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let summary = json!({
        "segmenter": model.name(),
        "label_set": labels.name(),
        "label_names": labels.classes().iter().map(|c| c.name.as_str()).collect::<Vec<_>>(),
        "images": results.len(),
        "median_segment_ms": sorted.get(sorted.len() / 2),
        "threads": rayon::current_num_threads(),
        "overall": (!args.gt.is_empty()).then(|| scores(&total)),
        "per_image": results,
    });
    let text = serde_json::to_string_pretty(&summary)?;
    pvmap::core::io::write_atomic(&args.out.join("segment.json"), text.as_bytes())?;
    if !args.gt.is_empty() {
        println!("{}", serde_json::to_string_pretty(&summary["overall"])?);
    }
    println!("outputs in {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}
