//! A tiny Pixel-Voxel network overfits a handful of rendered, labelled frames.

use burn::tensor::Device;
use nalgebra::Vector3;
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_pvnet::data::prepare;
use pvmap_pvnet::train::{evaluate, Stage, TrainConfig, Trainer};
use pvmap_pvnet::{Branch, PvNetConfig};
use pvmap_semantics::{class_weights, LabelSet, CLASS_WEIGHT_DELTA};
use pvmap_sim::{look_pose, render, ScenePreset};

#[test]
fn tiny_network_overfits_four_frames() {
    // Expect: 100 SGD steps on four 64×96 frames of the living room lower the fused network's
    // loss at least 10× and reach ≥ 90 % pixel accuracy on those frames.
    let labels = LabelSet::sun_rgbd_37();
    let scene = ScenePreset::LivingRoom.build(7);
    let camera = PinholeCamera::new(80.0, 80.0, 47.5, 31.5, 96, 64).unwrap();
    let centre = scene.free_space().centre().cast::<f64>();
    let mut config = PvNetConfig::small(labels.len());
    config.input_size = [64, 96];
    let samples: Vec<_> = (0..4)
        .map(|k| {
            let yaw = k as f64 * std::f64::consts::FRAC_PI_2;
            let pose = look_pose(centre + Vector3::new(0.2, 0.0, 0.0), yaw, -0.2);
            let r = render(&scene, &camera, &pose);
            let frame = RgbdFrame::new(k as f64, r.rgb(), r.depth_m.clone()).unwrap();
            prepare(&frame, &camera, Some(&r.labels), labels.void(), &config).unwrap()
        })
        .collect();
    let mut counts = vec![0u64; labels.len()];
    for s in &samples {
        let (ids, mask) = s.labels.as_ref().unwrap();
        for (&id, &m) in ids.iter().zip(mask) {
            if m > 0.0 {
                counts[id as usize] += 1;
            }
        }
    }
    let weights: Vec<f32> = class_weights(&counts, labels.void(), CLASS_WEIGHT_DELTA)
        .iter()
        .map(|&w| w as f32)
        .collect();
    let device = Device::flex();
    device.seed(1);
    let net = config.init(&device).unwrap();
    let mut train = TrainConfig::paper(Stage::Fusion, 100);
    train.batch_size = 4;
    train.learning_rate = 0.01;
    train.flip = false;
    let mut trainer = Trainer::new(net, train, &weights, device.clone().autodiff()).unwrap();
    let first = trainer.epoch(&samples).unwrap().mean_loss;
    let mut last = first;
    for _ in 1..100 {
        last = trainer.epoch(&samples).unwrap().mean_loss;
    }
    assert!(last * 10.0 < first, "loss {first} -> {last}");
    let net = trainer.net(&device).unwrap();
    let confusion = evaluate(
        &net,
        &samples,
        Branch::Fused,
        labels.len(),
        labels.void(),
        &device,
    )
    .unwrap();
    let accuracy = confusion.pixel_accuracy().unwrap();
    assert!(accuracy > 0.9, "pixel accuracy {accuracy}");
}
