//! `pvmap targets RUN`: a finished run's fused labels projected into each of its keyframes as
//! training targets (`pvmap_map::targets`), how many pixels they keep, and how often they differ
//! from the teacher's own single-frame labels.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;
use pvmap::core::{Se3, Trajectory};
use pvmap::map::targets::{project_labels, TargetRule};
use pvmap::map::SemanticVoxelMap;
use pvmap::semantics::{LabelSet, Segmenter};
use serde_json::json;

/// Arguments of `pvmap targets`.
#[derive(Debug, Args)]
pub struct TargetsArgs {
    /// A run folder written by `pvmap map` (its map.pvmap, labels.tsv, keyframes.tum and
    /// report.json).
    run: PathBuf,
    /// The sequence the run mapped (default: the one its report names).
    #[arg(long)]
    sequence: Option<PathBuf>,
    /// The least fused probability of a voxel's label for it to be a target.
    #[arg(long, default_value_t = TargetRule::default().min_confidence)]
    min_confidence: f32,
    /// The fewest observations fused into a voxel for it to be a target.
    #[arg(long, default_value_t = TargetRule::default().min_observations)]
    min_observations: u16,
    /// Compare with the shipped ADE20K teacher's own labels of each keyframe (in the run's
    /// label set), at this input size (default: the size `pvmap map` uses).
    #[arg(long)]
    teacher_input_size: Option<String>,
    /// Do not run the teacher (no disagreement figure).
    #[arg(long)]
    no_teacher: bool,
    /// Output folder for STEM.targets.png (16-bit ids, 0 = no target) and targets.json
    /// (default RUN/targets).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// A finished run folder opened: its map, label set, keyframe poses and sequence.
pub struct RunFolder {
    /// The fused map.
    pub map: SemanticVoxelMap,
    /// The map's label set (labels.tsv).
    pub labels: LabelSet,
    /// The keyframe poses (keyframes.tum).
    pub keyframes: Trajectory,
    /// keyframes.tum's path.
    pub keyframes_path: PathBuf,
    /// The sequence mapped.
    pub sequence: pvmap::core::Sequence,
    /// The sequence's path.
    pub sequence_path: PathBuf,
}

impl RunFolder {
    /// Opens `run` (written by `pvmap map`), its sequence being `sequence` or the one its
    /// report names.
    pub fn open(run: &Path, sequence: Option<&Path>) -> Result<Self> {
        let map_path = run.join("map.pvmap");
        if !map_path.is_file() {
            bail!(
                "{}: no map.pvmap (not a run folder written by `pvmap map`?)",
                run.display()
            );
        }
        let map = SemanticVoxelMap::load(&map_path)?;
        let labels_path = run.join("labels.tsv");
        let labels = LabelSet::read_tsv(&labels_path)
            .with_context(|| format!("{}: the run's label set", labels_path.display()))?;
        if labels.len() != map.classes() {
            bail!(
                "{} holds {} classes but {} has {}",
                labels_path.display(),
                labels.len(),
                map_path.display(),
                map.classes()
            );
        }
        let keyframes_path = run.join("keyframes.tum");
        let keyframes = Trajectory::read_tum(&keyframes_path)
            .with_context(|| format!("{}: the run's keyframe poses", keyframes_path.display()))?;
        let sequence_path = match sequence {
            Some(s) => s.to_path_buf(),
            None => {
                let report_path = run.join("report.json");
                let text = std::fs::read_to_string(&report_path).with_context(|| {
                    format!(
                        "{}: the run's report (or give --sequence)",
                        report_path.display()
                    )
                })?;
                let report: serde_json::Value = serde_json::from_str(&text)
                    .with_context(|| format!("{}: not JSON", report_path.display()))?;
                match report["summary"]["sequence"].as_str() {
                    Some(s) if !s.is_empty() => PathBuf::from(s),
                    _ => bail!(
                        "{}: names no sequence (a synthetic run's is OUT/sequence); give --sequence",
                        report_path.display()
                    ),
                }
            }
        };
        let sequence =
            super::sequence_args::SequenceArgs::defaults(sequence_path.clone(), None).open()?;
        if sequence.is_empty() {
            bail!("{}: the sequence has no frames", sequence_path.display());
        }
        Ok(Self {
            map,
            labels,
            keyframes,
            keyframes_path,
            sequence,
            sequence_path,
        })
    }

    /// The built-in label set whose classes labels.tsv holds.
    pub fn builtin_labels(&self) -> Result<LabelSet> {
        let names = |set: &LabelSet| -> Vec<String> {
            set.classes().iter().map(|c| c.name.clone()).collect()
        };
        pvmap::semantics::BUILTIN_LABEL_SETS
            .iter()
            .filter_map(|name| LabelSet::builtin_named(name))
            .find(|set| names(set) == names(&self.labels))
            .with_context(|| {
                format!(
                    "{}: the run's labels.tsv holds the classes of no built-in label set",
                    self.keyframes_path.with_file_name("labels.tsv").display()
                )
            })
    }

    /// The sequence's index of each keyframe (the entry nearest its timestamp), with its pose.
    pub fn keyframe_frames(&self) -> Result<Vec<(usize, Se3)>> {
        let mut out = Vec::new();
        for pose in self.keyframes.poses() {
            let Some((index, entry)) = self.sequence.entries().iter().enumerate().min_by(|a, b| {
                (a.1.timestamp_s - pose.timestamp_s)
                    .abs()
                    .total_cmp(&(b.1.timestamp_s - pose.timestamp_s).abs())
            }) else {
                continue;
            };
            if (entry.timestamp_s - pose.timestamp_s).abs() > 0.02 {
                bail!(
                    "{}: keyframe at {} s has no frame in {} (nearest {} s): another sequence?",
                    self.keyframes_path.display(),
                    pose.timestamp_s,
                    self.sequence_path.display(),
                    entry.timestamp_s
                );
            }
            out.push((index, pose.world_from_camera));
        }
        Ok(out)
    }
}

/// Runs `pvmap targets`.
pub fn run(args: &TargetsArgs) -> Result<ExitCode> {
    let folder = RunFolder::open(&args.run, args.sequence.as_deref())?;
    let (map, labels, sequence) = (&folder.map, &folder.labels, &folder.sequence);
    let mut teacher = if args.no_teacher {
        None
    } else {
        let default = pvmap::models::ADE20K_MAPPING_INPUT_SIZE.to_string();
        let size = args.teacher_input_size.as_deref().unwrap_or(&default);
        // labels.tsv carries the classes, not the set's name: find the built-in set it is.
        let builtin = folder
            .builtin_labels()
            .context("the shipped teacher cannot answer in them; use --no-teacher")?;
        let remap = (builtin.name() != LabelSet::ade20k_150().name()).then(|| builtin.name());
        let teacher = super::map::onnx_segmenter(None, Some(size), remap, None)?;
        if teacher.label_set().len() != labels.len() {
            bail!(
                "the teacher answers in {} ({} classes), the run's map in {} ({}): use --no-teacher",
                teacher.label_set().name(),
                teacher.label_set().len(),
                labels.name(),
                labels.len()
            );
        }
        Some(teacher)
    };
    let out = args.out.clone().unwrap_or_else(|| args.run.join("targets"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let rule = TargetRule {
        min_confidence: args.min_confidence,
        min_observations: args.min_observations,
        void: labels.void(),
    };
    let camera = *sequence.camera();
    let (mut kept, mut depth, mut differ) = (0usize, 0usize, 0usize);
    let mut per_keyframe = Vec::new();
    for (index, world_from_camera) in folder.keyframe_frames()? {
        let frame = sequence.load_frame(index)?;
        let targets = project_labels(map, &frame.depth_m, &camera, &world_from_camera, &rule)?;
        let stem = format!("{index:06}");
        pvmap::core::io::images::write_labels_png(
            out.join(format!("{stem}.targets.png")),
            &targets.labels,
        )?;
        let disagreement = match teacher.as_mut() {
            Some(t) => {
                let p = t.segment(&frame, &camera)?;
                let own = p.argmax_at(frame.width(), frame.height());
                differ += targets.differing_pixels(&own).unwrap_or(0);
                t.recycle(p);
                targets.disagreement(&own)
            }
            None => None,
        };
        kept += targets.kept_pixels;
        depth += targets.depth_pixels;
        per_keyframe.push(json!({
            "frame": index,
            "timestamp_s": sequence.entries()[index].timestamp_s,
            "depth_pixels": targets.depth_pixels,
            "kept_pixels": targets.kept_pixels,
            "unobserved_pixels": targets.unobserved_pixels,
            "rejected_pixels": targets.rejected_pixels,
            "teacher_disagreement": disagreement,
        }));
    }
    let summary = json!({
        "run": args.run.display().to_string(),
        "sequence": folder.sequence_path.display().to_string(),
        "label_set": labels.name(),
        "rule": {"min_confidence": rule.min_confidence, "min_observations": rule.min_observations},
        "keyframes": per_keyframe.len(),
        "kept_share_of_depth_pixels": (depth > 0).then(|| kept as f64 / depth as f64),
        "teacher_disagreement": (teacher.is_some() && kept > 0).then(|| differ as f64 / kept as f64),
        "per_keyframe": per_keyframe,
    });
    let text = serde_json::to_string_pretty(&summary)?;
    pvmap::core::io::write_atomic(&out.join("targets.json"), text.as_bytes())?;
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "keyframes": summary["keyframes"],
            "kept_share_of_depth_pixels": summary["kept_share_of_depth_pixels"],
            "teacher_disagreement": summary["teacher_disagreement"],
        }))?
    );
    println!("outputs in {}", out.display());
    Ok(ExitCode::SUCCESS)
}
