//! Training resumed from a checkpoint (weights + optimiser state + trainer state) continues
//! exactly as the uninterrupted run.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use burn::tensor::Device;
use nalgebra::Vector3;
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_pvnet::data::{prepare, Prepared};
use pvmap_pvnet::train::{Stage, TrainConfig, Trainer, OPTIMIZER_FILE};
use pvmap_pvnet::weights::{self, ModelCard};
use pvmap_pvnet::PvNetConfig;
use pvmap_semantics::LabelSet;
use pvmap_sim::{look_pose, render, ScenePreset};

fn samples(config: &PvNetConfig, labels: &LabelSet) -> Vec<Prepared> {
    let scene = ScenePreset::Bedroom.build(3);
    let camera = PinholeCamera::new(80.0, 80.0, 47.5, 31.5, 96, 64).unwrap();
    let centre = scene.free_space().centre().cast::<f64>();
    (0..6)
        .map(|k| {
            let yaw = k as f64 * 1.1;
            let pose = look_pose(centre + Vector3::new(0.1, 0.0, 0.0), yaw, -0.25);
            let r = render(&scene, &camera, &pose);
            let frame = RgbdFrame::new(k as f64, r.rgb(), r.depth_m.clone()).unwrap();
            prepare(&frame, &camera, Some(&r.labels), labels.void(), config).unwrap()
        })
        .collect()
}

#[test]
fn resumed_training_matches_the_uninterrupted_run() {
    // Expect: epochs 3–4 after a save/load at epoch 2 give the uninterrupted run's losses (to
    // 1e-5 relative); a restart from the same weights without the optimiser state does not.
    let labels = LabelSet::sun_rgbd_37();
    let mut config = PvNetConfig::small(labels.len());
    config.input_size = [64, 96];
    let data = samples(&config, &labels);
    let class_weights = vec![1.0f32; labels.len()];
    let device = Device::flex();
    device.seed(2);
    let net = config.init(&device).unwrap();
    let mut train = TrainConfig::paper(Stage::Pixel, 4);
    train.batch_size = 2;
    train.learning_rate = 0.01;
    train.seed = 9;

    let mut straight = Trainer::new(
        net.clone(),
        train.clone(),
        &class_weights,
        device.clone().autodiff(),
    )
    .unwrap();
    let straight_losses: Vec<f64> = (0..4)
        .map(|_| straight.epoch(&data).unwrap().mean_loss)
        .collect();

    let mut first = Trainer::new(
        net.clone(),
        train.clone(),
        &class_weights,
        device.clone().autodiff(),
    )
    .unwrap();
    for _ in 0..2 {
        first.epoch(&data).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let card = ModelCard::describe(&config, "small", "test");
    let path = dir.path().join("checkpoint.bpk");
    weights::save(&first.net(&device).unwrap(), &card, &path).unwrap();
    first.save_state(dir.path()).unwrap();
    drop(first);

    let (loaded, _, _) = weights::load(&path, &device).unwrap();
    let mut resumed = Trainer::resume(
        loaded.clone(),
        train.clone(),
        &class_weights,
        device.clone().autodiff(),
        dir.path(),
    )
    .unwrap();
    assert_eq!(resumed.epochs_done(), 2);
    for (epoch, &expected) in straight_losses.iter().enumerate().skip(2) {
        let loss = resumed.epoch(&data).unwrap().mean_loss;
        assert!(
            ((loss - expected) / expected).abs() < 1e-5,
            "epoch {}: resumed {loss} vs uninterrupted {expected}",
            epoch + 1
        );
    }

    // Without the optimiser and trainer state (fresh momentum, schedule and order) the third
    // epoch differs: the comparison above is not vacuous.
    let mut restarted = Trainer::new(
        loaded,
        train.clone(),
        &class_weights,
        device.clone().autodiff(),
    )
    .unwrap();
    let loss = restarted.epoch(&data).unwrap().mean_loss;
    assert!(
        ((loss - straight_losses[2]) / straight_losses[2]).abs() > 1e-4,
        "restart {loss} vs {}",
        straight_losses[2]
    );

    // A corrupt optimiser state or a state of another stage is an error naming the file.
    std::fs::write(dir.path().join(OPTIMIZER_FILE), b"not a record").unwrap();
    let (loaded, _, _) = weights::load(&path, &device).unwrap();
    let err = Trainer::resume(
        loaded.clone(),
        train.clone(),
        &class_weights,
        device.clone().autodiff(),
        dir.path(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains(OPTIMIZER_FILE), "{err}");
    let err = Trainer::resume(
        loaded,
        TrainConfig::paper(Stage::Voxel, 4),
        &class_weights,
        device.autodiff(),
        dir.path(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("trainer.toml") && err.contains("stage pixel"),
        "{err}"
    );
}
