//! Unit tests of the network's modules (seeded; flex CPU device).

use burn::module::Module;
use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};

use crate::backbone::{Backbone, BackboneKind};
use crate::fusion::{Fusion, FusionKind};
use crate::loss::{class_weights, weighted_nll, CLASS_WEIGHT_DELTA};
use crate::net::{Branch, PointGrid, PvInput, PvNetConfig, POINT_STRIDES};
use crate::voxelnet::VoxelNetConfig;

/// The flex device, its generator seeded (burn's generator may be global: tests running at
/// the same time share it, so no assertion depends on the particular draws).
fn device() -> Device {
    let d = Device::flex();
    d.seed(3);
    d
}

fn random<const D: usize>(shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
}

fn input(config: &PvNetConfig, batch: usize, device: &Device) -> PvInput {
    let [h, w] = config.input_size;
    let cloud = |s: usize| {
        let grid = [h / s, w / s];
        let n = grid[0] * grid[1];
        PointGrid {
            points: random([batch, 6, n], device),
            valid: Tensor::ones([batch, 1, n], device),
            grid,
        }
    };
    PvInput {
        rgb: random([batch, 3, h, w], device),
        clouds: POINT_STRIDES.map(cloud),
    }
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    // Unwrap: an empty fallback would make equality assertions pass vacuously.
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn backbones_give_features_at_strides_4_to_32() {
    // Expect: every trunk's pyramid has its documented channels at h/4 … h/32.
    let d = device();
    for kind in [
        BackboneKind::Small,
        BackboneKind::Vgg16,
        BackboneKind::ResNet18,
    ] {
        let net = Backbone::new(kind, &d);
        let p = net.forward(random([1, 3, 64, 96], &d));
        let [c2, c3, c4, c5] = kind.channels();
        assert_eq!(p.pool2.dims(), [1, c2, 16, 24], "{kind:?}");
        assert_eq!(p.pool3.dims(), [1, c3, 8, 12], "{kind:?}");
        assert_eq!(p.pool4.dims(), [1, c4, 4, 6], "{kind:?}");
        assert_eq!(p.pool5.dims(), [1, c5, 2, 3], "{kind:?}");
    }
}

#[test]
fn every_branch_scores_every_pixel() {
    // Expect: PixelNet, VoxelNet and the fused network all return [batch, classes, h, w].
    let d = device();
    let mut config = PvNetConfig::small(5);
    config.input_size = [64, 96];
    let net = config.init(&d).unwrap();
    for branch in [Branch::Pixel, Branch::Voxel, Branch::Fused] {
        let out = net.forward(input(&config, 2, &d), branch);
        assert_eq!(out.dims(), [2, 5, 64, 96], "{branch:?}");
    }
}

#[test]
fn bad_configurations_are_refused() {
    // Expect: a size that is not a multiple of 32 and disagreeing class counts are named.
    let mut config = PvNetConfig::small(5);
    config.input_size = [100, 96];
    assert!(config
        .validate()
        .unwrap_err()
        .to_string()
        .contains("100x96"));
    let mut config = PvNetConfig::small(5);
    config.voxel = VoxelNetConfig::small(6);
    assert!(config.validate().unwrap_err().to_string().contains("6"));
}

#[test]
fn softmax_fusion_weights_are_non_negative_and_sum_to_one() {
    // Expect: at every pixel the n·c weights lie in [0, 1] and sum to 1 (paper, eq. 6).
    let d = device();
    let fusion = Fusion::new(FusionKind::SoftmaxWeighted, 3, 4, &d);
    let maps: Vec<Tensor<4>> = (0..3).map(|_| random([2, 4, 5, 7], &d) * 3.0).collect();
    let w = fusion.weights(&maps).unwrap();
    assert_eq!(w.dims(), [2, 12, 5, 7]);
    let min = values(w.clone().min());
    assert!(min[0] >= 0.0, "{min:?}");
    for s in values(w.sum_dim(1)) {
        assert!((s - 1.0).abs() < 1e-5, "{s}");
    }
}

#[test]
fn equal_weight_fusion_is_the_mean() {
    // Expect: the baseline returns (a + b) / 2 exactly.
    let d = device();
    let fusion = Fusion::new(FusionKind::EqualWeight, 2, 3, &d);
    let a = random([1, 3, 4, 4], &d);
    let b = random([1, 3, 4, 4], &d);
    let expected = values((a.clone() + b.clone()) / 2.0);
    let got = values(fusion.forward(vec![a, b]));
    for (e, g) in expected.iter().zip(&got) {
        assert!((e - g).abs() < 1e-6);
    }
}

#[test]
fn fusion_gradients_match_finite_differences() {
    // Expect: d(Σ target ⊙ fuse(a, b))/da from autodiff matches central differences to 1e-3.
    let d = device();
    let ad = d.clone().autodiff();
    let fusion = Fusion::new(FusionKind::SoftmaxWeighted, 2, 3, &d);
    let a0 = random([1, 3, 2, 2], &d);
    let b0 = random([1, 3, 2, 2], &d);
    let target = random([1, 3, 2, 2], &d);
    let objective =
        |f: &Fusion, a: Tensor<4>, b: Tensor<4>, t: Tensor<4>| (f.forward(vec![a, b]) * t).sum();
    let fusion_ad = fusion.clone().fork(&ad);
    let a = Tensor::<4>::from_data(a0.to_data(), &ad).require_grad();
    let b = Tensor::<4>::from_data(b0.to_data(), &ad);
    let t = Tensor::<4>::from_data(target.to_data(), &ad);
    let grads = objective(&fusion_ad, a.clone(), b, t).backward();
    let analytic = values(a.grad(&grads).unwrap());
    let base = values(a0.clone());
    let h = 1e-2f32;
    for k in 0..base.len() {
        let shifted = |delta: f32| {
            let mut v = base.clone();
            v[k] += delta;
            let a = Tensor::<4>::from_data(TensorData::new(v, [1, 3, 2, 2]), &d);
            values(objective(&fusion, a, b0.clone(), target.clone()))[0]
        };
        let numeric = (shifted(h) - shifted(-h)) / (2.0 * h);
        assert!(
            (numeric - analytic[k]).abs() < 1e-3 * (1.0 + numeric.abs()),
            "element {k}: numeric {numeric} analytic {}",
            analytic[k]
        );
    }
}

#[test]
fn loss_weights_follow_the_formula() {
    // Expect: 2^ceil(log10(0.025 / p)) by hand for frequencies 0.5, 0.025, 0.0025 and 0.001 of
    // the non-void pixels (counts out of 10 000): 0.5, 1, 2, 4; void and absent classes 0.
    let counts = [777, 5000, 250, 25, 10, 0, 4715];
    let w = class_weights(&counts, Some(0), CLASS_WEIGHT_DELTA);
    assert_eq!(w[..6], [0.0, 0.5, 1.0, 2.0, 4.0, 0.0]);
}

#[test]
fn weighted_nll_matches_a_hand_computation() {
    // Expect: two pixels, classes weighted 1 and 2, the second pixel void: the loss is the
    // first pixel's −log softmax times its class weight.
    let d = device();
    let scores = Tensor::<4>::from_data(
        TensorData::new(vec![1.0f32, 0.0, 0.0, 3.0], [1, 2, 1, 2]),
        &d,
    );
    let labels = Tensor::<3, Int>::from_data(TensorData::new(vec![1i64, 0], [1, 1, 2]), &d);
    let mask = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 1, 2]), &d);
    let weights = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 2.0], [2]), &d);
    let loss = values(weighted_nll(scores, labels, mask, weights))[0];
    // Pixel 0: logits (1, 0), label 1: −log(e⁰ / (e¹ + e⁰)) · 2.
    let expected = 2.0 * (1.0f32.exp() + 1.0).ln();
    assert!((loss - expected).abs() < 1e-5, "{loss} vs {expected}");
}

#[test]
fn saved_weights_load_to_identical_outputs() {
    // Expect: save → load into a freshly initialised network → the same scores.
    let d = device();
    let mut config = PvNetConfig::small(4);
    config.input_size = [64, 64];
    let net = config.init(&d).unwrap();
    let x = input(&config, 1, &d);
    let before = values(net.forward(x.clone(), Branch::Fused));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.bpk");
    net.save_file(&path).unwrap();
    let other = config.init(&d).unwrap();
    assert_ne!(values(other.forward(x.clone(), Branch::Fused)), before);
    let loaded = other.try_load_file(&path).unwrap();
    let after = values(loaded.forward(x, Branch::Fused));
    assert_eq!(before, after);
}

#[test]
fn empty_cells_score_zero_and_do_not_move_the_global_feature() {
    // Expect: an invalid point's scores are 0, and changing its coordinates changes nothing.
    let d = device();
    let net = VoxelNetConfig::small(3).init(&d);
    let points = random([1, 6, 8], &d);
    let valid = Tensor::<3>::from_data(
        TensorData::new(vec![1.0f32, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0], [1, 1, 8]),
        &d,
    );
    let a = values(net.point_scores(points.clone(), valid.clone()));
    for c in 0..3 {
        assert_eq!(a[c * 8 + 2], 0.0);
    }
    let moved = points
        .clone()
        .slice_assign([0..1, 0..6, 2..3], Tensor::<3>::ones([1, 6, 1], &d) * 50.0);
    let b = values(net.point_scores(moved, valid));
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-5);
    }
}

#[test]
fn weight_files_round_trip_and_wrong_shapes_are_named() {
    // Expect: save + load gives the same outputs; a card with another class count makes the
    // load fail with an error naming the file and a tensor.
    let d = device();
    let mut config = PvNetConfig::small(4);
    config.input_size = [64, 64];
    let net = config.init(&d).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.bpk");
    let card = crate::weights::ModelCard::describe(&config, "small", "nothing (a test)");
    crate::weights::save(&net, &card, &path).unwrap();
    let (loaded, loaded_config, loaded_card) = crate::weights::load(&path, &d).unwrap();
    assert_eq!((loaded_config, loaded_card), (config.clone(), card.clone()));
    let x = input(&config, 1, &d);
    assert_eq!(
        values(net.forward(x.clone(), Branch::Fused)),
        values(loaded.forward(x, Branch::Fused))
    );
    let wrong = crate::weights::ModelCard { classes: 5, ..card };
    std::fs::write(
        crate::weights::card_path(&path),
        toml::to_string(&wrong).unwrap(),
    )
    .unwrap();
    let err = crate::weights::load(&path, &d).unwrap_err().to_string();
    assert!(err.contains("model.bpk"), "{err}");
    assert!(err.contains("weight") || err.contains("bias"), "{err}");
}

/// Applies a `weights` fuzz input (byte 0 even: 5-byte `[offset u32][xor]` edits, then a
/// truncation by the last 2 bytes) to a record, as `fuzz/fuzz_targets/weights.rs` does.
fn apply_fuzz_edits(record: &mut Vec<u8>, input: &[u8]) {
    let rest = &input[1..];
    let (edits, cut) = rest.split_at(rest.len() - rest.len() % 5);
    for e in edits.chunks_exact(5) {
        let offset = u32::from_le_bytes([e[0], e[1], e[2], e[3]]) as usize % record.len();
        record[offset] ^= e[4];
    }
    if let [a, b] = cut.get(..2).unwrap_or_default() {
        let keep = u16::from_le_bytes([*a, *b]) as usize;
        if keep < record.len() {
            record.truncate(keep);
        }
    }
}

#[test]
fn corrupt_weight_records_are_errors_not_panics() {
    // Expect: the record the `weights` fuzz target crashed on (a float tensor's dtype turned
    // into I32; burn panicked "Expected float dtype") loads as a clean result, never a panic.
    let d = device();
    let mut config = PvNetConfig::small(4);
    config.input_size = [32, 32];
    let net = config.init(&d).unwrap();
    let card = crate::weights::ModelCard::describe(&config, "small", "fuzzing");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.bpk");
    crate::weights::save(&net, &card, &path).unwrap();
    let mut record = std::fs::read(&path).unwrap();
    let card_text = std::fs::read_to_string(crate::weights::card_path(&path)).unwrap();
    let input = include_bytes!("../../../tests/data/fuzz/weights-int-dtype.bin");
    apply_fuzz_edits(&mut record, input);
    let result = std::panic::catch_unwind(|| {
        crate::weights::load_from_bytes(&card_text, &record, &path, &d).map(|_| ())
    });
    assert!(result.is_ok(), "loading panicked");
}

/// A `w × h` image from a function of (column, row) giving a grey level 0–255.
fn grey_image(w: usize, h: usize, f: impl Fn(usize, usize) -> u8) -> Vec<[u8; 3]> {
    (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| {
            let v = f(x, y);
            [v, v, v]
        })
        .collect()
}

#[test]
fn bilateral_resize_keeps_flat_regions_and_edges_sharp() {
    // Expect: a flat image stays flat; a step edge downsampled 4× stays two-valued with the
    // bilateral resize while bilinear makes intermediate greys; a gentle ramp agrees with
    // bilinear to 0.01.
    use crate::data::{resize_rgb, ResizeKind};
    let flat = grey_image(40, 30, |_, _| 90);
    for kind in [ResizeKind::Bilinear, ResizeKind::Bilateral] {
        for v in resize_rgb(&flat, (40, 30), (16, 12), kind).unwrap() {
            assert!((v - 90.0 / 255.0).abs() < 1e-6, "{kind:?}: {v}");
        }
    }
    // Edge at column 30 (not aligned with the 4× grid: output column 7 straddles it).
    let step = grey_image(64, 16, |x, _| if x < 30 { 20 } else { 230 });
    let (lo, hi) = (20.0 / 255.0, 230.0 / 255.0);
    let near_one = |v: f32| (v - lo).abs() < 0.05 || (v - hi).abs() < 0.05;
    let bilateral = resize_rgb(&step, (64, 16), (16, 4), ResizeKind::Bilateral).unwrap();
    assert!(bilateral.iter().all(|&v| near_one(v)), "{bilateral:?}");
    let bilinear = resize_rgb(&step, (64, 16), (16, 4), ResizeKind::Bilinear).unwrap();
    assert!(bilinear.iter().any(|&v| !near_one(v)), "{bilinear:?}");
    // Empty or inconsistent sizes are errors.
    assert!(resize_rgb(&flat, (0, 30), (16, 12), ResizeKind::Bilateral).is_err());
    assert!(resize_rgb(&flat, (41, 30), (16, 12), ResizeKind::Bilinear).is_err());
    assert!(resize_rgb(&flat, (40, 30), (0, 12), ResizeKind::Bilinear).is_err());
    // A ramp of one grey level a pixel.
    let ramp = grey_image(64, 48, |x, _| (60 + x) as u8);
    let a = resize_rgb(&ramp, (64, 48), (32, 24), ResizeKind::Bilateral).unwrap();
    let b = resize_rgb(&ramp, (64, 48), (32, 24), ResizeKind::Bilinear).unwrap();
    // Away from the left and right borders, where the bilateral window is cut.
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        let column = i % 32;
        if (2..30).contains(&column) {
            assert!((x - y).abs() < 0.01, "column {column}: {x} vs {y}");
        }
    }
}

#[test]
fn model_cards_carry_the_resize_kind() {
    // Expect: a card without `resize` reads as bilinear; bilateral round-trips; a bad name is
    // refused naming the choices.
    use crate::data::ResizeKind;
    use crate::weights::ModelCard;
    let mut config = PvNetConfig::small(5);
    let card = ModelCard::describe(&config, "small", "test");
    let mut text = toml::to_string(&card).unwrap();
    text = text
        .lines()
        .filter(|l| !l.starts_with("resize"))
        .collect::<Vec<_>>()
        .join("\n");
    let old: ModelCard = toml::from_str(&text).unwrap();
    assert_eq!(old.config().unwrap().resize, ResizeKind::Bilinear);
    config.resize = ResizeKind::Bilateral;
    let card = ModelCard::describe(&config, "small", "test");
    assert_eq!(card.config().unwrap().resize, ResizeKind::Bilateral);
    let bad = ModelCard {
        resize: "nearest".into(),
        ..card
    };
    assert!(bad
        .config()
        .unwrap_err()
        .to_string()
        .contains("bilinear or bilateral"));
}
