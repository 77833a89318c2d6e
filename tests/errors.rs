//! One test per kind of bad input: each is a typed error that names the file (and, for text,
//! the line), never a panic.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::Path;

use pvmap::core::{read_ply, Error, Sequence, SequenceOptions, Trajectory};

const TUM: &str = "rgbd_dataset_freiburg2_desk_pair";

fn open(path: &Path) -> Result<Sequence, Error> {
    Sequence::open(path, &SequenceOptions::default())
}

fn write(path: &Path, text: &str) {
    std::fs::write(path, text).unwrap();
}

fn first_depth(root: &Path) -> std::path::PathBuf {
    root.join("depth/1000.004000.png")
}

/// A non-numeric timestamp names rgb.txt and its line.
#[test]
fn bad_number() {
    let (_g, root) = common::scratch_copy(TUM);
    write(
        &root.join("rgb.txt"),
        "# c\n1000.0 rgb/1000.000000.png\n10x0.1 rgb/1000.033333.png\n",
    );
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::Parse { line: 3, path, .. } if path.ends_with("rgb.txt")),
        "{e}"
    );
    assert!(e.to_string().contains("\"10x0.1\" is not a number"), "{e}");
}

/// A ground-truth line with a missing column names groundtruth.txt and its line.
#[test]
fn missing_column() {
    let (_g, root) = common::scratch_copy(TUM);
    write(
        &root.join("groundtruth.txt"),
        "# gt\n1000.0 0 0 0 0 0 0 1\n1000.1 0 0 0 0 0 1\n",
    );
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::Parse { line: 3, path, .. } if path.ends_with("groundtruth.txt")),
        "{e}"
    );
    assert!(e.to_string().contains("missing column 8 of 8"), "{e}");
}

/// A zero quaternion in ground truth is a parse error, not a NaN pose.
#[test]
fn zero_quaternion() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("gt.txt");
    write(&path, "1 0 0 0 0 0 0 0\n");
    let e = Trajectory::read_tum(&path).unwrap_err();
    assert!(matches!(e, Error::Parse { line: 1, .. }), "{e}");
}

/// An image named in a list but absent names the image, the list and the line.
#[test]
fn missing_image_file() {
    let (_g, root) = common::scratch_copy(TUM);
    std::fs::remove_file(root.join("depth/1000.037000.png")).unwrap();
    let e = open(&root).unwrap_err();
    match &e {
        Error::MissingFile {
            path,
            referenced_by: Some((list, line)),
        } => {
            assert!(path.ends_with("depth/1000.037000.png"));
            assert!(list.ends_with("depth.txt"));
            assert_eq!(*line, 5);
        }
        other => panic!("unexpected {other}"),
    }
    assert!(e.to_string().contains("depth.txt:5"), "{e}");
}

/// A sequence folder that does not exist is a missing file.
#[test]
fn missing_sequence_folder() {
    let e = open(Path::new("/nonexistent/pvmap/sequence")).unwrap_err();
    assert!(matches!(e, Error::MissingFile { .. }), "{e}");
}

/// A PNG cut in half fails to decode, naming the file; the frame before it still loads.
#[test]
fn truncated_png() {
    let (_g, root) = common::scratch_copy(TUM);
    let target = root.join("rgb/1000.033333.png");
    let bytes = std::fs::read(&target).unwrap();
    std::fs::write(&target, &bytes[..bytes.len() / 2]).unwrap();
    let seq = open(&root).unwrap();
    assert!(seq.load_frame(0).is_ok());
    let e = seq.load_frame(1).unwrap_err();
    assert!(
        matches!(&e, Error::Decode { path, .. } if path == &target),
        "{e}"
    );
}

/// Random bytes and an empty file in place of a PNG are decode errors naming the file.
#[test]
fn corrupt_and_empty_png() {
    let (_g, root) = common::scratch_copy(TUM);
    std::fs::write(
        first_depth(&root),
        b"\x89PNG\r\n\x1a\nthis is not really a png",
    )
    .unwrap();
    let seq = open(&root).unwrap();
    let e = seq.load_frame(0).unwrap_err();
    assert!(
        matches!(&e, Error::Decode { path, .. } if path.ends_with("depth/1000.004000.png")),
        "{e}"
    );
    std::fs::write(first_depth(&root), b"").unwrap();
    let e = seq.load_frame(0).unwrap_err();
    assert!(e.to_string().contains("the file is empty"), "{e}");
}

/// An 8-bit depth PNG is refused with the pixel format found.
#[test]
fn depth_not_sixteen_bit() {
    let (_g, root) = common::scratch_copy(TUM);
    image::GrayImage::new(640, 480)
        .save(first_depth(&root))
        .unwrap();
    let e = open(&root).unwrap().load_frame(0).unwrap_err();
    assert!(
        matches!(&e, Error::DepthNotSixteenBit { found, .. } if found == "L8"),
        "{e}"
    );
    assert!(e.to_string().contains("16-bit"), "{e}");
}

/// Colour and depth of different sizes name both files and both sizes.
#[test]
fn colour_depth_size_mismatch() {
    let (_g, root) = common::scratch_copy(TUM);
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(320, 240)
        .save(first_depth(&root))
        .unwrap();
    let e = open(&root).unwrap().load_frame(0).unwrap_err();
    assert!(
        matches!(
            e,
            Error::SizeMismatch {
                depth_width: 320,
                rgb_width: 640,
                ..
            }
        ),
        "{e}"
    );
    assert!(
        e.to_string().contains("640x480") && e.to_string().contains("320x240"),
        "{e}"
    );
}

/// Images of another size than camera.toml says are refused (a preset would be scaled).
#[test]
fn camera_size_mismatch() {
    let (_g, root) = common::scratch_copy(TUM);
    write(
        &root.join("camera.toml"),
        "fx = 260.0\nfy = 260.0\ncx = 159.5\ncy = 119.5\nwidth = 320\nheight = 240\n",
    );
    let e = open(&root).unwrap_err();
    assert!(
        matches!(
            e,
            Error::CameraSizeMismatch {
                camera_width: 320,
                width: 640,
                ..
            }
        ),
        "{e}"
    );
}

/// A camera.toml with a zero focal length, or a syntax error, names the file.
#[test]
fn bad_camera_file() {
    let (_g, root) = common::scratch_copy(TUM);
    write(
        &root.join("camera.toml"),
        "fx = 0.0\nfy = 260.0\ncx = 159.5\ncy = 119.5\nwidth = 640\nheight = 480\n",
    );
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::Format { path, .. } if path.ends_with("camera.toml")),
        "{e}"
    );
    write(&root.join("camera.toml"), "fx = 520.0\nfy = = 260.0\n");
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::Parse { line: 2, path, .. } if path.ends_with("camera.toml")),
        "{e}"
    );
}

/// Lists with only comments give an empty sequence, not an empty success.
#[test]
fn empty_sequence() {
    let (_g, root) = common::scratch_copy(TUM);
    write(&root.join("rgb.txt"), "# color images\n# nothing here\n");
    let e = open(&root).unwrap_err();
    assert!(matches!(e, Error::EmptySequence { .. }), "{e}");
    assert!(e.to_string().contains("rgb.txt lists no images"), "{e}");
}

/// Timestamps that go backwards name the list and line.
#[test]
fn timestamps_out_of_order() {
    let (_g, root) = common::scratch_copy(TUM);
    write(
        &root.join("depth.txt"),
        "1000.037000 depth/1000.037000.png\n1000.004000 depth/1000.004000.png\n",
    );
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::TimestampOrder { line: 2, path, .. } if path.ends_with("depth.txt")),
        "{e}"
    );
}

/// A duplicated timestamp is out of order too.
#[test]
fn duplicated_timestamps() {
    let (_g, root) = common::scratch_copy(TUM);
    write(
        &root.join("rgb.txt"),
        "1000.0 rgb/1000.000000.png\n1000.0 rgb/1000.033333.png\n",
    );
    assert!(matches!(
        open(&root).unwrap_err(),
        Error::TimestampOrder { line: 2, .. }
    ));
}

/// A folder of unrelated files is not a sequence, and the error says what was looked for.
#[test]
fn unknown_layout() {
    let dir = tempfile::tempdir().unwrap();
    write(&dir.path().join("notes.txt"), "hello");
    let e = open(dir.path()).unwrap_err();
    assert!(matches!(e, Error::UnknownLayout { .. }), "{e}");
    assert!(e.to_string().contains("rgb.txt"), "{e}");
}

/// Non-UTF-8 list files are format errors naming the file.
#[test]
fn binary_garbage_list() {
    let (_g, root) = common::scratch_copy(TUM);
    std::fs::write(root.join("rgb.txt"), [0xff, 0xfe, 0x00, 0x41]).unwrap();
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::Format { path, .. } if path.ends_with("rgb.txt")),
        "{e}"
    );
}

/// Redwood folders with unequal colour and depth counts are refused.
#[test]
fn redwood_unpaired_images() {
    let (_g, root) = common::scratch_copy("redwood_5");
    std::fs::remove_file(root.join("rgbd.match")).unwrap();
    std::fs::remove_file(root.join("depth/00004.png")).unwrap();
    let e = open(&root).unwrap_err();
    assert!(
        e.to_string()
            .contains("color/ has 5 images but depth/ has 4"),
        "{e}"
    );
}

/// A truncated .log trajectory names the file.
#[test]
fn truncated_log() {
    let (_g, root) = common::scratch_copy("redwood_5");
    let text = std::fs::read_to_string(root.join("trajectory.log")).unwrap();
    let cut: Vec<&str> = text.lines().take(7).collect();
    write(&root.join("trajectory.log"), &cut.join("\n"));
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::Parse { path, .. } if path.ends_with("trajectory.log")),
        "{e}"
    );
}

/// A 3DMatch colour frame without its depth names the missing depth file.
#[test]
fn threedmatch_missing_depth() {
    let (_g, root) = common::scratch_copy("threedmatch_mini");
    std::fs::remove_file(root.join("seq-01/frame-000001.depth.png")).unwrap();
    let e = open(&root).unwrap_err();
    assert!(
        matches!(&e, Error::MissingFile { path, .. } if path.ends_with("frame-000001.depth.png")),
        "{e}"
    );
}

/// A 3DMatch pose that is not a rigid transform names the pose file.
#[test]
fn threedmatch_bad_pose() {
    let (_g, root) = common::scratch_copy("threedmatch_mini");
    write(
        &root.join("seq-01/frame-000002.pose.txt"),
        "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    );
    let e = open(&root).unwrap_err();
    assert!(e.to_string().contains("frame-000002.pose.txt"), "{e}");
}

/// A truncated PLY names the file.
#[test]
fn truncated_ply() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.ply");
    std::fs::write(&path, b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00\x00").unwrap();
    let e = read_ply(&path).unwrap_err();
    assert!(
        e.to_string().starts_with(&path.display().to_string()),
        "{e}"
    );
}

/// Zero and NaN depths are "no measurement": they back-project to nothing.
#[test]
fn zero_and_nan_depth_are_missing() {
    use pvmap::core::{back_project, BackProjectOptions, CameraPreset, DepthImage};
    let camera = CameraPreset::PrimeSense.camera();
    let mut data = vec![0.0f32; 640 * 480];
    data[7] = f32::NAN;
    data[8] = f32::INFINITY;
    data[9] = 1.0;
    let depth = DepthImage::from_vec(640, 480, data).unwrap();
    let cloud = back_project(&depth, None, &camera, &BackProjectOptions::default()).unwrap();
    assert_eq!(cloud.len(), 1);
}

/// With `skip_bad_entries`, a bad line, a timestamp going back and a missing image are left
/// out and recorded with their file and line; the good frames remain.
#[test]
fn lenient_open_records_what_it_leaves_out() {
    let (_g, root) = common::scratch_copy(TUM);
    let rgb = std::fs::read_to_string(root.join("rgb.txt")).unwrap();
    let strict = open(&root).unwrap();
    let good = strict.len();
    write(
        &root.join("rgb.txt"),
        &format!("{rgb}\n10x0.1 rgb/x.png\n999.0 rgb/1000.000000.png\n"),
    );
    std::fs::remove_file(first_depth(&root)).unwrap();
    let options = SequenceOptions {
        skip_bad_entries: true,
        ..Default::default()
    };
    let seq = Sequence::open(&root, &options).unwrap();
    let skipped = seq.skipped_entries();
    assert_eq!(seq.len(), good - 1, "{skipped:?}");
    assert_eq!(skipped.len(), 3, "{skipped:?}");
    assert!(skipped[0].reason.contains("is not a number"), "{skipped:?}");
    assert!(skipped[1].reason.contains("999"), "{skipped:?}");
    assert!(skipped[2].path.ends_with("depth.txt") && skipped[2].line.is_some());
    assert!(matches!(open(&root).unwrap_err(), Error::Parse { .. }));
}
