//! Synthetic sequences: readable by the TUM reader without options, geometrically exact,
//! consistently labelled, and deterministic.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::Path;

use pvmap::core::{
    back_project, read_ply, BackProjectOptions, CameraPreset, Sequence, SequenceOptions,
};
use pvmap::sim::{synthesize, ScenePreset, SensorModel, SynthConfig, TrajectoryKind};

fn small_config(scene: ScenePreset, sensor: SensorModel) -> SynthConfig {
    SynthConfig {
        scene,
        frames: 12,
        seed: 11,
        sensor,
        camera: CameraPreset::PrimeSense
            .camera()
            .scaled_to(160, 120)
            .unwrap(),
        gt_cloud_spacing_m: Some(0.03),
        ..SynthConfig::default()
    }
}

/// The written folder opens as a TUM sequence with camera.toml, factor 5000 and ground truth.
#[test]
fn output_is_a_tum_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_config(ScenePreset::Office, SensorModel::kinect());
    let summary = synthesize(&config, dir.path(), &mut |_, _| {}).unwrap();
    assert_eq!(summary.frames, 12);
    let seq = Sequence::open(dir.path(), &SequenceOptions::default()).unwrap();
    assert_eq!(seq.len(), 12);
    assert_eq!(*seq.camera(), config.camera);
    assert_eq!(seq.depth_factor(), 5000.0);
    assert!((seq.frame_rate_hz().unwrap() - 30.0).abs() < 1e-6);
    assert_eq!(seq.ground_truth().unwrap().len(), 12);
    for name in [
        "labels.tsv",
        "gt_cloud.ply",
        "associations.txt",
        "camera.toml",
    ] {
        assert!(dir.path().join(name).is_file(), "{name}");
    }
    let labels_png = dir
        .path()
        .join("labels")
        .join(seq.entries()[3].rgb.path().file_name().unwrap());
    assert!(labels_png.is_file());
    let frame = seq.load_frame(5).unwrap();
    let valid = frame.depth_m.valid_fraction();
    assert!(
        valid > 0.5 && valid < 1.0,
        "kinect model keeps most but not all depth: {valid}"
    );
}

/// Back-projecting a clean frame with its ground-truth pose lands on the scene's surfaces:
/// mean point-to-surface distance < 1 mm.
#[test]
fn clean_depth_lands_on_surfaces() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_config(ScenePreset::LivingRoom, SensorModel::none());
    synthesize(&config, dir.path(), &mut |_, _| {}).unwrap();
    let seq = Sequence::open(dir.path(), &SequenceOptions::default()).unwrap();
    let scene = config.scene.build(config.seed);
    let mut total = 0.0f64;
    let mut count = 0usize;
    for i in [0, 6, 11] {
        let frame = seq.load_frame(i).unwrap();
        let world_from_camera = seq.ground_truth_pose(i, 0.01).unwrap();
        let cloud = back_project(
            &frame.depth_m,
            None,
            seq.camera(),
            &BackProjectOptions::default(),
        )
        .unwrap()
        .transformed(&world_from_camera);
        for p in cloud.positions.iter().step_by(5) {
            let d = scene
                .objects()
                .iter()
                .map(|o| o.shape.surface_distance(&p.coords))
                .fold(f32::INFINITY, f32::min);
            total += f64::from(d);
            count += 1;
        }
    }
    let mean = total / count as f64;
    // Depth is stored at 0.2 mm steps (factor 5000): the mean error is about 0.05 mm.
    assert!(
        mean < 0.001,
        "mean point-to-surface distance {mean} m over {count} points"
    );
}

/// Ground-truth cloud points seen in a clean frame carry the label the frame shows there.
#[test]
fn gt_cloud_labels_agree_with_label_images() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_config(ScenePreset::Bedroom, SensorModel::none());
    synthesize(&config, dir.path(), &mut |_, _| {}).unwrap();
    let seq = Sequence::open(dir.path(), &SequenceOptions::default()).unwrap();
    let cloud = read_ply(dir.path().join("gt_cloud.ply")).unwrap();
    let labels = cloud.property("label").unwrap();
    let cam = *seq.camera();
    let (mut agree, mut seen) = (0usize, 0usize);
    for i in [0, 11] {
        let frame = seq.load_frame(i).unwrap();
        let name = seq.entries()[i].rgb.path().file_name().unwrap().to_owned();
        let label_image =
            pvmap::core::io::images::read_labels(dir.path().join("labels").join(name)).unwrap();
        let camera_from_world = seq.ground_truth_pose(i, 0.01).unwrap().inverse();
        for (k, p) in cloud.positions.iter().enumerate() {
            let q = camera_from_world * p.cast::<f64>();
            let Some(px) = cam.project(&q) else { continue };
            if !cam.contains(&px) {
                continue;
            }
            let (u, v) = (px.x.round() as u32, px.y.round() as u32);
            let d = f64::from(*frame.depth_m.get(u, v).unwrap());
            // Visible: the frame's depth at that pixel is this point's depth.
            if (d - q.z).abs() < 0.005 {
                seen += 1;
                agree +=
                    usize::from(f64::from(*label_image.get(u, v).unwrap()) == labels.values[k]);
            }
        }
    }
    assert!(seen > 500, "{seen}");
    // Disagreement only where a pixel straddles an object boundary.
    assert!(agree as f64 > 0.97 * seen as f64, "{agree} of {seen}");
}

fn files(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

/// The same config writes byte-identical files; another seed writes different ones.
#[test]
fn deterministic_by_seed() {
    let config = SynthConfig {
        frames: 6,
        trajectory: TrajectoryKind::Hard,
        ..small_config(ScenePreset::Random, SensorModel::kinect())
    };
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    synthesize(&config, a.path(), &mut |_, _| {}).unwrap();
    synthesize(&config, b.path(), &mut |_, _| {}).unwrap();
    synthesize(
        &SynthConfig {
            seed: 12,
            ..config.clone()
        },
        c.path(),
        &mut |_, _| {},
    )
    .unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(&fb) {
        assert!(x == y, "{} differs between two runs of one seed", x.0);
    }
    let gt = |f: &[(String, Vec<u8>)]| {
        f.iter()
            .find(|(n, _)| n == "gt_cloud.ply")
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(
        gt(&fa),
        gt(&fc),
        "seed 12 should lay out another random room"
    );
}

/// `pvmap synth` then `pvmap info` on its output.
#[test]
fn synth_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let out = out.to_str().unwrap();
    let (ok, _, err) = common::pvmap(&[
        "synth",
        "--scene",
        "bedroom",
        "--frames",
        "4",
        "--gt-spacing-m",
        "0.05",
        "--out",
        out,
    ]);
    assert!(ok, "{err}");
    let (ok, text, _) = common::pvmap(&["info", out]);
    assert!(ok);
    assert!(text.contains("frames        4"), "{text}");
    assert!(text.contains("ground truth  yes: 4 poses"), "{text}");
    let (ok, _, err) = common::pvmap(&["synth", "--scene", "castle", "--out", out]);
    assert!(!ok);
    assert!(err.contains("--scene castle"));
}

/// The hard trajectory includes a stretch too close to a surface for the sensor: some frames
/// have (almost) no valid depth, while the loop's frames all have plenty.
#[test]
fn hard_trajectory_loses_depth_when_too_close() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig {
        frames: 60,
        trajectory: TrajectoryKind::Hard,
        gt_cloud_spacing_m: None,
        camera: CameraPreset::PrimeSense.camera().scaled_to(80, 60).unwrap(),
        ..small_config(ScenePreset::LivingRoom, SensorModel::kinect())
    };
    synthesize(&config, dir.path(), &mut |_, _| {}).unwrap();
    let seq = Sequence::open(dir.path(), &SequenceOptions::default()).unwrap();
    let valid: Vec<f64> = seq
        .frames()
        .map(|f| f.unwrap().depth_m.valid_fraction())
        .collect();
    let worst = valid.iter().copied().fold(1.0, f64::min);
    assert!(worst < 0.05, "least valid depth in a frame: {worst}");
    assert!(valid[..10].iter().all(|&v| v > 0.7), "{:?}", &valid[..10]);
}

/// Motion blur averages sub-frames: a blurred frame differs from the sharp one in colour only,
/// and is smoother (lower mean horizontal gradient).
#[test]
fn motion_blur_smooths_colour() {
    use pvmap::sim::render_with_sensor;
    let sharp_config = small_config(ScenePreset::Office, SensorModel::none());
    let blur_config = SynthConfig {
        sensor: SensorModel {
            motion_blur_samples: 4,
            ..SensorModel::none()
        },
        ..sharp_config.clone()
    };
    let scene = sharp_config.scene.build(sharp_config.seed);
    let a = pvmap::sim::look_pose(nalgebra::Vector3::new(3.0, 2.2, 1.4), 1.0, -0.2);
    let b = pvmap::sim::look_pose(nalgebra::Vector3::new(3.0, 2.2, 1.4), 1.15, -0.2);
    let (_, sharp) = render_with_sensor(&sharp_config, &scene, &a, &b, 1);
    let (_, blurred) = render_with_sensor(&blur_config, &scene, &a, &b, 1);
    assert_eq!(sharp.depth_m, blurred.depth_m);
    let gradient = |f: &pvmap::core::RgbdFrame| -> f64 {
        let w = f.width() as usize;
        let px = f.rgb.as_slice();
        let mut sum = 0.0;
        for (i, p) in px.iter().enumerate() {
            if (i + 1) % w != 0 {
                sum += (f64::from(p[1]) - f64::from(px[i + 1][1])).abs();
            }
        }
        sum / px.len() as f64
    };
    assert!(
        gradient(&blurred) < 0.9 * gradient(&sharp),
        "{} vs {}",
        gradient(&blurred),
        gradient(&sharp)
    );
}

/// Each capture effect does what it says, on its own, against renders made here: the rolling
/// shutter shows the top rows earlier than the bottom ones, auto-exposure changes brightness
/// over time, vignetting darkens the corners by its factor, the time offset and the
/// misregistration move the colour camera (never the depth), and with no effect the frame is
/// the plain render.
#[test]
fn capture_effects_each_do_what_they_say() {
    use nalgebra::{Isometry3, Vector3};
    use pvmap::sim::{look_pose, render, render_on_path, CaptureEffects};
    let base = small_config(ScenePreset::Office, SensorModel::none());
    let scene = base.scene.build(base.seed);
    let turning: Vec<Isometry3<f64>> = (0..3)
        .map(|i| look_pose(Vector3::new(3.0, 2.2, 1.4), 1.0 + 0.1 * f64::from(i), -0.2))
        .collect();
    let with = |capture: CaptureEffects| SynthConfig {
        capture,
        ..base.clone()
    };
    let plain_rgb = |pose: &Isometry3<f64>| render(&scene, &base.camera, pose).rgb();
    let mean_diff = |a: &[[u8; 3]], b: &[[u8; 3]]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(x[1].abs_diff(y[1])))
            .sum::<f64>()
            / a.len() as f64
    };
    // No effect: the plain render.
    let (_, plain) = render_on_path(&base, &scene, &turning, 1);
    assert_eq!(plain.rgb, plain_rgb(&turning[1]));

    // Rolling shutter over a whole frame time: the top band looks like the pose half a frame
    // earlier, the bottom band like the pose half a frame later.
    let rs = with(CaptureEffects {
        rolling_shutter_readout_s: Some(1.0 / 30.0),
        ..CaptureEffects::default()
    });
    let (rendered, frame) = render_on_path(&rs, &scene, &turning, 1);
    assert_eq!(
        rendered.depth_m,
        render(&scene, &base.camera, &turning[1]).depth_m
    );
    let early = plain_rgb(&pvmap::core::se3::interpolate(
        &turning[0],
        &turning[1],
        0.5,
    ));
    let late = plain_rgb(&pvmap::core::se3::interpolate(
        &turning[1],
        &turning[2],
        0.5,
    ));
    let w = base.camera.width as usize;
    // The first and last 8 rows (each inside one band of the shutter).
    let top = 0..8 * w;
    let bottom = (base.camera.height as usize - 8) * w..base.camera.height as usize * w;
    let px = frame.rgb.as_slice();
    assert!(
        mean_diff(&px[top.clone()], &early.as_slice()[top.clone()])
            < 0.5 * mean_diff(&px[top.clone()], &late.as_slice()[top])
    );
    let (to_late, to_early) = (
        mean_diff(&px[bottom.clone()], &late.as_slice()[bottom.clone()]),
        mean_diff(&px[bottom.clone()], &early.as_slice()[bottom]),
    );
    assert!(
        to_late < 0.5 * to_early,
        "bottom: {to_late} to late, {to_early} to early"
    );

    // Auto-exposure on a still camera: brightness changes over seconds, within ±25 % gain.
    let still = vec![turning[0]; 120];
    let exposure = with(CaptureEffects {
        exposure_gain_amplitude: Some(0.25),
        ..CaptureEffects::default()
    });
    let brightness = |f: &pvmap::core::RgbdFrame| -> f64 {
        f.rgb
            .as_slice()
            .iter()
            .map(|p| f64::from(p[1]))
            .sum::<f64>()
            / f.rgb.as_slice().len() as f64
    };
    let reference = brightness(&render_on_path(&base, &scene, &still, 0).1);
    let levels: Vec<f64> = [0, 40, 80, 119]
        .iter()
        .map(|&i| brightness(&render_on_path(&exposure, &scene, &still, i).1) / reference)
        .collect();
    let (lo, hi) = levels.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &l| {
        (lo.min(l), hi.max(l))
    });
    // Display gamma 2: a linear gain g shows as about √g, clipping aside.
    assert!(hi - lo > 0.02, "{levels:?}");
    assert!(lo > 0.85 && hi < 1.15, "{levels:?}");

    // Vignetting 0.3: the corner pixel's linear light falls to 0.7 (display √0.7 ≈ 0.84).
    let vignette = with(CaptureEffects {
        vignetting: Some(0.3),
        ..CaptureEffects::default()
    });
    let (dim, _) = render_on_path(&vignette, &scene, &still, 0);
    let (bright, _) = render_on_path(&base, &scene, &still, 0);
    let corner = dim.linear_rgb.get(0, 0).unwrap()[1] / bright.linear_rgb.get(0, 0).unwrap()[1];
    let centre = dim.linear_rgb.get(80, 60).unwrap()[1] / bright.linear_rgb.get(80, 60).unwrap()[1];
    assert!((corner - 0.7).abs() < 0.01, "{corner}");
    assert!((centre - 1.0).abs() < 0.01, "{centre}");

    // Time offset: colour from a quarter frame later, depth unchanged.
    let offset = with(CaptureEffects {
        color_time_offset_s: 0.25 / 30.0,
        ..CaptureEffects::default()
    });
    let (rendered, frame) = render_on_path(&offset, &scene, &turning, 1);
    let later = pvmap::core::se3::interpolate(&turning[1], &turning[2], 0.25);
    assert_eq!(frame.rgb, plain_rgb(&later));
    assert_eq!(
        rendered.depth_m,
        render(&scene, &base.camera, &turning[1]).depth_m
    );

    // Misregistration: the colour camera sits 1 cm to the right of the depth camera.
    let depth_from_color = Isometry3::translation(0.01, 0.0, 0.0);
    let misregistered = with(CaptureEffects {
        depth_from_color,
        ..CaptureEffects::default()
    });
    let (rendered, frame) = render_on_path(&misregistered, &scene, &turning, 1);
    assert_eq!(frame.rgb, plain_rgb(&(turning[1] * depth_from_color)));
    assert_eq!(
        rendered.depth_m,
        render(&scene, &base.camera, &turning[1]).depth_m
    );
    assert_ne!(frame.rgb, plain_rgb(&turning[1]));
}
