//! Crash safety of saves: a child process saves two different maps over the same file in a
//! loop and is killed (SIGKILL) at seeded random moments; after every kill the file must load
//! and be exactly one of the two maps. Also trajectories (the same atomic writer).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use pvmap::core::{Image, PinholeCamera, RgbdFrame, Se3, StampedPose, Trajectory};
use pvmap::map::{LabelStorage, MapConfig, SemanticVoxelMap};
use pvmap::semantics::ProbabilityImage;

const CHILD_ENV: &str = "PVMAP_CRASH_CHILD_DIR";
const KILLS: usize = 40;

/// A map of a slanted, bumpy surface seen from `shift` metres along x: a few MB in the native
/// format (full distributions), so a save takes long enough to be killed in the middle.
fn map(shift: f64) -> SemanticVoxelMap {
    let (w, h) = (320u32, 240u32);
    let camera = PinholeCamera::new(260.0, 260.0, 159.5, 119.5, w, h).unwrap();
    let rgb = Image::from_fn(w, h, |x, y| [(x % 256) as u8, (y % 256) as u8, 7]);
    let depth = Image::from_fn(w, h, |x, y| {
        1.0 + 0.004 * x as f32 + 0.1 * ((x as f32 * 0.2).sin() * (y as f32 * 0.15).cos())
    });
    let frame = RgbdFrame::new(0.0, rgb, depth).unwrap();
    let classes = 12;
    let probabilities = ProbabilityImage::new(
        w,
        h,
        classes,
        (0..(w * h) as usize * classes)
            .map(|i| {
                // Pixel i / classes favours one class, changing every 977 pixels.
                if i % classes == (i / classes / 977) % classes {
                    0.7
                } else {
                    0.3 / 11.0
                }
            })
            .collect(),
    )
    .unwrap();
    let mut map = SemanticVoxelMap::new(
        MapConfig {
            storage: LabelStorage::Full,
            voxel_size_m: 0.01,
            pixel_stride: 1,
            ..MapConfig::default()
        },
        classes,
    )
    .unwrap();
    let pose = Se3::translation(shift, 0.0, 0.0);
    map.integrate(
        pvmap::map::ObservationId(0),
        &pose,
        &frame,
        &camera,
        &probabilities,
    )
    .unwrap();
    map
}

fn trajectory(n: usize) -> Trajectory {
    Trajectory::new(
        (0..n)
            .map(|i| StampedPose {
                timestamp_s: i as f64 * 0.033,
                world_from_camera: Se3::translation(i as f64 * 0.01, 0.0, 0.0),
            })
            .collect(),
    )
    .unwrap()
}

/// The child: saves map A, map B, A, B… over `dir/map.pvmap` (and two trajectories over
/// `dir/trajectory.tum`) until killed. Runs only when spawned by the parent test.
#[test]
#[ignore = "run by killed_saves_never_corrupt_the_previous_file in a child process"]
fn crash_child() {
    let Some(dir) = std::env::var_os(CHILD_ENV).map(PathBuf::from) else {
        return;
    };
    let maps = [map(0.0), map(0.05)];
    let trajectories = [trajectory(2000), trajectory(3000)];
    maps[0].save(dir.join("map.pvmap")).unwrap();
    trajectories[0]
        .write_tum(dir.join("trajectory.tum"))
        .unwrap();
    std::fs::write(dir.join("ready"), b"").unwrap();
    for k in 1.. {
        maps[k % 2].save(dir.join("map.pvmap")).unwrap();
        trajectories[k % 2]
            .write_tum(dir.join("trajectory.tum"))
            .unwrap();
    }
}

fn wait_for(path: &Path, limit: Duration) {
    let start = Instant::now();
    while !path.exists() {
        assert!(start.elapsed() < limit, "child never became ready");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// 40 kills at seeded random moments during back-to-back saves: every time, the map file loads
/// and is byte-for-byte one of the two maps, and the trajectory one of the two trajectories.
#[test]
fn killed_saves_never_corrupt_the_previous_file() {
    let maps = [map(0.0).to_bytes(), map(0.05).to_bytes()];
    assert_ne!(maps[0], maps[1]);
    let trajectories = [trajectory(2000), trajectory(3000)];
    let dir = tempfile::tempdir().unwrap();
    let mut rng = pvmap::core::rng::Rng::new(0x5eed);
    let (mut saw_a, mut saw_b) = (0, 0);
    for kill in 0..KILLS {
        let _ = std::fs::remove_file(dir.path().join("ready"));
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["--ignored", "--exact", "crash_child", "--test-threads=1"])
            .env(CHILD_ENV, dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        wait_for(&dir.path().join("ready"), Duration::from_secs(120));
        // Somewhere within the next few saves.
        let delay_us = rng.next_u64() % 150_000;
        std::thread::sleep(Duration::from_micros(delay_us));
        child.kill().unwrap();
        child.wait().unwrap();
        let bytes = std::fs::read(dir.path().join("map.pvmap")).unwrap();
        let loaded = SemanticVoxelMap::from_bytes(&bytes, Path::new("map.pvmap"));
        assert!(
            loaded.is_ok(),
            "kill {kill} after {delay_us} µs: {loaded:?}"
        );
        if bytes == maps[0] {
            saw_a += 1;
        } else if bytes == maps[1] {
            saw_b += 1;
        } else {
            panic!("kill {kill}: the file is neither map");
        }
        let t = Trajectory::read_tum(dir.path().join("trajectory.tum")).unwrap();
        assert!(
            t.len() == trajectories[0].len() || t.len() == trajectories[1].len(),
            "kill {kill}: trajectory of {} poses",
            t.len()
        );
    }
    // A kill during a write leaves that process's temporary file behind: count them.
    let mid_write = std::fs::read_dir(dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.file_name().to_string_lossy().contains(".tmp"))
        })
        .count();
    eprintln!(
        "crash safety: {KILLS} kills ({} B map), {mid_write} mid-write; the file was map A {saw_a} \
         times, map B {saw_b} times, never corrupt",
        maps[0].len()
    );
    // The kills landed at different points of the cycle, not always before the first save.
    assert!(saw_a > 0 && saw_b > 0, "A {saw_a}, B {saw_b}");
}
