//! File formats on real data: reading known values, and write → read round trips that
//! compare exactly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use pvmap::core::io::images::{read_depth_raw, read_rgb, write_depth_png, write_labels_png};
use pvmap::core::io::sequence::MILLIMETRE_DEPTH_FACTOR;
use pvmap::core::trajectory::{read_log, write_log};
use pvmap::core::{
    back_project, read_ply, write_ply, BackProjectOptions, LabelImage, PlyEncoding, PointProperty,
    ScalarKind, Sequence, SequenceOptions, Trajectory, TumWriter,
};

/// The fr1/xyz ground truth has 3000 poses; first and last lines read as printed in the file.
#[test]
fn fr1_xyz_ground_truth_reads() {
    let gt = Trajectory::read_tum(common::fixture("tum_fr1_xyz_groundtruth.txt")).unwrap();
    assert_eq!(gt.len(), 3000);
    let first = gt.poses()[0];
    assert_eq!(first.timestamp_s, 1305031098.6659);
    assert_eq!(first.world_from_camera.translation.vector.x, 1.3563);
    // The file's quaternion (0.6132 0.5962 -0.3311 -0.3986) has norm 0.99995: normalised.
    let q = first.world_from_camera.rotation.quaternion();
    assert!((q.norm() - 1.0).abs() < 1e-15);
    let n = (0.6132f64.powi(2) + 0.5962f64.powi(2) + 0.3311f64.powi(2) + 0.3986f64.powi(2)).sqrt();
    assert!((q.i - 0.6132 / n).abs() < 1e-15 && (q.w + 0.3986 / n).abs() < 1e-15);
    // ~30 s at 100 Hz.
    assert!((gt.duration_s() - 30.0).abs() < 1.0, "{}", gt.duration_s());
}

/// TUM trajectory write → read is bit-exact on 3000 real poses.
#[test]
fn tum_trajectory_round_trip_exact() {
    let gt = Trajectory::read_tum(common::fixture("tum_fr1_xyz_groundtruth.txt")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.txt");
    gt.write_tum(&path).unwrap();
    let back = Trajectory::read_tum(&path).unwrap();
    assert_eq!(back, gt);
}

/// Interpolating the 100 Hz ground truth at a stamp between two poses lies between them.
#[test]
fn ground_truth_interpolation_on_real_data() {
    let gt = Trajectory::read_tum(common::fixture("tum_fr1_xyz_groundtruth.txt")).unwrap();
    let (a, b) = (gt.poses()[100], gt.poses()[101]);
    let mid = gt
        .interpolate((a.timestamp_s + b.timestamp_s) / 2.0, 0.05)
        .unwrap();
    let ta = a.world_from_camera.translation.vector;
    let tb = b.world_from_camera.translation.vector;
    // f64 resolves epoch seconds (~1.3e9) to 2.4e-7 s: at < 1 m/s that is < 1e-6 m.
    assert!((mid.translation.vector - (ta + tb) / 2.0).norm() < 1e-6);
    let angle_ab = a
        .world_from_camera
        .rotation
        .angle_to(&b.world_from_camera.rotation);
    let angle_am = a.world_from_camera.rotation.angle_to(&mid.rotation);
    assert!((angle_am - angle_ab / 2.0).abs() < 1e-6);
}

/// Redwood .log write → read recovers every matrix to 1e-12 (matrix ↔ quaternion rounding).
#[test]
fn redwood_log_round_trip() {
    let entries = read_log(common::fixture("redwood_5/trajectory.log")).unwrap();
    assert_eq!(entries.len(), 5);
    assert_eq!(entries[4].metadata, [4, 4, 5]);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.log");
    write_log(&path, &entries).unwrap();
    let back = read_log(&path).unwrap();
    for (a, b) in entries.iter().zip(&back) {
        assert_eq!(a.metadata, b.metadata);
        let diff = (a.world_from_camera.to_homogeneous() - b.world_from_camera.to_homogeneous())
            .abs()
            .max();
        assert!(diff < 1e-12, "{diff}");
    }
}

/// A real back-projected, labelled cloud survives PLY write → read exactly, binary and ASCII.
#[test]
fn ply_round_trip_on_a_real_cloud() {
    let seq = Sequence::open(common::fixture("redwood_5"), &SequenceOptions::default()).unwrap();
    let frame = seq.load_frame(0).unwrap();
    let mut cloud = back_project(
        &frame.depth_m,
        Some(&frame.rgb),
        seq.camera(),
        &BackProjectOptions::default(),
    )
    .unwrap();
    let n = cloud.len();
    assert!(n > 200_000);
    cloud.properties.push(PointProperty {
        name: "label".into(),
        kind: ScalarKind::U16,
        values: (0..n).map(|i| (i % 38) as f64).collect(),
    });
    cloud.properties.push(PointProperty {
        name: "confidence".into(),
        kind: ScalarKind::F32,
        values: (0..n)
            .map(|i| f64::from((i % 1000) as f32 / 999.0))
            .collect(),
    });
    let dir = tempfile::tempdir().unwrap();
    for encoding in [PlyEncoding::BinaryLittleEndian, PlyEncoding::Ascii] {
        let path = dir.path().join("cloud.ply");
        write_ply(&path, &cloud, encoding).unwrap();
        assert_eq!(read_ply(&path).unwrap(), cloud, "{encoding:?}");
    }
}

/// Depth and label PNG write → read is exact on real 16-bit depth.
#[test]
fn depth_and_label_png_round_trip_exact() {
    let depth_path = common::fixture("redwood_5/depth/00000.png");
    let raw = read_depth_raw(&depth_path).unwrap();
    let depth_m = pvmap::core::DepthImage::from_raw_u16(
        raw.width(),
        raw.height(),
        raw.as_slice(),
        MILLIMETRE_DEPTH_FACTOR,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d.png");
    write_depth_png(&out, &depth_m, MILLIMETRE_DEPTH_FACTOR).unwrap();
    assert_eq!(read_depth_raw(&out).unwrap(), raw);
    let labels = LabelImage::from_vec(
        raw.width(),
        raw.height(),
        raw.as_slice().iter().map(|v| v % 40).collect(),
    )
    .unwrap();
    let out = dir.path().join("l.png");
    write_labels_png(&out, &labels).unwrap();
    assert_eq!(pvmap::core::io::images::read_labels(&out).unwrap(), labels);
}

/// A sequence written by `TumWriter` reads back frame for frame, pixel for pixel, with its
/// camera and ground truth.
#[test]
fn tum_sequence_write_read_round_trip() {
    let source = Sequence::open(common::fixture("redwood_5"), &SequenceOptions::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("rgbd_dataset_written");
    let mut writer = TumWriter::create(&root, *source.camera(), 5000.0).unwrap();
    // Redwood depth is in mm; at factor 5000 every mm value is exactly representable.
    let frames: Vec<_> = source.frames().map(|f| f.unwrap()).collect();
    for f in &frames {
        writer.push(f).unwrap();
    }
    writer.finish(source.ground_truth()).unwrap();
    let back = Sequence::open(&root, &SequenceOptions::default()).unwrap();
    assert_eq!(back.len(), frames.len());
    assert_eq!(back.camera(), source.camera());
    assert_eq!(back.depth_factor(), 5000.0);
    assert_eq!(back.ground_truth(), source.ground_truth());
    for (i, f) in frames.iter().enumerate() {
        let g = back.load_frame(i).unwrap();
        assert_eq!(g.rgb, f.rgb);
        assert_eq!(g.timestamp_s, f.timestamp_s);
        assert_eq!(g.depth_m.to_raw_u16(1000.0), f.depth_m.to_raw_u16(1000.0));
    }
    // The colour written is the decoded JPEG, unchanged.
    assert_eq!(
        read_rgb(back.entries()[0].rgb.path()).unwrap(),
        frames[0].rgb
    );
}
