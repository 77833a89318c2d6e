//! ATE and RPE on the published fr1/xyz estimates agree with `evo`, the evaluator users trust.
//!
//! Reference values from evo 1.38.1 (bench/requirements.txt), on the same files:
//! `evo_ape tum groundtruth.txt estimate_rgbdslam.txt -a` → RMSE 0.013470 m (785 poses);
//! `evo_rpe tum … --delta 1 --delta_unit f -a` → RMSE 0.005764 m;
//! `evo_ape tum groundtruth.txt estimate_orbslam_keyframes_mono.txt -as` → RMSE 0.009755 m.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use pvmap::core::Trajectory;
use pvmap::slam::eval::{absolute_trajectory_error, associate, relative_pose_error};

fn load(name: &str) -> Trajectory {
    Trajectory::read_tum(common::fixture(name)).unwrap()
}

/// RGB-D SLAM on fr1/xyz: ATE and RPE match evo to 1e-5 m.
#[test]
fn rgbdslam_matches_evo() {
    let gt = load("tum_fr1_xyz_groundtruth.txt");
    let est = load("tum_fr1_xyz_estimate_rgbdslam.txt");
    let pairs = associate(&gt, &est, 0.01);
    assert_eq!(pairs.len(), 785);
    let (ate, align) = absolute_trajectory_error(&pairs, false).unwrap();
    assert!((ate.rmse - 0.013470).abs() < 1e-5, "ATE {}", ate.rmse);
    assert_eq!(align.scale, 1.0);
    let rpe = relative_pose_error(&pairs, 1).unwrap();
    assert!((rpe.rmse - 0.005764).abs() < 1e-5, "RPE {}", rpe.rmse);
}

/// Monocular ORB-SLAM keyframes need a scale: the similarity alignment matches evo `-as`.
#[test]
fn monocular_needs_scale_alignment() {
    let gt = load("tum_fr1_xyz_groundtruth.txt");
    let est = load("tum_fr1_xyz_estimate_orbslam_mono.txt");
    let pairs = associate(&gt, &est, 0.01);
    let (with_scale, align) = absolute_trajectory_error(&pairs, true).unwrap();
    assert!(
        (with_scale.rmse - 0.009755).abs() < 1e-5,
        "ATE {}",
        with_scale.rmse
    );
    assert!(align.scale != 1.0);
    let (rigid, _) = absolute_trajectory_error(&pairs, false).unwrap();
    assert!(rigid.rmse > with_scale.rmse);
}
