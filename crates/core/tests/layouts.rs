//! Each layout pvmap reads, opened from real fixtures and checked against what the data says.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../../../tests/common/data.rs"]
mod common;

use nalgebra::Point2;
use pvmap_core::{
    back_project, BackProjectOptions, CameraPreset, CameraSource, Se3, Sequence, SequenceLayout,
    SequenceOptions,
};

/// Median |depth difference| (m) when frame `b`'s points, moved by `a_from_b`, are projected
/// into frame `a` and compared with `a`'s measured depth; and the fraction that landed.
fn reprojection_error(seq: &Sequence, a: usize, b: usize, a_from_b: &Se3) -> (f64, f64) {
    let (fa, fb) = (seq.load_frame(a).unwrap(), seq.load_frame(b).unwrap());
    let cam = seq.camera();
    let cloud = back_project(&fb.depth_m, None, cam, &BackProjectOptions::default()).unwrap();
    let mut errors = Vec::new();
    for p in &cloud.positions {
        let q = a_from_b * p.cast::<f64>();
        let Some(px) = cam.project(&q) else { continue };
        if !cam.contains(&px) {
            continue;
        }
        let (u, v) = (px.x.round() as u32, px.y.round() as u32);
        let Some(&d) = fa.depth_m.get(u, v) else {
            continue;
        };
        if d > 0.0 {
            errors.push((f64::from(d) - q.z).abs());
        }
    }
    let landed = errors.len() as f64 / cloud.len() as f64;
    errors.sort_by(f64::total_cmp);
    (errors[errors.len() / 2], landed)
}

/// TUM fixture: two frames paired across a 4 ms offset, freiburg2 preset from the name.
#[test]
fn tum_desk_pair() {
    let seq = Sequence::open(
        common::fixture("rgbd_dataset_freiburg2_desk_pair"),
        &SequenceOptions::default(),
    )
    .unwrap();
    assert_eq!(seq.layout(), SequenceLayout::Tum);
    assert_eq!(seq.len(), 2);
    assert_eq!(
        seq.camera_source(),
        &CameraSource::PresetFromName(CameraPreset::Freiburg2)
    );
    assert_eq!(*seq.camera(), CameraPreset::Freiburg2.camera());
    assert_eq!(seq.depth_factor(), 5000.0);
    assert_eq!(seq.entries()[1].depth_timestamp_s, Some(1000.037));
    assert!((seq.frame_rate_hz().unwrap() - 30.0).abs() < 0.01);
    assert!(seq.ground_truth().is_none());
    let frame = seq.load_frame(0).unwrap();
    // Depth is raw / 5000: a Kinect desk scene lies between 0.4 and 8 m.
    let valid = frame.depth_m.valid_fraction();
    assert!(valid > 0.5 && valid < 0.95, "{valid}");
    let max = frame
        .depth_m
        .as_slice()
        .iter()
        .copied()
        .fold(0.0f32, f32::max);
    assert!(max > 1.0 && max < 10.0, "{max}");
    // With a 1 ms limit the 4 ms offset pairs nothing: the sequence is empty.
    let strict = SequenceOptions {
        max_time_difference_s: 0.001,
        ..Default::default()
    };
    let e =
        Sequence::open(common::fixture("rgbd_dataset_freiburg2_desk_pair"), &strict).unwrap_err();
    assert!(e.to_string().contains("no colour–depth pair"), "{e}");
}

/// Redwood: five frames, mm depth, .log ground truth; the ground-truth motion between frames 0
/// and 4 reprojects frame 4 onto frame 0 far better than no motion does.
#[test]
fn redwood_ground_truth_is_consistent_with_depth() {
    let seq = Sequence::open(common::fixture("redwood_5"), &SequenceOptions::default()).unwrap();
    assert_eq!(seq.layout(), SequenceLayout::Redwood);
    assert_eq!(seq.len(), 5);
    assert_eq!(seq.depth_factor(), 1000.0);
    assert_eq!(*seq.camera(), CameraPreset::PrimeSense.camera());
    let gt = seq.ground_truth().unwrap();
    assert_eq!(gt.len(), 5);
    // First matrix of trajectory.log, row 0 column 3.
    assert_eq!(
        gt.poses()[0].world_from_camera.translation.vector.x,
        -0.31057997014702826
    );
    let w0 = seq.ground_truth_pose(0, 0.1).unwrap();
    let w4 = seq.ground_truth_pose(4, 0.1).unwrap();
    let (with_gt, landed) = reprojection_error(&seq, 0, 4, &(w0.inverse() * w4));
    let (without, _) = reprojection_error(&seq, 0, 4, &Se3::identity());
    assert!(landed > 0.8, "{landed}");
    assert!(
        with_gt < 0.01,
        "median depth error with ground truth {with_gt} m"
    );
    assert!(with_gt < 0.5 * without, "{with_gt} vs {without}");
}

/// ICL-NUIM: negative fy from camera.toml; the published poses reproject frame 2 onto frame 1
/// (measured: median 3.3 cm over a ~50° baseline), and flipping fy's sign breaks that (42 cm).
#[test]
fn icl_nuim_negative_fy_and_poses_agree() {
    use pvmap_core::{CameraChoice, PinholeCamera};
    let seq = Sequence::open(
        common::fixture("icl_nuim_livingroom_2"),
        &SequenceOptions::default(),
    )
    .unwrap();
    assert_eq!(seq.camera().fy, -480.0);
    assert_eq!(seq.depth_factor(), 5000.0);
    assert!(matches!(seq.camera_source(), CameraSource::CameraFile(_)));
    let w1 = seq.ground_truth_pose(0, 0.1).unwrap();
    let w2 = seq.ground_truth_pose(1, 0.1).unwrap();
    let (with_gt, landed) = reprojection_error(&seq, 0, 1, &(w1.inverse() * w2));
    let (without, _) = reprojection_error(&seq, 0, 1, &Se3::identity());
    assert!(landed > 0.2, "{landed}");
    assert!(
        with_gt < 0.05,
        "median depth error with ground truth {with_gt} m"
    );
    assert!(with_gt < 0.1 * without, "{with_gt} vs {without}");
    let flipped = SequenceOptions {
        camera: CameraChoice::Camera(
            PinholeCamera::new(481.2, 480.0, 319.5, 239.5, 640, 480).unwrap(),
        ),
        ..Default::default()
    };
    let seq_flipped = Sequence::open(common::fixture("icl_nuim_livingroom_2"), &flipped).unwrap();
    let (with_flipped, _) = reprojection_error(&seq_flipped, 0, 1, &(w1.inverse() * w2));
    assert!(
        with_gt < 0.25 * with_flipped,
        "{with_gt} vs {with_flipped} with +fy"
    );
}

/// 3DMatch: the scene folder resolves to its one seq-NN, intrinsics from camera-intrinsics.txt,
/// poses per frame; the quarter-size frames agree with the full-size Redwood frames they came from.
#[test]
fn threedmatch_layout() {
    let seq = Sequence::open(
        common::fixture("threedmatch_mini"),
        &SequenceOptions::default(),
    )
    .unwrap();
    assert_eq!(seq.layout(), SequenceLayout::ThreeDMatch);
    assert_eq!(seq.len(), 3);
    assert!(seq.root().ends_with("seq-01"));
    assert_eq!((seq.camera().width, seq.camera().height), (160, 120));
    assert_eq!(seq.camera().fx, 131.25);
    assert!(matches!(seq.camera_source(), CameraSource::LayoutFile(_)));
    let redwood =
        Sequence::open(common::fixture("redwood_5"), &SequenceOptions::default()).unwrap();
    let scaled = redwood.camera().scaled_to(160, 120).unwrap();
    assert!((scaled.cx - seq.camera().cx).abs() < 1e-12);
    for i in 0..3 {
        let a = seq.ground_truth_pose(i, 0.1).unwrap();
        let b = redwood.ground_truth_pose(i, 0.1).unwrap();
        assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-12);
    }
    // Pixel (u, v) of the small depth is pixel (4u + 1, 4v + 1) of the full one.
    let small = seq.load_frame(1).unwrap();
    let full = redwood.load_frame(1).unwrap();
    assert_eq!(small.depth_m.get(10, 20), full.depth_m.get(41, 81));
    // And it back-projects to the same 3D point within the 0.5-pixel sampling offset.
    let d = f64::from(*small.depth_m.get(10, 20).unwrap());
    let p_small = seq.camera().back_project(&Point2::new(10.0, 20.0), d);
    let p_full = redwood.camera().back_project(&Point2::new(41.0, 81.0), d);
    assert!((p_small - p_full).norm() < 0.5 / 525.0 * d * 4.0 + 1e-9);
}

/// Every layout's frame iterator yields all frames, in time order, with matching sizes.
#[test]
fn frames_iterate_lazily_in_order() {
    for name in [
        "rgbd_dataset_freiburg2_desk_pair",
        "redwood_5",
        "icl_nuim_livingroom_2",
        "threedmatch_mini",
    ] {
        let seq = Sequence::open(common::fixture(name), &SequenceOptions::default()).unwrap();
        let frames: Vec<_> = seq.frames().map(|f| f.unwrap()).collect();
        assert_eq!(frames.len(), seq.len(), "{name}");
        assert!(
            frames
                .windows(2)
                .all(|w| w[1].timestamp_s > w[0].timestamp_s),
            "{name}"
        );
        assert!(frames
            .iter()
            .all(|f| (f.width(), f.height()) == (seq.camera().width, seq.camera().height)));
    }
}

/// Intrinsics can be chosen explicitly, overriding camera.toml; presets scale to the image size.
#[test]
fn explicit_camera_choice() {
    use pvmap_core::CameraChoice;
    let options = SequenceOptions {
        camera: CameraChoice::Preset(CameraPreset::Freiburg1),
        ..Default::default()
    };
    let seq = Sequence::open(common::fixture("icl_nuim_livingroom_2"), &options).unwrap();
    assert_eq!(*seq.camera(), CameraPreset::Freiburg1.camera());
    let seq = Sequence::open(common::fixture("threedmatch_mini"), &options).unwrap();
    assert_eq!(
        *seq.camera(),
        CameraPreset::Freiburg1
            .camera()
            .scaled_to(160, 120)
            .unwrap()
    );
}

/// The real TUM fr3/long_office_household first frame (from `../shared/data`, skipped when
/// absent), laid out as a one-frame TUM sequence: fr3 preset from the name, depth at factor
/// 5000 within the Kinect's range, and a back-projected cloud of every valid pixel.
#[test]
fn tum_single_real_frame() {
    let Some(frames) = common::shared_data("rgbd/single_frames") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let root = dir
        .path()
        .join("rgbd_dataset_freiburg3_long_office_household");
    std::fs::create_dir_all(root.join("rgb")).unwrap();
    std::fs::create_dir_all(root.join("depth")).unwrap();
    std::fs::copy(frames.join("TUM_color.png"), root.join("rgb/1.000000.png")).unwrap();
    std::fs::copy(
        frames.join("TUM_depth.png"),
        root.join("depth/1.010000.png"),
    )
    .unwrap();
    std::fs::write(root.join("rgb.txt"), "1.000000 rgb/1.000000.png\n").unwrap();
    std::fs::write(root.join("depth.txt"), "1.010000 depth/1.010000.png\n").unwrap();
    let seq = Sequence::open(&root, &SequenceOptions::default()).unwrap();
    assert_eq!(*seq.camera(), CameraPreset::Freiburg3.camera());
    assert_eq!(seq.frame_rate_hz(), None);
    let frame = seq.load_frame(0).unwrap();
    let depth = frame.depth_m.as_slice();
    let valid: Vec<f32> = depth.iter().copied().filter(|&d| d > 0.0).collect();
    assert!(valid.len() as f64 > 0.5 * depth.len() as f64);
    let (min, max) = valid
        .iter()
        .fold((f32::MAX, 0.0f32), |(a, b), &d| (a.min(d), b.max(d)));
    assert!(min > 0.3 && max < 10.0, "{min} {max}");
    let cloud = back_project(
        &frame.depth_m,
        Some(&frame.rgb),
        seq.camera(),
        &BackProjectOptions::default(),
    )
    .unwrap();
    assert_eq!(cloud.len(), valid.len());
}
