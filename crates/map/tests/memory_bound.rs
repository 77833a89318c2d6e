//! `SemanticVoxelMap::frame_memory_bound` against what integration really holds.
#![allow(clippy::unwrap_used)]

use pvmap_core::rng::Rng;
use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame, Se3};
use pvmap_map::{MapConfig, ObservationId, SemanticVoxelMap};
use pvmap_semantics::ProbabilityImage;

/// A frame whose every pixel lies at its own random depth (the worst case: about one cell a
/// pixel), with seeded random class distributions.
fn scattered(width: u32, height: u32, classes: usize, seed: u64) -> (RgbdFrame, ProbabilityImage) {
    let mut rng = Rng::new(seed);
    let depth = DepthImage::from_fn(width, height, |_, _| rng.range(0.4, 3.9) as f32);
    let rgb = RgbImage::from_fn(width, height, |x, y| [(x * 7) as u8, (y * 5) as u8, 90]);
    let frame = RgbdFrame::new(0.0, rgb, depth).unwrap();
    let mut values = Vec::with_capacity((width * height) as usize * classes);
    for _ in 0..width * height {
        let row: Vec<f32> = (0..classes).map(|_| rng.range(0.01, 1.0) as f32).collect();
        let total: f32 = row.iter().sum();
        values.extend(row.iter().map(|p| p / total));
    }
    (
        frame,
        ProbabilityImage::new(width, height, classes, values).unwrap(),
    )
}

/// Frames of scattered pixels never make the map hold more than the bound says (buffers and
/// each stored observation), and the bound is within 4x of what they hold (not vacuous).
#[test]
fn the_frame_memory_bound_holds_and_is_tight() {
    let (width, height) = (160, 120);
    let camera = CameraPreset::PrimeSense
        .camera()
        .scaled_to(width, height)
        .unwrap();
    for (classes, stride) in [(40, 1), (151, 1), (38, 2)] {
        let config = MapConfig {
            pixel_stride: stride,
            ..MapConfig::default()
        };
        let bound = SemanticVoxelMap::frame_memory_bound(&config, classes, width, height);
        let mut map = SemanticVoxelMap::new(config, classes).unwrap();
        let (mut buffers, mut observation) = (0, 0);
        for k in 0..3u64 {
            let (frame, probabilities) = scattered(width, height, classes, 17 + k);
            let pose = Se3::from_parts(
                nalgebra::Translation3::new(0.3 * k as f64, 0.0, 0.1),
                nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.2 * k as f64, 0.0),
            );
            let before = map.observation_bytes();
            map.integrate(ObservationId(k), &pose, &frame, &camera, &probabilities)
                .unwrap();
            buffers = buffers.max(map.buffer_bytes() as u64);
            observation = observation.max((map.observation_bytes() - before) as u64);
        }
        assert!(
            buffers <= bound.buffer_bytes && observation <= bound.observation_bytes,
            "{classes} classes, stride {stride}: held {buffers} B of buffers and {observation} B \
             of observation, bound {bound:?}"
        );
        assert!(
            4 * buffers >= bound.buffer_bytes && 4 * observation >= bound.observation_bytes,
            "{classes} classes, stride {stride}: bound {bound:?} far above {buffers} / {observation} B"
        );
    }
}
