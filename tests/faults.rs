//! Fault injection on sequences: each test breaks one thing in a copy of a short synthetic
//! TUM sequence (rgb.txt + depth.txt, no associations.txt) and runs `pvmap map` on it. Each
//! expects the run to finish, the report to count and name what was skipped or lost, and the
//! trajectory and map files to be valid and still accurate.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::pvmap;
use pvmap::core::{RgbdFrame, Sequence, SequenceOptions, Trajectory};
use pvmap::map::SemanticVoxelMap;
use pvmap::pipeline::{Event, Pipeline, PipelineConfig};
use pvmap::semantics::{LabelSet, OracleConfig, OracleSegmenter};
use pvmap::sim::{synthesize, SynthConfig};
use serde_json::Value;

const FRAMES: usize = 120;

/// The clean sequence, rendered once per test binary.
fn base() -> &'static Path {
    static BASE: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, path) = BASE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("base");
        let config = SynthConfig {
            frames: FRAMES,
            gt_cloud_spacing_m: None,
            ..SynthConfig::default()
        };
        synthesize(&config, &path, &mut |_, _| {}).unwrap();
        (dir, path)
    });
    path
}

/// A copy of the base sequence to break: images hard-linked (a fault replaces a file, never
/// writes through the link), text files copied, associations.txt left out so that rgb.txt and
/// depth.txt are read.
struct Faulty {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl Faulty {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("seq");
        let base = base();
        for sub in ["rgb", "depth", "labels"] {
            std::fs::create_dir_all(root.join(sub)).unwrap();
            for entry in std::fs::read_dir(base.join(sub)).unwrap() {
                let entry = entry.unwrap();
                std::fs::hard_link(entry.path(), root.join(sub).join(entry.file_name())).unwrap();
            }
        }
        for file in [
            "rgb.txt",
            "depth.txt",
            "groundtruth.txt",
            "camera.toml",
            "labels.tsv",
        ] {
            std::fs::copy(base.join(file), root.join(file)).unwrap();
        }
        Self { _dir: dir, root }
    }

    /// The data lines of a list (comments dropped), in order: line i is frame i.
    fn lines(&self, list: &str) -> Vec<String> {
        std::fs::read_to_string(self.root.join(list))
            .unwrap()
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(str::to_string)
            .collect()
    }

    fn write_lines(&self, list: &str, lines: &[String]) {
        std::fs::write(self.root.join(list), lines.join("\n") + "\n").unwrap();
    }

    /// The image file of frame `i` in `rgb.txt` or `depth.txt`.
    fn image(&self, list: &str, i: usize) -> PathBuf {
        let line = &self.lines(list)[i];
        self.root.join(line.split_whitespace().nth(1).unwrap())
    }

    /// Replaces a file (breaking the hard link) with `bytes`.
    fn replace(&self, path: &Path, bytes: &[u8]) {
        std::fs::remove_file(path).unwrap();
        std::fs::write(path, bytes).unwrap();
    }

    fn replace_depth(&self, i: usize, image: image::DynamicImage) {
        let path = self.image("depth.txt", i);
        std::fs::remove_file(&path).unwrap();
        image.save(&path).unwrap();
    }

    /// Runs `pvmap map` (oracle segmenter) and checks the outputs are valid; returns the report.
    fn map(&self, extra: &[&str]) -> Run {
        let out = self.root.parent().unwrap().join("out");
        let mut args = vec![
            "map",
            self.root.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (ok, stdout, stderr) = pvmap(&args);
        assert!(ok, "pvmap map failed:\n{stdout}\n{stderr}");
        let report: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        // The outputs read back: a trajectory with increasing timestamps, a loadable map.
        let trajectory = Trajectory::read_tum(out.join("trajectory.tum")).unwrap();
        let tracked = report["summary"]["tracked"].as_u64().unwrap() as usize;
        assert_eq!(trajectory.len(), tracked, "one pose per tracked frame");
        let map = SemanticVoxelMap::load(out.join("map.pvmap")).unwrap();
        assert!(map.voxel_count() > 10_000, "{} voxels", map.voxel_count());
        pvmap::core::read_ply(out.join("map.ply")).unwrap();
        // One line per fault for RELIABILITY.md (`cargo test --test faults -- --nocapture`).
        let s = &report["summary"];
        eprintln!(
            "fault {}: frames {} tracked {} lost {} skipped frames {} entries {} \
             relocalisations {} ATE {:.2} cm voxels {}",
            std::thread::current().name().unwrap_or("?"),
            s["frames"],
            s["tracked"],
            s["lost"],
            s["skipped_frames"],
            s["skipped_entries"],
            report["tracking"]["relocalisations"],
            s["ate_rmse_m"].as_f64().unwrap_or(f64::NAN) * 100.0,
            map.voxel_count()
        );
        Run { report, stderr }
    }
}

struct Run {
    report: Value,
    stderr: String,
}

impl Run {
    fn summary(&self, key: &str) -> u64 {
        self.report["summary"][key].as_u64().unwrap()
    }

    fn ate_m(&self) -> f64 {
        self.report["summary"]["ate_rmse_m"].as_f64().unwrap()
    }

    /// The report's `skipped` (frames that failed to load) as text.
    fn skipped(&self) -> String {
        self.report["skipped"].to_string()
    }

    /// The report's `skipped_entries` (list lines left out) as text.
    fn entries(&self) -> String {
        self.report["skipped_entries"].to_string()
    }

    fn lost(&self) -> &Vec<Value> {
        self.report["lost_frames"].as_array().unwrap()
    }
}

fn png_of(path: &Path) -> String {
    path.file_name().unwrap().to_string_lossy().into_owned()
}

/// The untouched copy maps every frame with nothing skipped (the other tests' reference).
#[test]
fn clean_sequence_has_nothing_to_report() {
    let run = Faulty::new().map(&[]);
    assert_eq!(run.summary("frames"), FRAMES as u64);
    assert_eq!(run.summary("skipped_frames"), 0);
    assert_eq!(run.summary("skipped_entries"), 0);
    assert!(run.lost().is_empty(), "{:?}", run.lost());
    assert!(run.ate_m() < 0.02, "ATE {}", run.ate_m());
}

/// A colour PNG cut in half mid-sequence: that frame is skipped and named, the rest mapped.
#[test]
fn truncated_png_mid_sequence() {
    let s = Faulty::new();
    let rgb = s.image("rgb.txt", 40);
    let bytes = std::fs::read(&rgb).unwrap();
    s.replace(&rgb, &bytes[..bytes.len() / 2]);
    let run = s.map(&[]);
    assert_eq!(run.summary("skipped_frames"), 1);
    assert!(run.skipped().contains(&png_of(&rgb)), "{}", run.skipped());
    assert_eq!(run.summary("frames"), FRAMES as u64 - 1);
    assert!(run.ate_m() < 0.02, "ATE {}", run.ate_m());
}

/// A zero-byte depth PNG: skipped and named.
#[test]
fn zero_byte_png() {
    let s = Faulty::new();
    let depth = s.image("depth.txt", 50);
    s.replace(&depth, b"");
    let run = s.map(&[]);
    assert_eq!(run.summary("skipped_frames"), 1);
    assert!(run.skipped().contains(&png_of(&depth)), "{}", run.skipped());
}

/// An image the list names but that is gone: the entry is left out, naming the list and line;
/// with --strict the run refuses to start and says the same.
#[test]
fn missing_file() {
    let s = Faulty::new();
    let rgb = s.image("rgb.txt", 30);
    std::fs::remove_file(&rgb).unwrap();
    let run = s.map(&[]);
    assert_eq!(run.summary("skipped_entries"), 1);
    let entries = run.entries();
    assert!(
        entries.contains("rgb.txt") && entries.contains(&png_of(&rgb)),
        "{entries}"
    );
    assert_eq!(run.summary("frames"), FRAMES as u64 - 1);
    assert!(run.stderr.contains("left out"), "{}", run.stderr);

    let out = s.root.parent().unwrap().join("strict");
    let (ok, _, stderr) = pvmap(&[
        "map",
        s.root.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--strict",
    ]);
    assert!(!ok);
    assert!(
        stderr.contains(&png_of(&rgb)) && stderr.contains("rgb.txt"),
        "{stderr}"
    );
}

/// A depth image of the wrong size, and one of the wrong bit depth: both skipped, each named
/// with what is wrong.
#[test]
fn depth_of_wrong_size_and_bit_depth() {
    let s = Faulty::new();
    s.replace_depth(
        20,
        image::DynamicImage::ImageLuma16(image::ImageBuffer::new(320, 240)),
    );
    s.replace_depth(
        21,
        image::DynamicImage::ImageLuma8(image::ImageBuffer::from_pixel(640, 480, image::Luma([9]))),
    );
    let run = s.map(&[]);
    assert_eq!(run.summary("skipped_frames"), 2, "{}", run.skipped());
    let skipped = run.skipped();
    assert!(
        skipped.contains(&png_of(&s.image("depth.txt", 20))),
        "{skipped}"
    );
    assert!(
        skipped.contains(&png_of(&s.image("depth.txt", 21))),
        "{skipped}"
    );
    assert!(skipped.contains("320"), "{skipped}");
    assert!(run.ate_m() < 0.02, "ATE {}", run.ate_m());
}

/// Three frames of all-zero depth (a sensor dropout) and one black colour frame: those frames
/// are lost, reported with their reason, and tracking recovers afterwards.
#[test]
fn zero_depth_and_black_frames() {
    let s = Faulty::new();
    for i in 60..63 {
        s.replace_depth(
            i,
            image::DynamicImage::ImageLuma16(image::ImageBuffer::new(640, 480)),
        );
    }
    let rgb = s.image("rgb.txt", 90);
    std::fs::remove_file(&rgb).unwrap();
    image::RgbImage::new(640, 480).save(&rgb).unwrap();
    let run = s.map(&[]);
    assert_eq!(run.summary("frames"), FRAMES as u64);
    let lost = run.lost();
    let first: Vec<u64> = lost
        .iter()
        .map(|r| r["first_frame"].as_u64().unwrap())
        .collect();
    assert!(first.contains(&60) && first.contains(&90), "{lost:?}");
    assert!(
        lost.iter()
            .any(|r| r["reason"].as_str().unwrap().contains("depth")),
        "{lost:?}"
    );
    // Frames 60–62 and 90 lost, every other one tracked (possibly by relocalisation).
    assert!(run.summary("tracked") >= FRAMES as u64 - 6, "{lost:?}");
    assert!(run.ate_m() < 0.02, "ATE {}", run.ate_m());
}

/// A duplicated line and two swapped lines in rgb.txt: the second copy and the line that goes
/// back in time are left out, named by line; the frames around them are mapped.
#[test]
fn duplicated_and_out_of_order_timestamps() {
    let s = Faulty::new();
    let mut rgb = s.lines("rgb.txt");
    rgb.insert(81, rgb[80].clone());
    rgb.swap(101, 102);
    s.write_lines("rgb.txt", &rgb);
    let run = s.map(&[]);
    assert_eq!(run.summary("skipped_entries"), 2, "{}", run.entries());
    let entries = run.report["skipped_entries"].as_array().unwrap();
    assert!(entries
        .iter()
        .all(|e| e["file"].as_str().unwrap().ends_with("rgb.txt")));
    assert!(entries
        .iter()
        .all(|e| e["reason"].as_str().unwrap().contains("timestamp")));
    // The duplicate adds nothing; of the swapped pair, the later line stays and its
    // depth's partner is unpaired: one frame fewer.
    assert_eq!(run.summary("frames"), FRAMES as u64 - 1);
    assert!(run.ate_m() < 0.02, "ATE {}", run.ate_m());
}

/// The clock jumps 5 s ahead at frame 60 (images continuous): every frame is still tracked.
#[test]
fn time_gap_of_several_seconds() {
    let s = Faulty::new();
    let shift = |lines: Vec<String>, from_s: f64| -> Vec<String> {
        lines
            .into_iter()
            .map(|l| {
                let (t, rest) = l.split_once(' ').unwrap();
                let t: f64 = t.parse().unwrap();
                let t = if t >= from_s { t + 5.0 } else { t };
                format!("{t:.6} {rest}")
            })
            .collect()
    };
    let from_s: f64 = s.lines("rgb.txt")[60]
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();
    for list in ["rgb.txt", "depth.txt", "groundtruth.txt"] {
        let lines = shift(s.lines(list), from_s - 1e-4);
        s.write_lines(list, &lines);
    }
    let run = s.map(&[]);
    assert_eq!(run.summary("frames"), FRAMES as u64);
    assert_eq!(run.summary("tracked"), FRAMES as u64, "{:?}", run.lost());
    assert!(run.ate_m() < 0.02, "ATE {}", run.ate_m());
}

/// A kidnapped camera: after frame 99 the images jump back to frame 20's view (timestamps
/// continue); the system relocalises against its old keyframes and the map stays consistent.
#[test]
fn kidnapped_camera() {
    let s = Faulty::new();
    let (rgb, depth) = (s.lines("rgb.txt"), s.lines("depth.txt"));
    let gt = Trajectory::read_tum(s.root.join("groundtruth.txt")).unwrap();
    let stamp = |l: &str| -> f64 { l.split_whitespace().next().unwrap().parse().unwrap() };
    let file = |l: &str| l.split_whitespace().nth(1).unwrap().to_string();
    let period = stamp(&rgb[1]) - stamp(&rgb[0]);
    let order: Vec<usize> = (0..100).chain(20..60).collect();
    let (mut rgb_out, mut depth_out, mut gt_out) = (Vec::new(), Vec::new(), Vec::new());
    for (k, &i) in order.iter().enumerate() {
        let t = stamp(&rgb[0]) + k as f64 * period;
        rgb_out.push(format!("{t:.6} {}", file(&rgb[i])));
        depth_out.push(format!("{t:.6} {}", file(&depth[i])));
        let pose = gt.interpolate(stamp(&rgb[i]), 0.02).unwrap();
        let q = pose.rotation.into_inner().coords;
        let p = pose.translation.vector;
        gt_out.push(format!(
            "{t:.6} {} {} {} {} {} {} {}",
            p.x, p.y, p.z, q.x, q.y, q.z, q.w
        ));
    }
    s.write_lines("rgb.txt", &rgb_out);
    s.write_lines("depth.txt", &depth_out);
    s.write_lines("groundtruth.txt", &gt_out);
    let run = s.map(&[]);
    assert_eq!(run.summary("frames"), order.len() as u64);
    let relocalisations = run.report["tracking"]["relocalisations"].as_u64().unwrap();
    assert!(relocalisations >= 1, "{:?}", run.lost());
    assert!(
        run.summary("tracked") >= order.len() as u64 - 5,
        "{:?}",
        run.lost()
    );
    assert!(run.ate_m() < 0.03, "ATE {}", run.ate_m());
}

/// The recording stopped mid-frame: rgb.txt's last line is cut inside the file name (no
/// newline) and the depth PNG before it is half written. The cut line is left out naming
/// rgb.txt, the half PNG skipped naming the file, and every whole frame mapped.
#[test]
fn sequence_ends_mid_frame() {
    let s = Faulty::new();
    let mut rgb = s.lines("rgb.txt");
    let last = rgb.pop().unwrap();
    let text = rgb.join("\n") + "\n" + &last[..last.len() - 7];
    std::fs::write(s.root.join("rgb.txt"), text).unwrap();
    let depth = s.image("depth.txt", FRAMES - 2);
    let bytes = std::fs::read(&depth).unwrap();
    s.replace(&depth, &bytes[..bytes.len() * 2 / 3]);
    let run = s.map(&[]);
    assert_eq!(run.summary("frames"), FRAMES as u64 - 2);
    let entries = run.entries();
    assert!(
        entries.contains("rgb.txt") && entries.contains("file not found"),
        "{entries}"
    );
    assert!(run.skipped().contains(&png_of(&depth)), "{}", run.skipped());
}

/// Through the embedding API: frames whose depth is all NaN (or all zero) are lost with a
/// reason, never an error or a panic; the frames after them are tracked and the output is valid.
#[test]
fn nan_and_zero_depth_frames_through_the_api() {
    let sequence = Sequence::open(base(), &SequenceOptions::default()).unwrap();
    let oracle = OracleSegmenter::new(
        LabelSet::sun_rgbd_37(),
        OracleConfig::default(),
        Box::new(|_: &RgbdFrame| None),
    );
    let mut pipeline = Pipeline::new(
        *sequence.camera(),
        PipelineConfig::default(),
        Box::new(oracle),
    )
    .unwrap();
    let mut lost = Vec::new();
    for i in 0..60 {
        let mut frame = sequence.load_frame(i).unwrap();
        if (30..32).contains(&i) {
            let value = if i == 30 { f32::NAN } else { 0.0 };
            frame.depth_m.as_mut_slice().fill(value);
        }
        for event in pipeline.push(frame).unwrap() {
            if let Event::Lost { frame, reason } = event {
                lost.push((frame, reason));
            }
        }
        // The tracker says why it is lost while it is, and nothing once it tracks again.
        let now = pipeline.slam().lost_reason();
        if (30..32).contains(&i) {
            assert_eq!(now, Some(&pvmap::slam::LostReason::NoDepth), "frame {i}");
        } else {
            assert_eq!(now, None, "frame {i}");
        }
    }
    let lost_frames: Vec<usize> = lost.iter().map(|(f, _)| f.0).collect();
    assert_eq!(lost_frames, vec![30, 31], "{lost:?}");
    let output = pipeline.finish().unwrap();
    assert_eq!(output.trajectory.len(), 58);
    for p in output.trajectory.poses() {
        assert!(p
            .world_from_camera
            .to_homogeneous()
            .iter()
            .all(|v| v.is_finite()));
    }
}
