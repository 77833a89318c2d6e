//! `pvmap bench map`: fusion time, bytes per voxel, 2D against fused 3D mIoU.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{ensure, Result};

use super::{median_ms, p90_ms, MapArgs};

/// The two storages timed, and an empty map of each: every `pixel_stride`-th pixel of the
/// frame (1 for the figure per full frame), 2 cm voxels.
type Storages = [(&'static str, pvmap::map::LabelStorage); 2];
fn storage_maps(
    classes: usize,
    pixel_stride: usize,
) -> Result<(Storages, Vec<pvmap::map::SemanticVoxelMap>)> {
    use pvmap::map::{LabelStorage, MapConfig, SemanticVoxelMap};
    let storages = [
        ("full", LabelStorage::Full),
        ("topk4", LabelStorage::TopK(4)),
    ];
    let maps = storages
        .iter()
        .map(|(_, storage)| {
            SemanticVoxelMap::new(
                MapConfig {
                    storage: *storage,
                    pixel_stride,
                    ..MapConfig::default()
                },
                classes,
            )
        })
        .collect::<Result<_, _>>()?;
    Ok((storages, maps))
}

/// The header's note on the probabilities' resolution (empty at full resolution).
fn scale_note(scale: u32) -> String {
    if scale > 1 {
        format!(" at 1/{scale} resolution")
    } else {
        String::new()
    }
}

/// The header's note on the pixel stride (empty when every pixel is integrated).
fn stride_note(stride: usize) -> String {
    if stride > 1 {
        format!(", pixel stride {stride}")
    } else {
        String::new()
    }
}

/// `probabilities` at 1/`scale` of their resolution: each `scale`×`scale` block's centre pixel.
fn decimate(
    probabilities: pvmap::semantics::ProbabilityImage,
    scale: u32,
) -> Result<pvmap::semantics::ProbabilityImage> {
    ensure!(scale >= 1, "--probability-scale must be at least 1");
    if scale == 1 {
        return Ok(probabilities);
    }
    let (w, h, c) = (
        probabilities.width(),
        probabilities.height(),
        probabilities.classes(),
    );
    let (pw, ph) = (w / scale, h / scale);
    ensure!(
        pw > 0 && ph > 0,
        "--probability-scale {scale} leaves no pixel of a {w}x{h} frame"
    );
    let data = probabilities.as_slice();
    let mut low = Vec::with_capacity((pw * ph) as usize * c);
    for y in 0..ph {
        for x in 0..pw {
            let i = ((y * scale + scale / 2) * w + x * scale + scale / 2) as usize;
            low.extend_from_slice(&data[i * c..(i + 1) * c]);
        }
    }
    Ok(pvmap::semantics::ProbabilityImage::from_normalised(
        pw, ph, c, low,
    )?)
}

pub(super) fn run_map(args: &MapArgs) -> Result<ExitCode> {
    if let Some(path) = &args.sequence {
        return run_map_real(args, path);
    }
    use pvmap::map::{evaluate, LabelStorage};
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
    let (storages, mut maps) = storage_maps(classes, args.pixel_stride)?;
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); storages.len()];
    let mut confusion_2d = ConfusionMatrix::new(classes, labels.void());
    for k in 0..args.keyframes {
        let pose = poses[k * 10];
        let (rendered, frame) = render_with_sensor(&config, &scene, &pose, &pose, k);
        let (predicted, probabilities) = oracle.corrupt(&rendered.labels, k as u64)?;
        confusion_2d.add_images(&rendered.labels, &predicted)?;
        let probabilities = decimate(probabilities, args.probability_scale)?;
        for (m, map) in maps.iter_mut().enumerate() {
            let start = Instant::now();
            map.integrate(
                pvmap::map::ObservationId(k as u64),
                &pose,
                &frame,
                &config.camera,
                &probabilities,
            )?;
            times[m].push(start.elapsed().as_secs_f64());
        }
    }
    let gt = pvmap::sim::ground_truth_cloud(&scene, &labels, 0.01);
    println!(
        "{} keyframes of {} at 640x480, {classes} classes{}, 2 cm voxels{}, {} threads",
        args.keyframes,
        preset.name(),
        scale_note(args.probability_scale),
        stride_note(args.pixel_stride),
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
            "{name}: kept observations {:.2} MB per keyframe (for re-anchoring); per-frame buffers {:.1} MB",
            map.observation_bytes() as f64 / 1e6 / args.keyframes as f64,
            map.buffer_bytes() as f64 / 1e6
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

/// `bench map --sequence`: integration time on real frames at their ground-truth poses.
fn run_map_real(args: &MapArgs, path: &std::path::Path) -> Result<ExitCode> {
    use pvmap::core::{Sequence, SequenceOptions};
    use pvmap::map::ObservationId;
    use pvmap::semantics::ProbabilityImage;
    ensure!(args.keyframes > 0, "--keyframes must be at least 1");
    let sequence = Sequence::open(path, &SequenceOptions::default())?;
    ensure!(
        sequence.ground_truth().is_some(),
        "{}: bench map --sequence needs ground-truth poses (groundtruth.txt or per-frame pose files)",
        path.display()
    );
    let classes = 38;
    let (storages, mut maps) = storage_maps(classes, args.pixel_stride)?;
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); storages.len()];
    let mut used = 0;
    for index in (0..sequence.len()).step_by(10).take(args.keyframes) {
        let Some(pose) = sequence.ground_truth_pose(index, 0.05) else {
            continue;
        };
        let frame = sequence.load_frame(index)?;
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        let mut probs = Vec::with_capacity(w * h * classes);
        for v in 0..h {
            for u in 0..w {
                // A label per 16×16 tile, from a hash of the tile and the seed.
                let tile = ((v / 16) * 1000 + u / 16) as u64 ^ args.seed;
                let label = (tile.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 58) as usize % classes;
                probs.extend((0..classes).map(|k| {
                    if k == label {
                        0.7
                    } else {
                        0.3 / (classes - 1) as f32
                    }
                }));
            }
        }
        let probabilities = decimate(
            ProbabilityImage::new(frame.width(), frame.height(), classes, probs)?,
            args.probability_scale,
        )?;
        for (m, map) in maps.iter_mut().enumerate() {
            let start = Instant::now();
            map.integrate(
                ObservationId(index as u64),
                &pose,
                &frame,
                sequence.camera(),
                &probabilities,
            )?;
            times[m].push(start.elapsed().as_secs_f64());
        }
        used += 1;
    }
    ensure!(
        used > 0,
        "{}: no frame has a ground-truth pose",
        path.display()
    );
    println!(
        "{used} real frames of {} (every 10th) at {}x{}, {classes} synthetic classes{}, 2 cm voxels{}, {} threads",
        path.display(),
        sequence.camera().width,
        sequence.camera().height,
        scale_note(args.probability_scale),
        stride_note(args.pixel_stride),
        rayon::current_num_threads()
    );
    for ((name, _), (map, t)) in storages.iter().zip(maps.iter().zip(times)) {
        println!(
            "{name}: integrate_ms_median {:.2} (p90 {:.2}); voxels {}; voxel_bytes_per_voxel {:.1}",
            median_ms(t.clone()),
            p90_ms(t),
            map.voxel_count(),
            map.voxel_memory_bytes() as f64 / map.voxel_count().max(1) as f64
        );
    }
    Ok(ExitCode::SUCCESS)
}
