//! Criterion bench of the shipped small Pixel-Voxel network segmenting a 320×240 synthetic
//! frame (at its model card's 128×160 input): on the CPU inference engine
//! (`pvmap_pvnet::infer`, the default on the CPU) and on burn's forward, the ratio of the two
//! being what the engine buys.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use pvmap::core::{PinholeCamera, RgbdFrame};
use pvmap::semantics::Segmenter;
use pvmap::sim::{look_pose, render, ScenePreset};

fn segment(c: &mut Criterion) {
    let scene = ScenePreset::LivingRoom.build(7);
    let camera = match PinholeCamera::new(262.5, 262.5, 159.5, 119.5, 320, 240) {
        Ok(camera) => camera,
        Err(e) => panic!("{e}"),
    };
    let pose = look_pose(Vector3::new(2.5, 2.0, 1.4), 2.6, -0.2);
    let r = render(&scene, &camera, &pose);
    let frame = match RgbdFrame::new(0.0, r.rgb(), r.depth_m.clone()) {
        Ok(frame) => frame,
        Err(e) => panic!("{e}"),
    };
    let shipped = || match pvmap::models::shipped_pvnet() {
        Ok(s) => s,
        Err(e) => panic!("the shipped model: {e}"),
    };
    let mut engine = shipped();
    assert!(
        engine.uses_engine(),
        "the shipped model should run on the CPU engine"
    );
    c.bench_function("pvnet_small_segment_320x240_engine", |b| {
        b.iter(|| engine.segment(&frame, &camera).map(|p| p.classes()))
    });
    let mut burn = match shipped().with_engine(false) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    c.bench_function("pvnet_small_segment_320x240_burn", |b| {
        b.iter(|| burn.segment(&frame, &camera).map(|p| p.classes()))
    });
}

// criterion_group! generates an undocumented function.
#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group! {
        name = benches;
        config = Criterion::default().sample_size(20);
        targets = segment
    }
}
use group::benches;
criterion_main!(benches);
