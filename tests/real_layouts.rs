//! The folders people record, read as they are: 7-Scenes flat with JPEG colour (the real
//! `../shared/data` frames), ScanNet's export (a fixture written here from a synthetic room),
//! lens distortion (against OpenCV), and the refusals of what is not data.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::Path;

use nalgebra::{Isometry3, Vector3};
use pvmap::core::io::images::{read_rgb, write_depth_png};
use pvmap::core::{
    BrownConrady, CameraPreset, DepthImage, PinholeCamera, RgbImage, Sequence, SequenceLayout,
    SequenceOptions,
};
use pvmap::sim::{look_pose, render, ScenePreset};

/// Fraction of the strong depth edges (a jump of more than 8 % between neighbours) with a
/// strong colour edge (grey difference over 24) within one pixel: how well colour and depth
/// are registered.
fn edge_agreement(rgb: &RgbImage, depth_m: &DepthImage) -> f64 {
    let (w, h) = rgb.dimensions();
    let grey = |x: u32, y: u32| {
        let p = rgb.get(x, y).unwrap();
        (u32::from(p[0]) + u32::from(p[1]) + u32::from(p[2])) as f64 / 3.0
    };
    let d = |x: u32, y: u32| f64::from(*depth_m.get(x, y).unwrap());
    let colour_edge = |x: u32, y: u32| {
        (grey(x + 1, y) - grey(x - 1, y)).abs() > 24.0
            || (grey(x, y + 1) - grey(x, y - 1)).abs() > 24.0
    };
    let (mut edges, mut agreed) = (0usize, 0usize);
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            let (a, b) = (d(x, y), d(x + 1, y));
            if !(a > 0.0 && b > 0.0 && (a - b).abs() > 0.08 * a.min(b)) {
                continue;
            }
            edges += 1;
            let near = (-1i32..=1).any(|dy| {
                (-1i32..=2).any(|dx| colour_edge((x as i32 + dx) as u32, (y as i32 + dy) as u32))
            });
            agreed += usize::from(near);
        }
    }
    agreed as f64 / edges.max(1) as f64
}

/// 7-Scenes as it is passed around: one flat folder of `frame-NNNNNN.color.jpg`, depth and
/// pose files. All 300 frames open with their ground truth (rotations a little off a rotation,
/// projected and reported), and colour comes out registered to depth: depth edges meet colour
/// edges more often than in the raw JPEG.
#[test]
fn seven_scenes_flat_jpeg_folder_reads_as_it_is() {
    let Some(root) = common::shared_data("rgbd/7scenes_redkitchen_300") else {
        return;
    };
    let seq = Sequence::open(&root, &SequenceOptions::default()).unwrap();
    assert_eq!(seq.layout(), SequenceLayout::ThreeDMatch);
    assert_eq!(seq.len(), 300);
    assert_eq!(seq.camera().fx, 585.0);
    let gt = seq.ground_truth().unwrap();
    assert_eq!(gt.len(), 300);
    // The figure: |RᵀR − I| = 1.12e-4 on one of these files.
    let deviation = seq.ground_truth_rotation_deviation().unwrap();
    assert!(deviation > 5e-5 && deviation < 1e-3, "{deviation}");
    assert!(seq.color_to_depth().is_some());
    let mut registered = 0.0;
    let mut raw = 0.0;
    for i in [0, 100, 200] {
        let frame = seq.load_frame(i).unwrap();
        assert_eq!(frame.rgb.dimensions(), (640, 480));
        registered += edge_agreement(&frame.rgb, &frame.depth_m);
        raw += edge_agreement(
            &read_rgb(seq.entries()[i].rgb.path()).unwrap(),
            &frame.depth_m,
        );
    }
    assert!(
        registered > raw + 0.03,
        "registered {registered:.3} vs raw {raw:.3} (sums over three frames)"
    );
}

/// A flat 3DMatch / 7-Scenes folder with JPEG colour, small enough to write here: frames are
/// found, ordered and paired without `seq-NN/`.
#[test]
fn flat_threedmatch_folder_with_jpeg_colour() {
    let dir = tempfile::tempdir().unwrap();
    let src = common::fixture("threedmatch_mini");
    std::fs::copy(
        src.join("camera-intrinsics.txt"),
        dir.path().join("camera-intrinsics.txt"),
    )
    .unwrap();
    for i in 0..3 {
        let stem = format!("frame-{i:06}");
        let rgb = image::open(src.join("seq-01").join(format!("{stem}.color.png"))).unwrap();
        rgb.to_rgb8()
            .save(dir.path().join(format!("{stem}.color.jpg")))
            .unwrap();
        for suffix in ["depth.png", "pose.txt"] {
            std::fs::copy(
                src.join("seq-01").join(format!("{stem}.{suffix}")),
                dir.path().join(format!("{stem}.{suffix}")),
            )
            .unwrap();
        }
    }
    let seq = Sequence::open(dir.path(), &SequenceOptions::default()).unwrap();
    assert_eq!(seq.layout(), SequenceLayout::ThreeDMatch);
    assert_eq!(seq.len(), 3);
    assert_eq!(seq.root(), dir.path());
    assert!(seq.entries()[2]
        .rgb
        .path()
        .ends_with("frame-000002.color.jpg"));
    assert_eq!(seq.ground_truth().unwrap().len(), 3);
    // Not 7-Scenes' intrinsics: colour is taken as registered.
    assert!(seq.color_to_depth().is_none());
    assert_eq!(seq.load_frame(2).unwrap().rgb.dimensions(), (160, 120));
}

/// A 3DMatch pose whose rotation block is 5 % off a rotation is refused, naming the file.
#[test]
fn grossly_wrong_rotation_is_refused_naming_the_file() {
    let (_dir, root) = common::scratch_copy("threedmatch_mini");
    let pose = root.join("seq-01/frame-000001.pose.txt");
    let text = std::fs::read_to_string(&pose).unwrap();
    let mut rows: Vec<Vec<f64>> = text
        .lines()
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect();
    rows[0][0] += 0.05;
    let out: String = rows
        .iter()
        .map(|r| {
            r.iter()
                .map(|v| format!("{v:e}"))
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect();
    std::fs::write(&pose, out).unwrap();
    let e = Sequence::open(&root, &SequenceOptions::default()).unwrap_err();
    let message = e.to_string();
    assert!(message.contains("frame-000001.pose.txt"), "{message}");
    assert!(message.contains("not a rotation"), "{message}");
}

/// ScanNet's own intrinsics (scene0000_00): colour 1296×968, depth 640×480.
const SCANNET_COLOR: [f64; 4] = [1170.187988, 1170.187988, 647.75, 483.75];
const SCANNET_DEPTH: [f64; 4] = [577.590698, 578.729797, 318.905426, 242.683609];

fn intrinsic_file(path: &Path, k: [f64; 4]) {
    let [fx, fy, cx, cy] = k;
    std::fs::write(
        path,
        format!("{fx} 0 {cx} 0\n0 {fy} {cy} 0\n0 0 1 0\n0 0 0 1\n"),
    )
    .unwrap();
}

/// Writes a three-frame ScanNet export of the synthetic living room: colour rendered by the
/// colour camera, depth by the depth camera, from the same pose; frame 1 has no pose (-inf).
fn write_scannet(root: &Path) -> (Vec<Isometry3<f64>>, PinholeCamera) {
    let scene = ScenePreset::LivingRoom.build(7);
    let [fx, fy, cx, cy] = SCANNET_COLOR;
    let color_camera = PinholeCamera::new(fx, fy, cx, cy, 1296, 968).unwrap();
    let [fx, fy, cx, cy] = SCANNET_DEPTH;
    let depth_camera = PinholeCamera::new(fx, fy, cx, cy, 640, 480).unwrap();
    for sub in ["color", "depth", "pose", "intrinsic"] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
    }
    intrinsic_file(&root.join("intrinsic/intrinsic_color.txt"), SCANNET_COLOR);
    intrinsic_file(&root.join("intrinsic/intrinsic_depth.txt"), SCANNET_DEPTH);
    let centre = scene.free_space().centre().cast::<f64>();
    let poses: Vec<Isometry3<f64>> = (0..3)
        .map(|i| {
            look_pose(
                centre + Vector3::new(0.05 * f64::from(i), 0.0, 0.0),
                0.3,
                -0.2,
            )
        })
        .collect();
    for (i, pose) in poses.iter().enumerate() {
        let colour = render(&scene, &color_camera, pose).rgb();
        image::RgbImage::from_raw(1296, 968, colour.as_slice().concat())
            .unwrap()
            .save(root.join(format!("color/{i}.jpg")))
            .unwrap();
        write_depth_png(
            root.join(format!("depth/{i}.png")),
            &render(&scene, &depth_camera, pose).depth_m,
            1000.0,
        )
        .unwrap();
        let m = pose.to_homogeneous();
        let text: String = (0..4)
            .map(|r| {
                (0..4)
                    .map(|c| {
                        if i == 1 {
                            "-inf".to_string()
                        } else {
                            m[(r, c)].to_string()
                        }
                    })
                    .collect::<Vec<_>>()
                    .join(" ")
                    + "\n"
            })
            .collect();
        std::fs::write(root.join(format!("pose/{i}.txt")), text).unwrap();
    }
    (poses, depth_camera)
}

/// ScanNet's export opens as it is: the depth camera is the sequence's camera, colour comes
/// out at the depth size and agrees with what the depth camera itself would have seen, and the
/// `-inf` pose means "no ground truth for this frame".
#[test]
fn scannet_export_resamples_colour_into_the_depth_camera() {
    let dir = tempfile::tempdir().unwrap();
    let (poses, depth_camera) = write_scannet(dir.path());
    let seq = Sequence::open(dir.path(), &SequenceOptions::default()).unwrap();
    assert_eq!(seq.layout(), SequenceLayout::ScanNet);
    assert_eq!(seq.len(), 3);
    assert_eq!(*seq.camera(), depth_camera);
    assert_eq!(seq.color_to_depth().unwrap().color_size(), (1296, 968));
    let gt = seq.ground_truth().unwrap();
    assert_eq!(gt.len(), 2);
    assert!(seq.ground_truth_pose(1, 0.001).is_none());
    let p2 = seq.ground_truth_pose(2, 0.001).unwrap();
    assert!(
        (p2.to_homogeneous() - poses[2].to_homogeneous())
            .abs()
            .max()
            < 1e-9
    );
    let frame = seq.load_frame(0).unwrap();
    assert_eq!(frame.rgb.dimensions(), (640, 480));
    let scene = ScenePreset::LivingRoom.build(7);
    let truth = render(&scene, &depth_camera, &poses[0]).rgb();
    let diff: f64 = frame
        .rgb
        .as_slice()
        .iter()
        .zip(truth.as_slice())
        .map(|(a, b)| (0..3).map(|k| f64::from(a[k].abs_diff(b[k]))).sum::<f64>() / 3.0)
        .sum::<f64>()
        / (640.0 * 480.0);
    // JPEG and a resampling from 2× the resolution: a few levels on average, against about 40
    // for a colour image off by 20 pixels.
    assert!(diff < 6.0, "mean |difference| {diff}");
    // A colour image of another size is refused, naming it.
    image::RgbImage::new(640, 480)
        .save(dir.path().join("color/2.jpg"))
        .unwrap();
    let e = seq.load_frame(2).unwrap_err().to_string();
    assert!(e.contains("2.jpg") && e.contains("1296x968"), "{e}");
}

/// A ScanNet frame without depth, and a pose with NaN, are refused naming the file.
#[test]
fn scannet_refusals_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path());
    std::fs::write(
        dir.path().join("pose/2.txt"),
        "nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    let e = Sequence::open(dir.path(), &SequenceOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("2.txt") && e.contains("NaN"), "{e}");
    std::fs::remove_file(dir.path().join("pose/2.txt")).unwrap();
    std::fs::remove_file(dir.path().join("depth/1.png")).unwrap();
    let e = Sequence::open(dir.path(), &SequenceOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("1.png"), "{e}");
}

/// pvmap's undistortion equals OpenCV's `undistortPoints` on a grid over the freiburg1 image
/// (tests/data/opencv_undistort_fr1.txt, written by bench/make_undistort_fixture.py).
#[test]
fn undistortion_matches_opencv() {
    let text = std::fs::read_to_string(common::fixture("opencv_undistort_fr1.txt")).unwrap();
    let camera = CameraPreset::Freiburg1.camera();
    let d: BrownConrady = CameraPreset::Freiburg1.distortion().unwrap();
    let mut worst = 0.0f64;
    let mut count = 0;
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        let (u, w) = d.undistort_pixel(&camera, v[0], v[1]).unwrap();
        worst = worst.max((u - v[2]).abs()).max((w - v[3]).abs());
        count += 1;
    }
    assert_eq!(count, 192);
    assert!(worst < 1e-4, "worst difference {worst} px");
}

/// A distorted sequence (as `pvmap synth --effects distortion` writes it) states its
/// coefficients in camera.toml, and the reader undistorts its frames: the loaded depth is the
/// ideal camera's render almost everywhere, where the raw file is not.
#[test]
fn distorted_sequence_is_undistorted_when_loaded() {
    use pvmap::sim::{synthesize, CaptureEffects, SensorModel, SynthConfig, TrajectoryKind};
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig {
        scene: ScenePreset::Bedroom,
        frames: 2,
        sensor: SensorModel::none(),
        trajectory: TrajectoryKind::Loop,
        gt_cloud_spacing_m: None,
        capture: CaptureEffects {
            distortion: CameraPreset::Freiburg1.distortion(),
            ..CaptureEffects::default()
        },
        ..SynthConfig::default()
    };
    synthesize(&config, dir.path(), &mut |_, _| {}).unwrap();
    let seq = Sequence::open(dir.path(), &SequenceOptions::default()).unwrap();
    assert_eq!(
        seq.distortion(),
        CameraPreset::Freiburg1.distortion().as_ref()
    );
    let gt = seq.ground_truth_pose(1, 0.001).unwrap();
    let ideal = render(
        &ScenePreset::Bedroom.build(config.seed),
        &config.camera,
        &gt,
    )
    .depth_m;
    let loaded = seq.load_frame(1).unwrap().depth_m;
    let raw = pvmap::core::io::images::read_depth(seq.entries()[1].depth.path(), 5000.0).unwrap();
    let close = |a: &DepthImage| {
        a.as_slice()
            .iter()
            .zip(ideal.as_slice())
            .filter(|(x, y)| **y > 0.0 && (**x - **y).abs() < 0.01)
            .count() as f64
            / ideal.as_slice().iter().filter(|y| **y > 0.0).count() as f64
    };
    assert!(close(&loaded) > 0.9, "undistorted: {}", close(&loaded));
    assert!(
        close(&raw) < close(&loaded) - 0.1,
        "raw {} vs {}",
        close(&raw),
        close(&loaded)
    );
}
