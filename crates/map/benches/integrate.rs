//! Criterion bench: integrating one 640×480 synthetic frame with 38-class probabilities at
//! 2 cm voxels, Full and TopK(4).

use criterion::{criterion_group, criterion_main, Criterion};
use pvmap_map::{LabelStorage, MapConfig, SemanticVoxelMap};
use pvmap_semantics::ProbabilityImage;
use pvmap_sim::{look_pose, render_with_sensor, ScenePreset, SynthConfig};

fn bench(c: &mut Criterion) {
    let config = SynthConfig::default();
    let scene = ScenePreset::LivingRoom.build(7);
    let pose = look_pose(nalgebra::Vector3::new(2.5, 2.0, 1.4), 2.6, -0.2);
    let (rendered, frame) = render_with_sensor(&config, &scene, &pose, &pose, 0);
    let classes = 38;
    // Peaked probabilities on the true label (0.7) with the rest spread evenly.
    let mut probs = Vec::with_capacity(rendered.labels.as_slice().len() * classes);
    for &l in rendered.labels.as_slice() {
        probs.extend((0..classes).map(|k| {
            if k == usize::from(l) {
                0.7
            } else {
                0.3 / (classes - 1) as f32
            }
        }));
    }
    let probabilities = match ProbabilityImage::new(frame.width(), frame.height(), classes, probs) {
        Ok(p) => p,
        Err(e) => panic!("{e}"),
    };
    for (name, storage) in [
        ("full", LabelStorage::Full),
        ("topk4", LabelStorage::TopK(4)),
    ] {
        c.bench_function(&format!("integrate_640x480_38classes_2cm_{name}"), |b| {
            b.iter_batched(
                || match SemanticVoxelMap::new(
                    MapConfig {
                        storage,
                        pixel_stride: 1,
                        ..MapConfig::default()
                    },
                    classes,
                ) {
                    Ok(m) => m,
                    Err(e) => panic!("{e}"),
                },
                |mut map| {
                    map.integrate(
                        pvmap_map::ObservationId(0),
                        &pose,
                        &frame,
                        &config.camera,
                        &probabilities,
                    )
                    .map(|s| s.cells)
                },
                criterion::BatchSize::LargeInput,
            )
        });
    }
}

// criterion_group! generates an undocumented function.
#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group!(benches, bench);
}
use group::benches;
criterion_main!(benches);
