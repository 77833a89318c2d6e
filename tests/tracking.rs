//! The SLAM front end end to end: real Redwood frames against their ground truth, a synthetic
//! sequence against its exact poses, bad frames, relocalisation and determinism.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use pvmap::core::{DepthImage, RgbImage, RgbdFrame, Sequence, SequenceOptions, Trajectory};
use pvmap::sim::{generate_trajectory, render_with_sensor, ScenePreset, SynthConfig};
use pvmap::slam::eval::{absolute_trajectory_error, associate};
use pvmap::slam::{LostReason, Slam, SlamConfig, TrackingState};

/// `frames` frames of the bedroom loop with Kinect noise, and their exact poses.
fn synthetic(frames: usize, seed: u64) -> (SynthConfig, Vec<RgbdFrame>, Trajectory) {
    let config = SynthConfig {
        scene: ScenePreset::Bedroom,
        frames,
        seed,
        ..SynthConfig::default()
    };
    let scene = config.scene.build(seed);
    // The first `frames` poses of the 900-frame loop.
    let poses = generate_trajectory(
        config.trajectory,
        &scene.free_space(),
        &scene.interior(),
        900,
        config.frame_rate_hz,
        &config.motion,
        seed,
        &pvmap::sim::interior_raycast(scene.interior()),
    );
    let out: Vec<RgbdFrame> = (0..frames)
        .map(|i| render_with_sensor(&config, &scene, &poses[i.saturating_sub(1)], &poses[i], i).1)
        .collect();
    let gt = Trajectory::new(
        out.iter()
            .zip(&poses)
            .map(|(f, p)| pvmap::core::StampedPose {
                timestamp_s: f.timestamp_s,
                world_from_camera: *p,
            })
            .collect(),
    )
    .unwrap();
    (config, out, gt)
}

/// Redwood frames 0–4 (real PrimeSense data): each consecutive relative pose is within 3.5 mm
/// and 0.1° of `trajectory.log` (a regression bound on what features alone reach today,
/// 1.6–3.0 mm; issue #4 asks for 2 mm, which needs the dense refinement).
#[test]
fn redwood_pairs_match_ground_truth() {
    let root = common::fixture("redwood_5");
    let sequence = Sequence::open(&root, &SequenceOptions::default()).unwrap();
    let gt = sequence.ground_truth().unwrap().clone();
    let mut slam = Slam::new(*sequence.camera(), SlamConfig::default()).unwrap();
    for frame in sequence.frames() {
        let outcome = slam.track(&frame.unwrap()).unwrap();
        assert!(
            !matches!(outcome.state, TrackingState::Lost(_)),
            "{outcome:?}"
        );
    }
    let pairs = associate(&gt, &slam.trajectory(), 0.01);
    assert_eq!(pairs.len(), 5);
    for w in pairs.windows(2) {
        let err = (w[0].0.inverse() * w[1].0).inverse() * (w[0].1.inverse() * w[1].1);
        let (dt, dr) = (
            err.translation.vector.norm(),
            err.rotation.angle().to_degrees(),
        );
        assert!(dt < 0.0035 && dr < 0.1, "{dt} m {dr} deg");
    }
}

/// 150 synthetic frames: every frame tracked, ATE under 1 cm, keyframes made, and a second run
/// gives the identical trajectory.
#[test]
fn synthetic_odometry_is_accurate_and_deterministic() {
    let (config, frames, gt) = synthetic(150, 3);
    let run = || {
        let mut slam = Slam::new(config.camera, SlamConfig::default()).unwrap();
        for f in &frames {
            let o = slam.track(f).unwrap();
            assert!(!matches!(o.state, TrackingState::Lost(_)), "{o:?}");
        }
        slam
    };
    let slam = run();
    let trajectory = slam.trajectory();
    assert_eq!(trajectory.len(), 150);
    let (ate, _) = absolute_trajectory_error(&associate(&gt, &trajectory, 0.01), false).unwrap();
    assert!(ate.rmse < 0.01, "ATE {}", ate.rmse);
    assert!(slam.stats().keyframes >= 3);
    assert_eq!(run().trajectory(), trajectory);
}

/// Blank frames (black, no depth) in the middle are Lost with NoDepth, a black frame with
/// depth is Lost with too few features, a wrong-size frame is an error that changes nothing,
/// and the next good frame relocalises without resetting the map.
#[test]
fn bad_frames_are_lost_then_relocalised() {
    let (config, frames, gt) = synthetic(60, 5);
    let mut slam = Slam::new(config.camera, SlamConfig::default()).unwrap();
    let (w, h) = (config.camera.width, config.camera.height);
    for (i, f) in frames.iter().enumerate() {
        if (30..35).contains(&i) {
            let blank = RgbdFrame::new(
                f.timestamp_s,
                RgbImage::filled(w, h, [0, 0, 0]),
                DepthImage::filled(w, h, if i == 34 { 2.0 } else { f32::NAN }),
            )
            .unwrap();
            let o = slam.track(&blank).unwrap();
            let want = if i == 34 {
                LostReason::TooFewFeatures { found: 0 }
            } else {
                LostReason::NoDepth
            };
            assert_eq!(o.state, TrackingState::Lost(want));
            continue;
        }
        if i == 36 {
            let small = RgbdFrame::new(
                f.timestamp_s,
                RgbImage::filled(320, 240, [0, 0, 0]),
                DepthImage::filled(320, 240, 1.0),
            )
            .unwrap();
            let before = slam.stats();
            assert!(slam.track(&small).is_err());
            assert_eq!(slam.stats(), before);
        }
        let o = slam.track(f).unwrap();
        if i == 35 {
            assert!(
                matches!(o.state, TrackingState::Relocalised { .. }),
                "{:?}",
                o.state
            );
        }
    }
    let stats = slam.stats();
    assert_eq!(stats.lost, 5);
    assert_eq!(stats.relocalisations, 1);
    let trajectory = slam.trajectory();
    assert_eq!(trajectory.len(), 55);
    let (ate, _) = absolute_trajectory_error(&associate(&gt, &trajectory, 0.01), false).unwrap();
    assert!(ate.rmse < 0.01, "ATE {}", ate.rmse);
}
