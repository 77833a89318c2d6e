//! The mapping pipeline end to end on a short synthetic sequence: the library API (trajectory
//! accuracy, every keyframe segmented, a labelled map close to the ground truth), the
//! `pvmap map` / `pvmap eval` commands and their outputs, and bad configs.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::pvmap;
use pvmap::core::{Sequence, SequenceOptions};
use pvmap::map::evaluate;
use pvmap::pipeline::{Pipeline, PipelineConfig};
use pvmap::semantics::{LabelSet, OracleConfig, OracleSegmenter};
use pvmap::sim::{synthesize, SynthConfig};
use pvmap::slam::eval::{absolute_trajectory_error, associate};

fn synth(dir: &std::path::Path, frames: usize) -> Sequence {
    let config = SynthConfig {
        frames,
        ..SynthConfig::default()
    };
    synthesize(&config, dir, &mut |_, _| {}).unwrap();
    Sequence::open(dir, &SequenceOptions::default()).unwrap()
}

/// 150 frames of the living room with the oracle: ATE under 1.5 cm, every keyframe segmented,
/// and the fused map labels at least 60 % (mIoU) of the ground-truth surfaces it observed.
#[test]
fn pipeline_maps_a_synthetic_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = synth(dir.path(), 150);
    let labels_dir = dir.path().join("labels");
    let truth = move |f: &pvmap::core::RgbdFrame| {
        // Colour images are named by timestamp, as the labels.
        let name = format!("{:.6}.png", f.timestamp_s);
        pvmap::core::io::images::read_labels(labels_dir.join(name)).ok()
    };
    let oracle = OracleSegmenter::new(
        LabelSet::sun_rgbd_37(),
        OracleConfig::default(),
        Box::new(truth),
    );
    let config = PipelineConfig {
        queue: 1,
        ..PipelineConfig::default()
    };
    let mut pipeline = Pipeline::new(*sequence.camera(), config, Box::new(oracle)).unwrap();
    assert!(pipeline.set_initial_pose(sequence.ground_truth_pose(0, 0.02).unwrap()));
    for frame in sequence.frames() {
        pipeline.push(frame.unwrap()).unwrap();
    }
    let out = pipeline.finish().unwrap();
    assert_eq!(out.stats.slam.tracked, 150);
    assert!(out.stats.slam.keyframes >= 5, "{:?}", out.stats);
    assert_eq!(
        out.stats.segmented, out.stats.slam.keyframes,
        "{:?}",
        out.stats
    );
    let pairs = associate(sequence.ground_truth().unwrap(), &out.trajectory, 0.01);
    let (ate, _) = absolute_trajectory_error(&pairs, false).unwrap();
    assert!(ate.rmse < 0.015, "ATE {}", ate.rmse);
    let gt = pvmap::core::read_ply(dir.path().join("gt_cloud.ply")).unwrap();
    let eval = evaluate(&out.map, &gt, out.labels.void()).unwrap();
    let observed = eval.observed_confusion.mean_iou_present().unwrap();
    assert!(observed > 0.6, "observed 3D mIoU {observed}");
}

/// A segmenter that cannot keep up (it blocks until every frame is pushed), behind a queue of
/// one: all keyframes but the one being segmented and the one queued wait, each counted once,
/// and every one is segmented by the end.
#[test]
fn a_slow_segmenter_delays_but_loses_nothing() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let dir = tempfile::tempdir().unwrap();
    let sequence = synth(dir.path(), 60);
    let labels = LabelSet::sun_rgbd_37();
    let classes = labels.len();
    let released = Arc::new(AtomicBool::new(false));
    let gate = released.clone();
    let slow = pvmap::semantics::FnSegmenter::new(
        "slow",
        labels,
        move |f: &pvmap::core::RgbdFrame, _: &_| {
            while !gate.load(Ordering::Acquire) {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            pvmap::semantics::ProbabilityImage::uniform(f.width(), f.height(), classes)
        },
    );
    let config = PipelineConfig {
        queue: 1,
        ..PipelineConfig::default()
    };
    let mut pipeline = Pipeline::new(*sequence.camera(), config, Box::new(slow)).unwrap();
    for frame in sequence.frames() {
        pipeline.push(frame.unwrap()).unwrap();
    }
    released.store(true, Ordering::Release);
    let out = pipeline.finish().unwrap();
    let keyframes = out.stats.slam.keyframes;
    assert!(keyframes >= 3, "{:?}", out.stats);
    assert_eq!(out.stats.segmented, keyframes, "{:?}", out.stats);
    assert!(
        out.stats.delayed + 2 >= keyframes && out.stats.delayed <= keyframes,
        "{:?}",
        out.stats
    );
}

/// A uniform segmenter over `labels`.
fn uniform(labels: LabelSet) -> Box<dyn pvmap::semantics::Segmenter> {
    let classes = labels.len();
    Box::new(pvmap::semantics::FnSegmenter::new(
        "uniform",
        labels,
        move |f: &pvmap::core::RgbdFrame, _: &_| {
            pvmap::semantics::ProbabilityImage::uniform(f.width(), f.height(), classes)
        },
    ))
}

/// Frames and a label set whose buffers cannot fit the budget are refused before the first
/// frame, with the figures and what to change; fewer kept observations make them fit.
#[test]
fn a_run_that_cannot_fit_its_memory_budget_is_refused_up_front() {
    let camera = pvmap::core::CameraPreset::PrimeSense.camera();
    let config = PipelineConfig {
        memory_limit_gb: Some(0.5),
        ..PipelineConfig::default()
    };
    let err = Pipeline::new(camera, config.clone(), uniform(LabelSet::ade20k_150())).unwrap_err();
    let pvmap::pipeline::PipelineError::Memory {
        needed_bytes,
        limit_bytes,
        ..
    } = &err
    else {
        panic!("not a memory error: {err}");
    };
    assert_eq!(*limit_bytes, 500_000_000);
    // Two frame-size probability images of 151 classes alone are 0.37 GB; with 100 kept
    // observations of up to 76800 cells of 170 bytes (stride 2) it is over 1.6 GB.
    assert!(*needed_bytes > 1_600_000_000, "{needed_bytes}");
    let message = err.to_string();
    for part in [
        "640x480",
        "151 classes",
        "0.50 GB",
        "max_kept_keyframes",
        "--memory-limit",
    ] {
        assert!(message.contains(part), "{part:?} not in {message}");
    }
    let mut fits = config;
    fits.mapping.max_kept_keyframes = std::num::NonZeroUsize::new(2);
    fits.memory_limit_gb = Some(0.6);
    let pipeline = Pipeline::new(camera, fits, uniform(LabelSet::ade20k_150())).unwrap();
    assert!(
        pipeline.memory().fixed_bytes <= 600_000_000,
        "{:?}",
        pipeline.memory()
    );
}

/// A uniform segmenter over `labels` that, on every keyframe, waits until `gate` is open.
fn gated(
    labels: LabelSet,
    gate: std::sync::Arc<(std::sync::Mutex<bool>, std::sync::Condvar)>,
) -> Box<dyn pvmap::semantics::Segmenter> {
    let classes = labels.len();
    Box::new(pvmap::semantics::FnSegmenter::new(
        "gated",
        labels,
        move |f: &pvmap::core::RgbdFrame, _: &_| {
            let (open, opened) = &*gate;
            let mut is_open = open.lock().unwrap();
            while !*is_open {
                is_open = opened.wait(is_open).unwrap();
            }
            pvmap::semantics::ProbabilityImage::uniform(f.width(), f.height(), classes)
        },
    ))
}

/// A budget that leaves the backlog room for one frame behind a segmenter that is held back:
/// tracking waits for the worker instead of holding more, and the run gives the same
/// trajectory and map as one without the bound. The segmenter is held until every frame is
/// pushed (no bound: every keyframe after the first waits in the backlog) or, with the bound,
/// until pushing has stalled for 2 s (tracking waiting for memory), so nothing depends on how
/// fast the host tracks.
#[test]
fn the_memory_budget_bounds_the_backlog_and_loses_nothing() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::{Arc, Condvar, Mutex};
    let dir = tempfile::tempdir().unwrap();
    let sequence = synth(dir.path(), 60);
    let total = sequence.len();
    let run = |limit_gb: Option<f64>| {
        let config = PipelineConfig {
            queue: 1,
            memory_limit_gb: limit_gb,
            ..PipelineConfig::default()
        };
        let gate = Arc::new((Mutex::new(false), Condvar::new()));
        let pushed = Arc::new(AtomicUsize::new(0));
        let watcher = {
            let (gate, pushed) = (gate.clone(), pushed.clone());
            let open_on_stall = limit_gb.is_some();
            std::thread::spawn(move || {
                let (mut last, mut since) = (usize::MAX, std::time::Instant::now());
                loop {
                    let n = pushed.load(Ordering::SeqCst);
                    if n == total {
                        break;
                    }
                    if n != last {
                        (last, since) = (n, std::time::Instant::now());
                    } else if open_on_stall && since.elapsed().as_secs_f64() > 2.0 {
                        break;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
                *gate.0.lock().unwrap() = true;
                gate.1.notify_all();
            })
        };
        let mut pipeline = Pipeline::new(
            *sequence.camera(),
            config,
            gated(LabelSet::sun_rgbd_37(), gate),
        )
        .unwrap();
        let plan = *pipeline.memory();
        for frame in sequence.frames() {
            pipeline.push(frame.unwrap()).unwrap();
            pushed.fetch_add(1, Ordering::SeqCst);
        }
        watcher.join().unwrap();
        (plan, pipeline.finish().unwrap())
    };
    let (plan, free) = run(None);
    assert_eq!(free.stats.memory_waits, 0, "{:?}", free.stats);
    assert!(free.stats.delayed >= 2, "{:?}", free.stats);
    let tight = (plan.fixed_bytes + plan.frame_bytes * 3 / 2) as f64 / 1e9;
    let (tight_plan, bounded) = run(Some(tight));
    assert_eq!(tight_plan.backlog_frames(), 1);
    assert!(bounded.stats.memory_waits > 0, "{:?}", bounded.stats);
    assert_eq!(bounded.stats.segmented, bounded.stats.slam.keyframes);
    assert_eq!(bounded.trajectory, free.trajectory);
    assert_eq!(bounded.map.voxel_count(), free.map.voxel_count());
}

/// A segmenter that fails on every second keyframe: the run finishes, the failures are counted
/// and named, and the map holds exactly the keyframes that were segmented.
#[test]
fn a_failing_segmenter_loses_only_its_keyframes() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = synth(dir.path(), 60);
    let labels = LabelSet::sun_rgbd_37();
    let classes = labels.len();
    let mut calls = 0usize;
    let flaky = pvmap::semantics::FnSegmenter::new(
        "flaky",
        labels,
        move |f: &pvmap::core::RgbdFrame, _: &_| {
            calls += 1;
            if calls.is_multiple_of(2) {
                return Err(pvmap::semantics::SemanticsError::Segmenter {
                    name: "flaky".into(),
                    message: format!("call {calls} failed"),
                });
            }
            pvmap::semantics::ProbabilityImage::uniform(f.width(), f.height(), classes)
        },
    );
    let mut pipeline = Pipeline::new(
        *sequence.camera(),
        PipelineConfig::default(),
        Box::new(flaky),
    )
    .unwrap();
    for frame in sequence.frames() {
        pipeline.push(frame.unwrap()).unwrap();
    }
    let out = pipeline.finish().unwrap();
    let k = out.stats.slam.keyframes;
    assert!(k >= 2, "{:?}", out.stats);
    assert_eq!(out.stats.segmentation_failures, k / 2);
    assert_eq!(out.stats.segmented, k - k / 2);
    assert_eq!(out.segmentation_failures.len(), k / 2);
    assert!(
        out.segmentation_failures[0].contains("call 2 failed"),
        "{:?}",
        out.segmentation_failures
    );
    assert_eq!(out.map.observation_poses().len(), k - k / 2);
}

/// `pvmap map SEQ` writes every output; `pvmap eval` scores it; a config with an unknown field
/// is refused naming the field; `--print-config` parses back.
#[test]
fn map_and_eval_commands() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    synth(&seq, 60);
    let out = dir.path().join("out");
    let (seq_s, out_s) = (seq.to_str().unwrap(), out.to_str().unwrap());
    let (ok, _, err) = pvmap(&["map", seq_s, "--out", out_s]);
    assert!(ok, "{err}");
    for f in [
        "trajectory.tum",
        "keyframes.tum",
        "map.ply",
        "map.pvmap",
        "report.json",
        "report.md",
        "trajectory.png",
        "map.png",
        "confusion.png",
        "labels.tsv",
        "mesh.ply",
        "mesh.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["summary"]["frames"], 60);
    // The mesh as the report says, read back; `pvmap mesh` remeshes it coarser.
    let mesh = pvmap::core::read_ply(out.join("mesh.ply")).unwrap();
    let vertices = report["map"]["mesh"]["vertices"].as_u64().unwrap();
    assert!(vertices > 1000, "{vertices} vertices");
    assert_eq!(mesh.len() as u64, vertices);
    assert!(mesh.property("label").is_some() && mesh.property("nx").is_some());
    let coarse = dir.path().join("coarse.ply");
    let (ok, stdout, err) = pvmap(&[
        "mesh",
        out_s,
        "--voxel-size",
        "0.04",
        "--out",
        coarse.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("at 0.04 m voxels"), "{stdout}");
    let coarse_vertices = pvmap::core::read_ply(&coarse).unwrap().len() as u64;
    assert!(
        coarse_vertices * 2 < vertices && coarse_vertices > 100,
        "{coarse_vertices}"
    );
    let (ok, _, err) = pvmap(&["mesh", seq_s]);
    assert!(!ok && err.contains("map.pvmap"), "{err}");
    assert!(report["summary"]["ate_rmse_m"].as_f64().unwrap() < 0.02);

    let (ok, stdout, err) = pvmap(&["eval", "--run", out_s, "--gt", seq_s]);
    assert!(ok, "{err}");
    let scores: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let ate = scores["trajectory"]["ate_rmse_m"].as_f64().unwrap();
    let reported = report["summary"]["ate_rmse_m"].as_f64().unwrap();
    assert!((ate - reported).abs() < 1e-9, "{ate} vs {reported}");
    assert!(scores["map"]["mean_iou_3d_observed"].as_f64().unwrap() > 0.5);

    // A bare trajectory file as ground truth.
    let gt_file = seq.join("groundtruth.txt");
    let (ok, _, err) = pvmap(&["eval", "--run", out_s, "--gt", gt_file.to_str().unwrap()]);
    assert!(ok, "{err}");

    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[mapping]\nvoxel_sise_m = 0.05\n").unwrap();
    let (ok, _, err) = pvmap(&["map", seq_s, "--config", bad.to_str().unwrap()]);
    assert!(!ok);
    assert!(
        err.contains("voxel_sise_m") && err.contains("bad.toml"),
        "{err}"
    );

    // A value out of range is refused naming the field.
    std::fs::write(&bad, "[tracking.depth]\nmax_depth_m = -1.0\n").unwrap();
    let (ok, _, err) = pvmap(&["map", seq_s, "--config", bad.to_str().unwrap()]);
    assert!(!ok);
    assert!(
        err.contains("tracking.depth.max_depth_m = -1 must be positive"),
        "{err}"
    );

    let (_, text, _) = pvmap(&["map", "--print-config"]);
    let parsed = PipelineConfig::from_toml(&text, "printed".as_ref()).unwrap();
    assert_eq!(parsed, PipelineConfig::default());

    // The dense refinement is chosen by name; an unknown name is refused naming the field.
    let config = "[tracking.dense]\nmode = \"keyframes\"\n";
    let keyframes = PipelineConfig::from_toml(config, "k.toml".as_ref()).unwrap();
    assert_eq!(
        keyframes.tracking.dense.mode,
        pvmap::slam::dense::DenseMode::Keyframes
    );
    // The sections a file leaves out, and the knobs a section leaves out, keep their defaults.
    let mut expected = PipelineConfig::default();
    expected.tracking.dense.mode = pvmap::slam::dense::DenseMode::Keyframes;
    assert_eq!(keyframes, expected);
    // An optional knob is turned off by name, and the word reads back.
    let off = PipelineConfig::from_toml(
        "reanchor_every_loops = \"off\"\n[tracking.dense]\nphotometric_sigma = \"off\"\n",
        "k.toml".as_ref(),
    )
    .unwrap();
    assert_eq!(
        (
            off.reanchor_every_loops,
            off.tracking.dense.photometric_sigma
        ),
        (None, None)
    );
    assert_eq!(
        PipelineConfig::from_toml(&off.to_toml(), "k.toml".as_ref()).unwrap(),
        off
    );
    let err = PipelineConfig::from_toml("[tracking.dense]\nmode = \"often\"\n", "k.toml".as_ref())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("often") && err.contains("mode") && err.contains("k.toml"),
        "{err}"
    );
}

/// Ctrl-C (SIGINT) during `pvmap map` stops reading frames and still writes every output,
/// with the interruption noted in the report.
#[test]
fn interrupted_map_writes_what_it_has() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    synth(&seq, 300);
    let out = dir.path().join("out");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_pvmap"))
        .args(["map", seq.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2000));
    let killed = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    assert!(child.wait().unwrap().success());
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let frames = report["summary"]["frames"].as_u64().unwrap();
    assert!(frames > 0 && frames < 300, "{frames} frames");
    assert!(
        report["notes"].to_string().contains("interrupted at frame"),
        "{}",
        report["notes"]
    );
    assert_eq!(
        pvmap::core::Trajectory::read_tum(out.join("trajectory.tum"))
            .unwrap()
            .len() as u64,
        report["summary"]["tracked"].as_u64().unwrap()
    );
    assert!(out.join("map.pvmap").is_file() && out.join("map.png").is_file());
}

/// The same 12 frames as a TUM folder, a ROS 1 bag and an MCAP (`tests/data/synth_recording/`,
/// `bench/write_recordings.py`) give byte-identical trajectories, maps and meshes; `pvmap eval`
/// takes the recording's /tf as ground truth; a topic that is not there is an error naming it.
#[test]
fn a_recording_maps_as_the_folder_of_its_frames() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = [
        ("tum", vec![]),
        ("synth.bag", vec![]),
        (
            "synth.mcap",
            vec!["--rgb-topic", "/camera/color/image_raw/compressed"],
        ),
    ];
    let mut outputs = Vec::new();
    for (name, extra) in &inputs {
        let input = common::fixture(&format!("synth_recording/{name}"));
        let out = dir.path().join(name.replace('.', "_"));
        let mut args = vec![
            "map",
            input.to_str().unwrap(),
            "--segmenter",
            "pvnet",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(extra.iter().copied());
        let (ok, _, err) = pvmap(&args);
        assert!(ok, "{name}: {err}");
        outputs.push(out);
    }
    for file in [
        "trajectory.tum",
        "keyframes.tum",
        "map.pvmap",
        "map.ply",
        "mesh.ply",
    ] {
        let folder = std::fs::read(outputs[0].join(file)).unwrap();
        for out in &outputs[1..] {
            assert!(
                std::fs::read(out.join(file)).unwrap() == folder,
                "{} differs from the folder's",
                out.join(file).display()
            );
        }
    }
    let ate = |gt: &str| {
        let gt = common::fixture(&format!("synth_recording/{gt}"));
        let (ok, stdout, err) = pvmap(&[
            "eval",
            "--run",
            outputs[1].to_str().unwrap(),
            "--gt",
            gt.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        report["trajectory"]["ate_rmse_m"].as_f64().unwrap()
    };
    let folder_ate = ate("tum");
    assert!(folder_ate < 0.05, "ATE {folder_ate} m");
    assert_eq!(ate("synth.bag"), folder_ate);
    let bag = common::fixture("synth_recording/synth.bag");
    let out = dir.path().join("none");
    let (ok, _, err) = pvmap(&[
        "map",
        bag.to_str().unwrap(),
        "--depth-topic",
        "/camera/depth/image",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("no topic /camera/depth/image")
            && err.contains("/camera/depth_registered/image_raw (16UC1)")
            && !err.contains("panicked"),
        "{err}"
    );
}
