//! Resume after a kill: `pvmap map --checkpoint-every 30` is killed (SIGKILL) once its
//! checkpoint has passed frame 60; `--resume` finishes the run. Expected: every frame in the
//! report and the trajectory once, the accuracy of an uninterrupted run, a valid map.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use pvmap::core::Trajectory;
use pvmap::map::SemanticVoxelMap;
use pvmap::sim::{synthesize, SynthConfig};
use serde_json::Value;

const FRAMES: usize = 150;

fn pvmap_map(sequence: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pvmap"));
    c.args([
        "map",
        sequence.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
    .args(extra)
    .stdout(Stdio::null())
    .stderr(Stdio::piped());
    c
}

/// The built-in living room, FRAMES frames, without a ground-truth cloud, in `dir/seq`.
fn synthetic_sequence(dir: &Path) -> std::path::PathBuf {
    let sequence = dir.join("seq");
    let config = SynthConfig {
        frames: FRAMES,
        gt_cloud_spacing_m: None,
        ..SynthConfig::default()
    };
    synthesize(&config, &sequence, &mut |_, _| {}).unwrap();
    sequence
}

fn report(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// Killed after its second checkpoint and resumed: 150 frames tracked once each, ATE within
/// 1 cm of the uninterrupted run's and under 2 cm, the map close in size to the reference.
#[test]
fn a_killed_run_resumes_from_its_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = synthetic_sequence(dir.path());

    let reference = dir.path().join("reference");
    let out = pvmap_map(&sequence, &reference, &["--checkpoint-every", "0"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let run = dir.path().join("run");
    let mut child = pvmap_map(&sequence, &run, &["--checkpoint-every", "30"])
        .spawn()
        .unwrap();
    let index = run.join("checkpoint/checkpoint.json");
    let start = Instant::now();
    let killed_at = loop {
        assert!(start.elapsed() < Duration::from_secs(300), "no checkpoint");
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run finished ({status}) before it could be killed");
        }
        if let Ok(text) = std::fs::read_to_string(&index) {
            let c: Value = serde_json::from_str(&text).unwrap();
            let frames = c["frames_pushed"].as_u64().unwrap();
            if frames >= 60 {
                child.kill().unwrap();
                child.wait().unwrap();
                break frames;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    assert!(
        !run.join("report.json").exists(),
        "killed before writing outputs"
    );

    let out = pvmap_map(&sequence, &run, &["--checkpoint-every", "30", "--resume"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resuming at frame"), "{stderr}");

    let (a, b) = (report(&reference), report(&run));
    assert_eq!(b["summary"]["frames"].as_u64(), Some(FRAMES as u64), "{b}");
    assert_eq!(b["summary"]["tracked"].as_u64(), Some(FRAMES as u64), "{b}");
    let trajectory = Trajectory::read_tum(run.join("trajectory.tum")).unwrap();
    assert_eq!(trajectory.len(), FRAMES);
    let (ate_a, ate_b) = (
        a["summary"]["ate_rmse_m"].as_f64().unwrap(),
        b["summary"]["ate_rmse_m"].as_f64().unwrap(),
    );
    assert!(
        ate_b < 0.02 && ate_b < ate_a + 0.01,
        "ATE {ate_b} vs {ate_a}"
    );
    let (map_a, map_b) = (
        SemanticVoxelMap::load(reference.join("map.pvmap")).unwrap(),
        SemanticVoxelMap::load(run.join("map.pvmap")).unwrap(),
    );
    let ratio = map_b.voxel_count() as f64 / map_a.voxel_count() as f64;
    assert!((0.95..1.1).contains(&ratio), "voxels {ratio}");
    eprintln!(
        "resume: killed after the checkpoint at {killed_at} frames; resumed run: {} frames, \
         ATE {:.2} cm (uninterrupted {:.2} cm), voxels {} vs {}",
        b["summary"]["frames"],
        ate_b * 100.0,
        ate_a * 100.0,
        map_b.voxel_count(),
        map_a.voxel_count()
    );
}

/// The same through `pvmap::run` alone: a run stopped by its stop flag after its checkpoint
/// at frame ≥ 60 is dropped unwritten; a second `Runner` resumes from the checkpoint.
/// Expected: 150 frames, each once in the trajectory, tracked, ATE under 2 cm, the stop and
/// the resume in the report's notes, and a typed resume state in checkpoint.json.
#[test]
fn a_stopped_run_resumes_through_the_library() {
    use pvmap::core::{Sequence, SequenceOptions};
    use pvmap::run::{CheckpointPolicy, RunOptions, RunReport, Runner};
    use pvmap::semantics::{FnSegmenter, LabelSet, ProbabilityImage};
    use std::sync::atomic::Ordering;

    let dir = tempfile::tempdir().unwrap();
    let sequence = synthetic_sequence(dir.path());
    let segmenter = || {
        let labels = LabelSet::sun_rgbd_37();
        let classes = labels.len();
        Box::new(FnSegmenter::new(
            "uniform",
            labels,
            move |f: &pvmap::core::RgbdFrame, _: &_| {
                ProbabilityImage::uniform(f.width(), f.height(), classes)
            },
        ))
    };
    let open = || Sequence::open(&sequence, &SequenceOptions::default()).unwrap();
    let out = dir.path().join("run");
    let options = |resume| RunOptions {
        checkpoints: CheckpointPolicy::every(out.join("checkpoint"), 30),
        resume,
        ..RunOptions::default()
    };

    let runner = Runner::new(open(), segmenter(), options(false)).unwrap();
    let stop = runner.stop_flag();
    let index = out.join("checkpoint/checkpoint.json");
    let stopped = runner
        .run(|_| {
            let pushed = std::fs::read_to_string(&index)
                .ok()
                .and_then(|t| serde_json::from_str::<Value>(&t).ok())
                .and_then(|c| c["frames_pushed"].as_u64());
            if pushed.is_some_and(|f| f >= 60) {
                stop.store(true, Ordering::SeqCst);
            }
        })
        .unwrap();
    assert!(stopped.interrupted);
    assert!(stopped.output.stats.slam.frames < FRAMES);
    drop(stopped);
    let checkpoint: Value =
        serde_json::from_str(&std::fs::read_to_string(&index).unwrap()).unwrap();
    let at = checkpoint["run"]["sequence_index"].as_u64().unwrap();
    assert!(at >= 59, "{checkpoint}");

    let runner = Runner::new(open(), segmenter(), options(true)).unwrap();
    assert_eq!(runner.first_frame().0 as u64, at);
    let report: RunReport = runner.run(|_| {}).unwrap().write(&out).unwrap();
    assert_eq!(report.summary.frames, FRAMES, "{report:?}");
    assert_eq!(report.summary.tracked, FRAMES);
    assert!(report.notes.iter().any(|n| n.starts_with("resumed from")));
    let ate = report.summary.ate_rmse_m.unwrap();
    assert!(ate < 0.02, "ATE {ate}");
    let trajectory = Trajectory::read_tum(out.join("trajectory.tum")).unwrap();
    assert_eq!(trajectory.len(), FRAMES);
    // report.json reads back into the same typed report.
    let read: RunReport =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    // (serde_json parses floats to within an ulp, not always exactly.)
    assert_eq!(read.summary.frames, report.summary.frames);
    assert_eq!(read.lost_frames, report.lost_frames);
    assert!((read.summary.ate_rmse_m.unwrap() - ate).abs() < 1e-15);
    assert_eq!(read.to_markdown(), report.to_markdown());
    assert!(out.join("report.md").is_file() && out.join("map.png").is_file());
}
