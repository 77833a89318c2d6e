//! The `pvmap` binary: `info` on every layout prints the right figures, and bad input exits
//! non-zero with a message naming the file.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::pvmap;

fn line<'a>(stdout: &'a str, key: &str) -> &'a str {
    stdout
        .lines()
        .find(|l| l.starts_with(key))
        .unwrap_or_else(|| panic!("no {key} in\n{stdout}"))
}

/// `info` on the TUM fixture: 2 frames, 30 Hz, freiburg2 preset, no ground truth.
#[test]
fn info_tum() {
    let path = common::fixture("rgbd_dataset_freiburg2_desk_pair");
    let (ok, out, err) = pvmap(&["info", path.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(line(&out, "layout").ends_with("TUM RGB-D"));
    assert_eq!(line(&out, "frames"), "frames        2");
    assert!(line(&out, "frame rate").contains("30.00 Hz"));
    assert!(line(&out, "resolution").ends_with("640x480"));
    assert!(line(&out, "intrinsics").ends_with("fx 520.9 fy 521 cx 325.1 cy 249.7"));
    assert!(line(&out, "  from").contains("preset freiburg2 (from the sequence name)"));
    assert!(line(&out, "valid depth").contains("over 2 of 2 frames"));
    assert_eq!(line(&out, "ground truth"), "ground truth  none");
}

/// `info` on Redwood, ICL-NUIM and 3DMatch: frame counts, intrinsics and ground truth.
#[test]
fn info_other_layouts() {
    let cases = [
        (
            "redwood_5",
            "frames        5",
            "fx 525 fy 525 cx 319.5 cy 239.5",
            "5 of 5 frames covered",
        ),
        (
            "icl_nuim_livingroom_2",
            "frames        2",
            "fx 481.2 fy -480 cx 319.5 cy 239.5",
            "2 of 2 frames covered",
        ),
        (
            "threedmatch_mini",
            "frames        3",
            "fx 131.25 fy 131.25 cx 79.5 cy 59.5",
            "3 of 3 frames covered",
        ),
    ];
    for (name, frames, intrinsics, gt) in cases {
        let path = common::fixture(name);
        let (ok, out, err) = pvmap(&["info", path.to_str().unwrap()]);
        assert!(ok, "{name}: {err}");
        assert_eq!(line(&out, "frames"), frames, "{name}");
        assert!(
            line(&out, "intrinsics").ends_with(intrinsics),
            "{name}: {out}"
        );
        assert!(line(&out, "ground truth").ends_with(gt), "{name}: {out}");
    }
}

/// An explicit preset and depth factor override the defaults.
#[test]
fn info_explicit_camera() {
    let path = common::fixture("redwood_5");
    let (ok, out, _) = pvmap(&[
        "info",
        path.to_str().unwrap(),
        "--camera",
        "fr3",
        "--depth-factor",
        "5000",
    ]);
    assert!(ok);
    assert!(line(&out, "intrinsics").ends_with("fx 535.4 fy 539.2 cx 320.1 cy 247.6"));
    assert!(line(&out, "depth factor").contains("5000"));
    let (ok, _, err) = pvmap(&["info", path.to_str().unwrap(), "--camera", "nosuchcamera"]);
    assert!(!ok);
    assert!(err.contains("--camera nosuchcamera"), "{err}");
}

/// A corrupt frame: the figures are still printed, the failure is named, the exit code is 1.
#[test]
fn info_reports_unreadable_frames() {
    let (_g, root) = common::scratch_copy("rgbd_dataset_freiburg2_desk_pair");
    std::fs::write(root.join("rgb/1000.033333.png"), b"garbage").unwrap();
    let (ok, out, err) = pvmap(&["info", root.to_str().unwrap()]);
    assert!(!ok);
    assert!(
        line(&out, "valid depth").contains("over 1 of 2 frames"),
        "{out}"
    );
    assert!(err.contains("1000.033333.png"), "{err}");
}

/// A broken list: exit code 1 and the file and line in the message, no panic.
#[test]
fn info_on_bad_input_names_the_file() {
    let (_g, root) = common::scratch_copy("rgbd_dataset_freiburg2_desk_pair");
    std::fs::write(
        root.join("depth.txt"),
        "1000.004 depth/1000.004000.png extra\n",
    )
    .unwrap();
    let (ok, _, err) = pvmap(&["info", root.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("depth.txt:1:"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// The bench commands run and print their figures (smoke test on small inputs).
#[test]
fn bench_commands_print_figures() {
    let g2o = common::fixture("tinyGrid3D.g2o");
    let (ok, out, err) = pvmap(&["bench", "posegraph", g2o.to_str().unwrap(), "--chordal"]);
    assert!(ok, "{err}");
    assert!(
        line(&out, "status").starts_with("status Converged"),
        "{out}"
    );
    assert!(out.contains("g2o_chi2"), "{out}");
    let (ok, out, err) = pvmap(&["bench", "render", "--scene", "bedroom", "--frames", "2"]);
    assert!(ok, "{err}");
    assert!(line(&out, "render_ms_median").len() > 17, "{out}");
    let (ok, out, err) = pvmap(&["bench", "map", "--keyframes", "2", "--scene", "bedroom"]);
    assert!(ok, "{err}");
    assert!(line(&out, "oracle_2d").contains("pixel_accuracy"), "{out}");
    assert!(out.contains("topk4: integrate_ms_median"), "{out}");
    let (ok, _, err) = pvmap(&["bench", "posegraph", "/nonexistent.g2o"]);
    assert!(!ok && err.contains("/nonexistent.g2o"), "{err}");
    // The scaling table: one row per size, each converged to χ²/dof near 1.
    let (ok, out, err) = pvmap(&["bench", "posegraph", "--synthetic", "200,400"]);
    assert!(ok, "{err}");
    for size in ["| 200 |", "| 400 |"] {
        let row = line(&out, size);
        assert!(row.ends_with("| Converged |"), "{out}");
    }
}

/// A reader that goes away (`pvmap info SEQ | head -0`) ends pvmap quietly, by SIGPIPE as
/// other tools end, never with a panic about printing.
#[test]
fn a_closed_pipe_ends_pvmap_quietly() {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_pvmap"))
        .args([
            "info",
            common::fixture("synth_recording/tum").to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before pvmap has printed anything.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!out.status.success());
}

#[cfg(not(feature = "rerun"))]
#[test]
fn rerun_flags_without_the_feature_say_how_to_build_it() {
    // Expect a refusal naming the `rerun` feature before any frame is mapped, and no outputs.
    let dir = tempfile::tempdir().unwrap();
    let input = common::fixture("synth_recording/tum");
    let out = dir.path().join("out");
    for flags in [
        vec!["--rerun", "run.rrd"],
        vec!["--rerun-connect"],
        vec!["--rerun-connect", "rerun+http://127.0.0.1:1/proxy"],
    ] {
        let mut args = vec![
            "map",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(flags.iter().copied());
        let (ok, _, err) = pvmap(&args);
        assert!(!ok, "{flags:?}");
        assert!(err.contains("`rerun` feature"), "{flags:?}: {err}");
        assert!(!out.join("map.pvmap").exists());
    }
}

/// `pvmap segment --segmenter pvnet` on NYUv2 test frame 433: with its raw Kinect depth
/// (`--depth`, 5000 a metre) and the NYU intrinsics the network sees geometry and its labels
/// differ from the colour-only run, which says it runs on colour alone; a depth image of
/// another size is an error naming both files.
#[test]
fn pvmap_segment_gives_pvnet_the_depth_it_is_given() {
    let Some(dir) = common::shared_data("labels") else {
        return;
    };
    let frame = dir.join("nyuv2_test_3/000433");
    let path = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let rgb = path(&frame.join("rgb.png"));
    let run = |extra: &[&str], out: &std::path::Path| {
        let mut args = vec![
            "segment",
            "--segmenter",
            "pvnet",
            rgb.as_str(),
            "--camera",
            "518.857901,519.469611,325.582449,253.736166",
        ];
        let out = path(out);
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", out.as_str()]);
        let owned: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        pvmap(&owned.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let (with, without) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let depth = path(&frame.join("depth_5000.png"));
    let (ok, stdout, stderr) = run(&["--depth", &depth, "--depth-scale", "5000"], with.path());
    assert!(ok && !stderr.contains("colour alone"), "{stdout}\n{stderr}");
    let (ok, stdout, stderr) = run(&[], without.path());
    assert!(ok && stderr.contains("colour alone"), "{stdout}\n{stderr}");
    let labels = |d: &std::path::Path| {
        pvmap::core::io::images::read_labels(d.join("rgb.labels.png")).unwrap()
    };
    let (a, b) = (labels(with.path()), labels(without.path()));
    let differ = a
        .as_slice()
        .iter()
        .zip(b.as_slice())
        .filter(|(x, y)| x != y)
        .count();
    assert!(differ > 1000, "only {differ} pixels differ with depth");
    let other = dir.join("sunrgbd_2/depth_mm.png");
    let (ok, _, stderr) = run(&["--depth", &path(&other)], with.path());
    assert!(
        !ok && stderr.contains("depth_mm.png") && stderr.contains("730x530"),
        "{stderr}"
    );
}

/// A synthetic living room of `frames` frames in `dir/seq`, mapped by `pvmap map` into
/// `dir/run` (its default segmenter: the oracle, in SUN-37).
fn mapped_synthetic_run(
    dir: &std::path::Path,
    frames: usize,
) -> (std::path::PathBuf, std::path::PathBuf) {
    use pvmap::sim::{synthesize, SynthConfig};
    let sequence = dir.join("seq");
    let config = SynthConfig {
        frames,
        gt_cloud_spacing_m: None,
        ..SynthConfig::default()
    };
    synthesize(&config, &sequence, &mut |_, _| {}).unwrap();
    let run = dir.join("run");
    let (ok, _, stderr) = pvmap(&[
        "map",
        sequence.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    (sequence, run)
}

#[test]
fn pvmap_adapt_trains_from_a_runs_map_resumes_and_refuses_a_folder_without_one() {
    // Expect: a synthetic run (labelled in SUN-37) trains the adapted network for one epoch a
    // stage at a small trunk size, writing weights, a card naming the run, a report with every
    // branch's held-out agreement and a checkpoint; --resume with one more fusion epoch carries
    // on from it (one epoch run, not four); a folder without map.pvmap is an error naming it;
    // the same seed trains the same network again; and the weights segment an image through
    // `pvmap segment --weights`.
    let dir = tempfile::tempdir().unwrap();
    let (sequence, run) = mapped_synthetic_run(dir.path(), 40);
    let r = run.to_str().unwrap();
    let out = dir.path().join("w/adapted.bpk");
    let o = out.to_str().unwrap();
    let common = ["--input-size", "129", "--held-out-every", "2", "--out", o];
    let mut args = vec!["adapt", r, "--epochs", "1,1,1"];
    args.extend_from_slice(&common);
    let (ok, stdout, stderr) = pvmap(&args);
    assert!(ok, "{stdout}\n{stderr}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("w/adapted.report.json")).unwrap())
            .unwrap();
    for branch in ["teacher", "pixel", "voxel", "fused"] {
        let a = report["held_out_target_agreement"][branch].as_f64();
        assert!(
            a.is_some_and(|a| (0.0..=1.0).contains(&a)),
            "{branch}: {report}"
        );
    }
    assert_eq!(report["epochs"].as_array().unwrap().len(), 3, "{report}");
    // The same seed makes the same network: a second run reports the same losses and agreements.
    let again = dir.path().join("again/adapted.bpk");
    let mut args = vec!["adapt", r, "--epochs", "1,1,1"];
    args.extend_from_slice(&common[..4]);
    args.extend_from_slice(&["--out", again.to_str().unwrap()]);
    let (ok, stdout, stderr) = pvmap(&args);
    assert!(ok, "{stdout}\n{stderr}");
    let second: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.path().join("again/adapted.report.json")).unwrap(),
    )
    .unwrap();
    let figures = |r: &serde_json::Value| -> Vec<(f64, Option<f64>)> {
        r["epochs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| {
                (
                    e["mean_loss"].as_f64().unwrap(),
                    e["held_out_agreement"].as_f64(),
                )
            })
            .collect()
    };
    assert_eq!(figures(&report), figures(&second));
    let card = std::fs::read_to_string(dir.path().join("w/adapted.toml")).unwrap();
    assert!(
        card.contains("trunk = \"ade20k\"") && card.contains("run"),
        "{card}"
    );
    let mut args = vec!["adapt", r, "--epochs", "1,1,2", "--resume"];
    args.extend_from_slice(&common);
    let (ok, stdout, stderr) = pvmap(&args);
    assert!(ok, "{stdout}\n{stderr}");
    assert!(
        stdout.contains("fusion epoch 2") && !stdout.contains("pixel epoch 1"),
        "{stdout}"
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (ok, _, stderr) = pvmap(&["adapt", empty.to_str().unwrap(), "--out", o]);
    assert!(
        !ok && stderr.contains("no map.pvmap") && stderr.contains("empty"),
        "{stderr}"
    );
    let image = std::fs::read_dir(sequence.join("rgb"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let seg = dir.path().join("seg");
    let (ok, stdout, stderr) = pvmap(&[
        "segment",
        "--segmenter",
        "pvnet",
        "--weights",
        o,
        image.to_str().unwrap(),
        "--out",
        seg.to_str().unwrap(),
    ]);
    assert!(ok, "{stdout}\n{stderr}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(seg.join("segment.json")).unwrap()).unwrap();
    assert_eq!(json["segmenter"], "pvnet-real", "{json}");
}

/// `pvmap targets` on a mapped synthetic sequence (oracle labels with their error model): each
/// keyframe gets a target image whose kept pixels agree with the renderer's ground-truth labels
/// more often than the oracle's own keyframe labels do (the run's 2D pixel accuracy: the map's
/// consensus beats a single view) and on ≥ 90 %, most pixels with depth are kept, and a run
/// folder without a map is an error naming the file.
#[test]
fn pvmap_targets_projects_the_maps_labels_into_its_keyframes() {
    let dir = tempfile::tempdir().unwrap();
    let (sequence, run) = mapped_synthetic_run(dir.path(), 60);
    let r = run.to_str().unwrap();
    let (ok, stdout, stderr) = pvmap(&["targets", r, "--no-teacher"]);
    assert!(ok, "{stdout}\n{stderr}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("targets/targets.json")).unwrap()).unwrap();
    let keyframes = json["per_keyframe"].as_array().unwrap();
    assert!(keyframes.len() >= 2, "{json}");
    assert!(
        json["kept_share_of_depth_pixels"].as_f64().unwrap() > 0.5,
        "{json}"
    );
    // The frame's label image, by its colour image's name in rgb.txt.
    let names: Vec<String> = std::fs::read_to_string(sequence.join("rgb.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            l.split_whitespace()
                .nth(1)
                .unwrap()
                .trim_start_matches("rgb/")
                .to_string()
        })
        .collect();
    let (mut agree, mut kept) = (0usize, 0usize);
    for k in keyframes {
        let frame = k["frame"].as_u64().unwrap() as usize;
        let targets = pvmap::core::io::images::read_labels(
            run.join(format!("targets/{frame:06}.targets.png")),
        )
        .unwrap();
        let truth =
            pvmap::core::io::images::read_labels(sequence.join("labels").join(&names[frame]))
                .unwrap();
        for (&t, &g) in targets.as_slice().iter().zip(truth.as_slice()) {
            if t != 0 && g != 0 {
                kept += 1;
                agree += usize::from(t == g);
            }
        }
    }
    let share = agree as f64 / kept as f64;
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    let single = report["segmentation"]["scores_2d"]["pixel_accuracy"]
        .as_f64()
        .unwrap();
    assert!(
        share >= 0.9 && share > single,
        "targets agree with the ground truth on {share}, the keyframes' own labels on {single}"
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (ok, _, stderr) = pvmap(&["targets", empty.to_str().unwrap(), "--no-teacher"]);
    assert!(!ok && stderr.contains("map.pvmap"), "{stderr}");
}
