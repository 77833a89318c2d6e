//! Criterion bench of the renderer and sensor model: one 640×480 frame of the living room.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use pvmap_core::CameraPreset;
use pvmap_sim::{look_pose, render, ScenePreset, SensorModel};

fn bench(c: &mut Criterion) {
    let scene = ScenePreset::LivingRoom.build(7);
    let camera = CameraPreset::PrimeSense.camera();
    let pose = look_pose(Vector3::new(2.5, 2.0, 1.4), 2.6, -0.2);
    c.bench_function("render_living_room_640x480", |b| {
        b.iter(|| render(&scene, &camera, &pose))
    });
    let frame = render(&scene, &camera, &pose);
    let kinect = SensorModel::kinect();
    c.bench_function("kinect_model_640x480", |b| {
        b.iter(|| kinect.apply(&frame, 7, 1))
    });
}

// criterion_group! generates an undocumented function.
#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group!(benches, bench);
}
use group::benches;
criterion_main!(benches);
