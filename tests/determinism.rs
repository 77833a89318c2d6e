//! Determinism: `pvmap map` on the same sequence and config writes bit-identical trajectory,
//! keyframe and map files on repeated runs and with 1, 2 and 4 worker threads.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use pvmap::sim::{synthesize, SynthConfig};

fn run(sequence: &Path, out: &Path, threads: usize) {
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_pvmap"))
        .args([
            "map",
            sequence.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
}

/// Four runs (1, 2, 2 and 4 threads) give byte-identical trajectory.tum, keyframes.tum,
/// map.pvmap, map.ply and mesh.ply.
#[test]
fn runs_are_bit_identical_across_runs_and_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = dir.path().join("seq");
    let config = SynthConfig {
        frames: 150,
        gt_cloud_spacing_m: None,
        ..SynthConfig::default()
    };
    synthesize(&config, &sequence, &mut |_, _| {}).unwrap();
    let runs = [1, 2, 2, 4];
    for (k, threads) in runs.iter().enumerate() {
        run(&sequence, &dir.path().join(format!("out{k}")), *threads);
    }
    for file in [
        "trajectory.tum",
        "keyframes.tum",
        "map.pvmap",
        "map.ply",
        "mesh.ply",
    ] {
        let first = std::fs::read(dir.path().join("out0").join(file)).unwrap();
        assert!(!first.is_empty(), "{file} is empty");
        for (k, threads) in runs.iter().enumerate().skip(1) {
            let other = std::fs::read(dir.path().join(format!("out{k}")).join(file)).unwrap();
            assert!(
                other == first,
                "{file}: run {k} ({threads} threads) differs from run 0 (1 thread)"
            );
        }
    }
}
