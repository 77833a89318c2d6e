//! The adapted Pixel-Voxel network on the shipped real trunk: its step-0 equality with the
//! remapped trunk, burn against the CPU engine, the grid geometry, weight files, resuming and
//! the voxel stage's mirror.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};
use pvmap_core::io::images::read_rgb;
use pvmap_core::rng::Rng;
use pvmap_core::{CameraPreset, DepthImage, RgbdFrame};
use pvmap_pvnet::adapted::train::{agreement, AdaptOptions, AdaptSample, Adapter};
use pvmap_pvnet::adapted::trunk::{cell_pixels, cell_points, ADE20K_LOGITS};
use pvmap_pvnet::adapted::{
    weights, AdaptedConfig, AdaptedInput, AdaptedSegmenter, PointFrame, Trunk, TrunkOutput,
};
use pvmap_pvnet::data::CpuGrid;
use pvmap_pvnet::infer::CpuAdapted;
use pvmap_pvnet::Branch;
use pvmap_semantics::{LabelMap, LabelSet, ProbabilityImage};

fn repo(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path)
}

fn trunk(size: usize) -> Trunk {
    let segmenter = pvmap_onnx::OnnxSegmenter::from_card(repo("models/ade20k/card.toml")).unwrap();
    Trunk::ade20k(segmenter, &LabelSet::sun_rgbd_37())
        .unwrap()
        .with_input_size([size, size])
        .unwrap()
}

fn kitchen() -> Option<pvmap_core::RgbImage> {
    let path = repo("../shared/data/rgbd/7scenes_redkitchen_300/frame-000100.color.jpg");
    if !path.exists() {
        eprintln!("skipped: {} is absent", path.display());
        return None;
    }
    Some(read_rgb(path).unwrap())
}

/// Every parameter of `net` replaced by seeded noise (so that no branch is trivially zero).
fn randomised(
    net: pvmap_pvnet::adapted::AdaptedPvNet,
    seed: u64,
) -> pvmap_pvnet::adapted::AdaptedPvNet {
    let mut rng = Rng::new(seed);
    let device = Device::flex();
    let w = net.pixel.weight.val();
    let dims = w.dims();
    let values: Vec<f32> = (0..dims[0] * dims[1])
        .map(|_| (rng.uniform() as f32 - 0.5) * 0.05)
        .collect();
    let mut net = net;
    net.pixel.weight = Param::from_tensor(Tensor::<2>::from_data(
        TensorData::new(values, dims),
        &device,
    ));
    net
}

#[test]
fn the_untrained_pixel_branch_is_exactly_the_remapped_trunk_on_a_real_frame() {
    // Expect: at step 0 the pixel branch's softmax on the trunk's grid equals the trunk's own
    // logits made probabilities and summed by LabelMap (an independent path) to 1e-5, so its
    // labels are the remap's.
    let Some(rgb) = kitchen() else { return };
    let trunk = trunk(321);
    let out = trunk.run(&rgb).unwrap();
    let segmenter = trunk.segmenter();
    let input = segmenter.input_for(&rgb).unwrap();
    let (_, values) = segmenter
        .model()
        .run_with_values(&input, segmenter.input_size(), &[ADE20K_LOGITS])
        .unwrap();
    let logits = &values[0];
    let mut p = logits.data.clone();
    assert!(pvmap_semantics::softmax::softmax_pixels(
        &mut p,
        logits.channels
    ));
    let native = ProbabilityImage::new(
        logits.width as u32,
        logits.height as u32,
        logits.channels,
        p,
    )
    .unwrap();
    let remapped = LabelMap::ade20k_to(&LabelSet::sun_rgbd_37())
        .unwrap()
        .map_probabilities(&native)
        .unwrap();
    let config = AdaptedConfig::new(38, out.feature_channels);
    let engine = CpuAdapted::compile(&config.init(&Device::flex()).unwrap()).unwrap();
    let cloud = CpuGrid {
        points: vec![0.0; 6 * out.cells()],
        valid: vec![0.0; out.cells()],
        grid: out.grid,
    };
    let scores = engine.forward(&out, &cloud, Branch::Pixel).unwrap();
    let n = out.cells();
    let (mut worst, mut same) = (0.0f32, 0usize);
    for (i, expected) in remapped.as_slice().chunks_exact(38).enumerate() {
        let row: Vec<f32> = (0..38).map(|k| scores[k * n + i]).collect();
        let max = row.iter().copied().fold(f32::MIN, f32::max);
        let sum: f32 = row.iter().map(|v| (v - max).exp()).sum();
        for (v, e) in row.iter().zip(expected) {
            worst = worst.max(((v - max).exp() / sum - e).abs());
        }
        let arg = |r: &[f32]| (0..38).max_by(|&a, &b| r[a].total_cmp(&r[b])).unwrap();
        same += usize::from(arg(&row) == arg(expected));
    }
    assert!(worst < 1e-5, "largest probability difference {worst}");
    assert_eq!(same, n, "{same} of {n} cells share the remap's label");
}

#[test]
fn the_cpu_engine_gives_burns_scores_on_a_real_frame() {
    // Expect: every branch of a randomised network scores a real frame's trunk output (at the
    // shipped 513x513) and a synthetic cloud the same in the CPU engine as in burn's forward (to
    // 1e-3 on scores of order 10), with the correction on every class and restricted to the
    // shipped model's 14 classes (the engine's own renormalisation path).
    let Some(rgb) = kitchen() else { return };
    let out = trunk(513).run(&rgb).unwrap();
    let device = Device::flex();
    let n = out.cells();
    let mut rng = Rng::new(5);
    let cloud = CpuGrid {
        points: (0..6 * n).map(|_| rng.uniform() as f32 - 0.5).collect(),
        valid: (0..n).map(|i| f32::from(u8::from(i % 7 != 0))).collect(),
        grid: out.grid,
    };
    let shipped = vec![1, 2, 3, 5, 7, 9, 11, 12, 16, 25, 29, 30, 31, 36];
    for corrected in [Vec::new(), shipped] {
        let mut config = AdaptedConfig::new(38, out.feature_channels);
        config.corrected_classes = corrected.clone();
        let net = randomised(config.init(&device).unwrap(), 3);
        let engine = CpuAdapted::compile(&net).unwrap();
        for branch in [Branch::Pixel, Branch::Voxel, Branch::Fused] {
            let ours = engine.forward(&out, &cloud, branch).unwrap();
            let input = AdaptedInput {
                features: Tensor::from_data(
                    TensorData::new(out.features.clone(), [n, out.feature_channels]),
                    &device,
                ),
                remap_log: Tensor::from_data(
                    TensorData::new(out.remap_log.clone(), [n, 38]),
                    &device,
                ),
                points: Tensor::from_data(
                    TensorData::new(cloud.points.clone(), [1, 6, n]),
                    &device,
                ),
                valid: Tensor::from_data(TensorData::new(cloud.valid.clone(), [1, 1, n]), &device),
                grid: out.grid,
            };
            let theirs: Vec<f32> = net
                .valid()
                .forward(input, branch)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let worst = ours
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                worst < 1e-3,
                "{branch:?}, corrected {corrected:?}: largest difference {worst}"
            );
        }
    }
}

#[test]
fn cells_stand_on_the_frame_pixels_of_the_align_corners_grid() {
    // Expect: a 3x3 grid over a 9x9 input (stride 4) on an 18x18 frame stands on input pixels
    // 0, 4, 8, i.e. frame pixels (x + ½)·2 − ½ rounded = 1 (0.5 rounds away), 8.5 → 9, 16.5 → 17;
    // a grid the input's size on a frame of that size is the identity.
    let cells = cell_pixels([3, 3], [9, 9], 18, 18);
    let xs: Vec<u32> = cells.iter().take(3).map(|c| c.0).collect();
    assert_eq!(xs, vec![1, 9, 17]);
    let identity = cell_pixels([4, 5], [4, 5], 5, 4);
    for (k, &(u, v)) in identity.iter().enumerate() {
        assert_eq!((u as usize, v as usize), (k % 5, k / 5));
    }
    // A cell's point back-projects its pixel's depth; cells without depth are flagged 0.
    let camera = CameraPreset::PrimeSense.camera().scaled_to(5, 4).unwrap();
    let mut depth = DepthImage::filled(5, 4, 2.0);
    depth.as_mut_slice()[7] = 0.0;
    let frame =
        RgbdFrame::new(0.0, pvmap_core::RgbImage::filled(5, 4, [255, 0, 0]), depth).unwrap();
    let cloud = cell_points(&frame, &camera, [4, 5], &identity).unwrap();
    let n = 20;
    assert_eq!(cloud.valid.iter().filter(|&&v| v == 0.0).count(), 1);
    assert_eq!(cloud.valid[7], 0.0);
    assert!((cloud.points[2 * n] - 2.0).abs() < 1e-6, "z of cell 0");
    assert!((cloud.points[3 * n] - 0.5).abs() < 1e-6, "R of cell 0");
    assert!(cell_points(&frame, &camera, [4, 5], &identity[..19]).is_err());
}

fn toy_samples(count: usize, seed: u64) -> Vec<AdaptSample> {
    let mut rng = Rng::new(seed);
    let (grid, f, c) = ([4, 6], 8, 5);
    let n = grid[0] * grid[1];
    (0..count)
        .map(|s| {
            let targets: Vec<u16> = (0..n).map(|_| rng.below(c) as u16).collect();
            let features = targets
                .iter()
                .flat_map(|&t| (0..f).map(move |j| if j == usize::from(t) { 1.0 } else { 0.0 }))
                .map(|v: f32| v + 0.1 * (rng.uniform() as f32 - 0.5))
                .collect();
            let trunk = TrunkOutput {
                grid,
                input_size: [13, 21],
                features,
                feature_channels: f,
                remap_log: vec![-(c as f32).ln(); n * c],
                classes: c,
            };
            let cloud = CpuGrid {
                points: (0..6 * n).map(|_| rng.uniform() as f32).collect(),
                valid: vec![1.0; n],
                grid,
            };
            AdaptSample {
                trunk,
                cloud,
                targets,
                name: format!("toy {s}"),
                scene: s % 2,
            }
        })
        .collect()
}

#[test]
fn training_learns_the_targets_and_a_resumed_run_ends_where_an_uninterrupted_one_does() {
    // Expect: on toy samples whose features name their class, the pixel stage lifts the
    // held-out agreement from chance (all scores equal) to above 90 %; stopping after every
    // epoch, saving and resuming gives the same weights (to 1e-6) as running straight through.
    let samples = toy_samples(6, 11);
    let (train, held_out) = samples.split_at(5);
    let config = AdaptedConfig::new(5, 8);
    let options = AdaptOptions {
        epochs: [3, 1, 1],
        batch_cells: 16,
        ..AdaptOptions::default()
    };
    let weights_of = |net: &pvmap_pvnet::adapted::AdaptedPvNet| -> Vec<f32> {
        net.pixel
            .weight
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let class_weights = vec![0.0, 1.0, 1.0, 1.0, 1.0];
    let mut straight = Adapter::new(
        config.init(&Device::flex()).unwrap(),
        options.clone(),
        class_weights.clone(),
    )
    .unwrap();
    let mut last = None;
    while !straight.finished() {
        last = Some(straight.epoch(train, held_out, &mut |_, _| {}).unwrap());
    }
    let dir = tempfile::tempdir().unwrap();
    let record = dir.path().join("adapted.bpk");
    let card = weights::AdaptedCard {
        trunk: "ade20k".into(),
        label_set: "toy".into(),
        input_size: [13, 21],
        network: config.clone(),
        trained_on: "toy".into(),
    };
    let mut net = config.init(&Device::flex()).unwrap();
    let mut first = true;
    loop {
        let mut a = if first {
            Adapter::new(net, options.clone(), class_weights.clone()).unwrap()
        } else {
            Adapter::resume(net, options.clone(), class_weights.clone(), dir.path()).unwrap()
        };
        first = false;
        if a.finished() {
            net = a.net().unwrap();
            break;
        }
        let report = a.epoch(train, held_out, &mut |_, _| {}).unwrap();
        if report.stage == pvmap_pvnet::adapted::train::AdaptStage::Pixel && report.epoch == 2 {
            assert!(report.held_out_agreement.unwrap() > 0.9, "{report:?}");
        }
        weights::save(&a.net().unwrap(), &card, &record).unwrap();
        a.save(dir.path()).unwrap();
        net = weights::load(&record, &Device::flex()).unwrap().0;
    }
    assert!(last.is_some());
    let (a, b) = (weights_of(&straight.net().unwrap()), weights_of(&net));
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-6, "resumed weights differ by {worst}");
}

#[test]
fn distillation_holds_the_pixel_branch_to_its_teacher() {
    // Expect: with a teacher that names the class after each cell's target (0.4 against 0.15),
    // the pixel stage without distillation follows the targets on the held-out cells and with
    // a distillation weight of 10 follows the teacher on more of them and the targets on fewer.
    let c = 5;
    let mut samples = toy_samples(6, 13);
    for s in &mut samples {
        let n = s.targets.len();
        for i in 0..n {
            let teacher = (usize::from(s.targets[i]) + 1) % c;
            for k in 0..c {
                s.trunk.remap_log[i * c + k] = if k == teacher { 0.4f32 } else { 0.15 }.ln();
            }
        }
    }
    let teacher_labelled: Vec<AdaptSample> = samples
        .iter()
        .map(|s| {
            let mut t = s.clone();
            for (i, label) in t.targets.iter_mut().enumerate() {
                // Void targets stay void, so both agreements count the same cells.
                if *label != 0 {
                    *label = ((usize::from(s.targets[i]) + 1) % c) as u16;
                }
            }
            t
        })
        .collect();
    let (train, held_out) = samples.split_at(5);
    let trained = |distill: f32| {
        let options = AdaptOptions {
            epochs: [6, 0, 0],
            learning_rate: [0.05, 1e-3, 1e-3],
            batch_cells: 16,
            distill,
            ..AdaptOptions::default()
        };
        let net = AdaptedConfig::new(c, 8).init(&Device::flex()).unwrap();
        let mut a = Adapter::new(net, options, vec![0.0, 1.0, 1.0, 1.0, 1.0]).unwrap();
        while !a.finished() {
            a.epoch(train, held_out, &mut |_, _| {}).unwrap();
        }
        let engine = CpuAdapted::compile(&a.net().unwrap()).unwrap();
        let agree = |samples: &[AdaptSample]| {
            pvmap_pvnet::adapted::train::agreement(&engine, samples, Branch::Pixel)
                .unwrap()
                .unwrap()
        };
        (agree(held_out), agree(&teacher_labelled[5..]))
    };
    let (free_targets, free_teacher) = trained(0.0);
    let (held_targets, held_teacher) = trained(10.0);
    assert!(free_targets > 0.9, "without distillation {free_targets}");
    assert!(
        held_teacher > free_teacher && held_targets < free_targets,
        "teacher {held_teacher} vs {free_teacher}, targets {held_targets} vs {free_targets}"
    );
}

#[test]
fn out_of_scene_fusion_trains_on_the_other_scenes_voxel_scores() {
    // Expect: with every sample in one scene the out-of-scene fusion is the plain one (the
    // same fused scores, bit for bit); with two scenes it trains the stack on other voxel
    // scores (different fused scores), and both runs finish every stage.
    let fusion_weights = |samples: &[AdaptSample], out_of_scene: bool| -> Vec<f32> {
        let options = AdaptOptions {
            epochs: [1, 2, 2],
            batch_cells: 16,
            ..AdaptOptions::default()
        };
        let config = AdaptedConfig::new(5, 8);
        let device = Device::flex();
        device.seed(3);
        let net = config.init(&device).unwrap();
        device.seed(4);
        let fresh = config.init(&device).unwrap();
        let mut a = Adapter::new(net, options, vec![0.0, 1.0, 1.0, 1.0, 1.0]).unwrap();
        if out_of_scene {
            a = a.with_out_of_scene_fusion(fresh);
        }
        while !a.finished() {
            a.epoch(samples, &[], &mut |_, _| {}).unwrap();
        }
        let engine = CpuAdapted::compile(&a.net().unwrap()).unwrap();
        engine
            .forward(&samples[0].trunk, &samples[0].cloud, Branch::Fused)
            .unwrap()
    };
    let mut one_scene = toy_samples(4, 17);
    for s in &mut one_scene {
        s.scene = 0;
    }
    assert_eq!(
        fusion_weights(&one_scene, false),
        fusion_weights(&one_scene, true)
    );
    let two_scenes = toy_samples(4, 17);
    assert_ne!(
        fusion_weights(&two_scenes, false),
        fusion_weights(&two_scenes, true)
    );
}

#[test]
fn the_voxel_stage_mirrors_only_point_frames_with_an_x() {
    // Expect: when a cell's class is the sign of its first point channel (a surface's normal
    // along up: floor or ceiling), VoxelNet learns it (> 90 % held-out) in the surface frame,
    // which the mirror leaves alone; read as the camera frame's x, which the mirror negates on
    // half the steps, the sign says nothing and the branch stays near chance (< 75 %).
    let mut samples = toy_samples(16, 23);
    for s in &mut samples {
        let n = s.targets.len();
        for i in 0..n {
            let up = if s.targets[i] % 2 == 0 { 1.0 } else { -1.0 };
            s.cloud.points[i] = up;
            s.targets[i] = if up > 0.0 { 1 } else { 2 };
        }
    }
    let (train, held_out) = samples.split_at(12);
    let held_out_agreement = |points: PointFrame| -> f64 {
        let mut config = AdaptedConfig::new(5, 8);
        config.points = points;
        let device = Device::flex();
        device.seed(5);
        let options = AdaptOptions {
            epochs: [0, 30, 0],
            ..AdaptOptions::default()
        };
        let net = config.init(&device).unwrap();
        let mut a = Adapter::new(net, options, vec![0.0, 1.0, 1.0, 1.0, 1.0]).unwrap();
        while !a.finished() {
            a.epoch(train, &[], &mut |_, _| {}).unwrap();
        }
        let engine = CpuAdapted::compile(&a.net().unwrap()).unwrap();
        agreement(&engine, held_out, Branch::Voxel)
            .unwrap()
            .unwrap()
    };
    let surface = held_out_agreement(PointFrame::Surface);
    let camera = held_out_agreement(PointFrame::Camera);
    eprintln!("held-out agreement: surface frame {surface:.3}, camera frame {camera:.3}");
    assert!(surface > 0.9, "surface frame: {surface}");
    assert!(camera < 0.75, "camera frame: {camera}");
}

#[test]
fn bad_weight_files_are_errors_naming_the_file() {
    // Expect: a record of another shape, a card of an unknown trunk and a missing record are
    // errors naming the file, never a panic.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.bpk");
    let device = Device::flex();
    let card = weights::AdaptedCard {
        trunk: "ade20k".into(),
        label_set: "sunrgbd37".into(),
        input_size: [513, 513],
        network: AdaptedConfig::new(38, 256),
        trained_on: "test".into(),
    };
    weights::save(
        &AdaptedConfig::new(38, 128).init(&device).unwrap(),
        &card,
        &path,
    )
    .unwrap();
    let e = weights::load(&path, &device).unwrap_err().to_string();
    assert!(e.contains("w.bpk"), "{e}");
    let text = std::fs::read_to_string(dir.path().join("w.toml"))
        .unwrap()
        .replace("\"ade20k\"", "\"other\"");
    let e = weights::load_from_bytes(&text, &[], &path, &device)
        .unwrap_err()
        .to_string();
    assert!(e.contains("trunk"), "{e}");
    let e = weights::load(&dir.path().join("none.bpk"), &device)
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.toml"), "{e}");
}

#[test]
fn a_segmenter_of_the_wrong_class_count_is_refused() {
    // Expect: a 13-class network for a 38-class label set is an error, not a panic.
    let Some(_) = kitchen() else { return };
    let t = trunk(129);
    let net = AdaptedConfig::new(13, 256).init(&Device::flex()).unwrap();
    assert!(AdaptedSegmenter::new(t, net, LabelSet::sun_rgbd_37()).is_err());
}
