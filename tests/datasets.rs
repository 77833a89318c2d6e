//! SUN RGB-D and NYUv2 readers on real frames (`tests/data/sunrgbd_mini`, `tests/data/nyuv2_mini`;
//! see `tests/data/SOURCES.md`), and their errors on broken copies.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use pvmap::core::io::images::read_depth_raw;
use pvmap::core::is_valid_depth;
use pvmap::pvnet::dataset::{load_frames, LabelledRgbdDataset, LoadOptions, NyuV2, SunRgbd};
use pvmap::pvnet::PvNetError;
use pvmap::semantics::LabelSet;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// Copies a fixture folder into a temporary one for breaking.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn sun_rgbd_frame_reads_with_metric_depth_intrinsics_and_labels() {
    // Expect: two frame folders; the real Kinect frame's depth decodes to indoor metres
    // (median 1–8 m; the undecoded values would read as ~21 m), K as written, labels in range.
    let sun = SunRgbd::open(data("sunrgbd_mini")).unwrap();
    assert_eq!(sun.len(), 2);
    assert_eq!(sun.label_set().len(), 38);
    let f = sun.load(0).unwrap();
    assert_eq!(f.name, "kv1/frame_a");
    assert_eq!((f.frame.width(), f.frame.height()), (640, 480));
    assert!((f.camera.fx - 518.857901).abs() < 1e-9 && (f.camera.cy - 208.736166).abs() < 1e-9);
    let mut valid: Vec<f32> = f
        .frame
        .depth_m
        .as_slice()
        .iter()
        .copied()
        .filter(|&d| is_valid_depth(d))
        .collect();
    valid.sort_by(f32::total_cmp);
    let median = valid[valid.len() / 2];
    assert!((1.0..8.0).contains(&median), "median depth {median} m");
    // The raw value of one pixel, decoded by hand: 3-bit right rotation, millimetres.
    let raw = read_depth_raw(data("sunrgbd_mini/kv1/frame_a/depth/0000001.png")).unwrap();
    let i = raw.as_slice().iter().position(|&v| v != 0).unwrap();
    let v = u32::from(raw.as_slice()[i]);
    let by_hand = (((v >> 3) | (v << 13)) & 0xFFFF) as f32 / 1000.0;
    assert_eq!(f.frame.depth_m.as_slice()[i], by_hand);
    assert!((0.81..0.82).contains(&f.valid_depth_fraction()));
    assert!(f.labels.as_slice().contains(&1));
}

#[test]
fn frames_with_mostly_invalid_depth_are_left_out_and_counted() {
    // Expect: frame_b (19 % valid depth) is left out with its fraction; frame_a kept.
    let sun = SunRgbd::open(data("sunrgbd_mini")).unwrap();
    let loaded = load_frames(&sun, &LoadOptions::default()).unwrap();
    assert_eq!(loaded.frames.len(), 1);
    assert_eq!(loaded.frames[0].name, "kv1/frame_a");
    assert_eq!(loaded.invalid_depth.len(), 1);
    let (name, fraction) = &loaded.invalid_depth[0];
    assert_eq!(name, "kv1/frame_b");
    assert!((0.19..0.20).contains(fraction), "{fraction}");
    // A lower threshold keeps both.
    let all = load_frames(
        &sun,
        &LoadOptions {
            min_valid_depth: 0.1,
            ..LoadOptions::default()
        },
    )
    .unwrap();
    assert_eq!(all.frames.len(), 2);
}

#[test]
fn nyuv2_layout_reads_real_labels_and_lists_incomplete_frames() {
    // Expect: one complete frame (the real NYUv2 40-class labels), 0002 listed as incomplete,
    // camera.toml's intrinsics and depth factor used.
    let nyu = NyuV2::open(data("nyuv2_mini"), LabelSet::nyuv2_40()).unwrap();
    assert_eq!(nyu.len(), 1);
    assert_eq!(nyu.incomplete(), ["0002".to_string()]);
    let f = nyu.load(0).unwrap();
    assert_eq!((f.frame.width(), f.frame.height()), (682, 512));
    assert!((f.camera.fx - 552.907951).abs() < 1e-6);
    assert!((f.frame.depth_m.as_slice()[0] - 2.0).abs() < 1e-6);
    let max = *f.labels.as_slice().iter().max().unwrap();
    assert_eq!(max, 40);
    let classes = f
        .labels
        .as_slice()
        .iter()
        .collect::<std::collections::BTreeSet<_>>();
    assert!(
        classes.len() > 5,
        "a real frame has many classes: {classes:?}"
    );
}

#[test]
fn broken_dataset_files_are_errors_naming_the_file() {
    // Expect: each fault gives a Dataset/Input error naming the file; skip_unreadable lists it.
    let dir = tempfile::tempdir().unwrap();
    let sun_root = dir.path().join("sun");
    copy_tree(&data("sunrgbd_mini"), &sun_root);
    let frame_a = sun_root.join("kv1/frame_a");

    std::fs::write(
        frame_a.join("intrinsics.txt"),
        "518 0 284\n0 519 208\n0 0\n",
    )
    .unwrap();
    let err = SunRgbd::open(&sun_root).unwrap().load(0).unwrap_err();
    assert!(
        matches!(&err, PvNetError::Dataset { path, .. } if path.ends_with("intrinsics.txt")),
        "{err}"
    );
    assert!(err.to_string().contains("8 numbers"), "{err}");
    std::fs::copy(
        data("sunrgbd_mini/kv1/frame_a/intrinsics.txt"),
        frame_a.join("intrinsics.txt"),
    )
    .unwrap();

    // Depth of another size than the colour image.
    std::fs::copy(
        data("sunrgbd_mini/kv1/frame_b/depth/0000002.png"),
        frame_a.join("depth/0000001.png"),
    )
    .unwrap();
    let err = SunRgbd::open(&sun_root)
        .unwrap()
        .load(0)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("0000001.png") && err.contains("160x120"),
        "{err}"
    );

    // A truncated colour JPEG: an error naming it; skipped and listed when asked.
    let jpg = frame_a.join("image/0000001.jpg");
    let bytes = std::fs::read(&jpg).unwrap();
    std::fs::write(&jpg, &bytes[..bytes.len() / 3]).unwrap();
    let sun = SunRgbd::open(&sun_root).unwrap();
    let err = load_frames(&sun, &LoadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("0000001.jpg"), "{err}");
    let loaded = load_frames(
        &sun,
        &LoadOptions {
            min_valid_depth: 0.0,
            skip_unreadable: true,
        },
    )
    .unwrap();
    assert_eq!(loaded.unreadable.len(), 1);
    assert_eq!(loaded.frames.len(), 1);

    // No frame folder at all.
    let err = SunRgbd::open(dir.path().join("sun/kv1/frame_b/image")).unwrap_err();
    assert!(
        err.to_string().contains("no SUN RGB-D frame folder"),
        "{err}"
    );

    // NYUv2 labels outside the label set: 40-class ids read as NYUv2-13.
    let nyu_root = dir.path().join("nyu");
    copy_tree(&data("nyuv2_mini"), &nyu_root);
    let err = NyuV2::open(&nyu_root, LabelSet::nyuv2_13())
        .unwrap_err()
        .to_string();
    assert!(err.contains("semantic_13"), "{err}");
    std::fs::rename(nyu_root.join("semantic_40"), nyu_root.join("labels")).unwrap();
    let err = NyuV2::open(&nyu_root, LabelSet::nyuv2_13())
        .unwrap()
        .load(0)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("0001.png") && err.contains("outside the 14 classes"),
        "{err}"
    );
}
