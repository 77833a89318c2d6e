//! Robot recordings read as sequences, against the same frames as a TUM folder
//! (`tests/data/synth_recording/`, written by `bench/write_recordings.py` with rosbags 0.11.9
//! and mcap 1.6.0 from 12 synthetic frames): a ROS 1 bag (rgb8, 16UC1, LZ4 chunks) and an
//! MCAP of ROS 2 CDR messages (PNG CompressedImage, 32FC1, zstd chunks, a /tf_static link),
//! and what damaged or ambiguous recordings give.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use pvmap_core::rng::Rng;
use pvmap_core::{Error, ImageSource, Sequence, SequenceLayout, SequenceOptions};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/synth_recording")
        .join(name)
}

const MCAP_COLOUR: &str = "/camera/color/image_raw/compressed";

fn mcap_options() -> SequenceOptions {
    SequenceOptions {
        rgb_topic: Some(MCAP_COLOUR.into()),
        ..SequenceOptions::default()
    }
}

/// Every frame of `a` equals `b`'s to the bit: times, colour, depth, and the ground-truth pose
/// to float rounding (the folder's poses are decimal text of the same doubles).
fn assert_same_frames(a: &Sequence, b: &Sequence) {
    assert_eq!(a.len(), b.len());
    assert_eq!(a.camera(), b.camera());
    assert_eq!(a.depth_factor(), b.depth_factor());
    for i in 0..a.len() {
        let (fa, fb) = (a.load_frame(i).unwrap(), b.load_frame(i).unwrap());
        assert_eq!(
            fa.timestamp_s.to_bits(),
            fb.timestamp_s.to_bits(),
            "frame {i}"
        );
        assert_eq!(fa.rgb, fb.rgb, "frame {i} colour");
        assert_eq!(fa.depth_m, fb.depth_m, "frame {i} depth");
        let (pa, pb) = (
            a.ground_truth_pose(i, 0.0).unwrap(),
            b.ground_truth_pose(i, 0.0).unwrap(),
        );
        let d = (pa.to_homogeneous() - pb.to_homogeneous()).abs().max();
        assert!(d < 1e-12, "frame {i}: poses differ by {d}");
    }
}

/// The bag and the MCAP give the TUM folder's frames, camera, depth and ground truth exactly.
#[test]
fn a_bag_and_an_mcap_read_as_the_folder_of_the_same_frames() {
    let folder = Sequence::open(fixture("tum"), &SequenceOptions::default()).unwrap();
    let bag = Sequence::open(fixture("synth.bag"), &SequenceOptions::default()).unwrap();
    let mcap = Sequence::open(fixture("synth.mcap"), &mcap_options()).unwrap();
    assert_eq!(bag.layout(), SequenceLayout::RosBag);
    assert_eq!(mcap.layout(), SequenceLayout::Mcap);
    assert_eq!(folder.len(), 12);
    assert_same_frames(&bag, &folder);
    assert_same_frames(&mcap, &folder);
    // The intrinsics come from CameraInfo, and say which topic.
    assert!(bag
        .camera_source()
        .to_string()
        .ends_with("topic /camera/rgb/camera_info"));
    // Each image names its message.
    let ImageSource::Message(m) = &bag.entries()[3].depth else {
        panic!("a recorded image")
    };
    assert_eq!(
        (m.topic.as_str(), m.index),
        ("/camera/depth_registered/image_raw", 3)
    );
    assert_eq!(bag.entries()[3].rgb.name(), "camera_rgb_image_color-000003");
}

/// Two colour topics and none named: an error that lists both and the option; naming a topic
/// that is not there lists the image topics.
#[test]
fn ambiguous_and_missing_topics_are_named() {
    let e = Sequence::open(fixture("synth.mcap"), &SequenceOptions::default()).unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("2 colour topics")
            && text.contains(MCAP_COLOUR)
            && text.contains("/camera/color/thumbnail")
            && text.contains("--rgb-topic"),
        "{text}"
    );
    let options = SequenceOptions {
        depth_topic: Some("/camera/depth/nope".into()),
        ..mcap_options()
    };
    let text = Sequence::open(fixture("synth.mcap"), &options)
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("no topic /camera/depth/nope")
            && text.contains("/camera/aligned_depth_to_color/image_raw (32FC1)"),
        "{text}"
    );
    // A colour topic whose images do not fit the camera: refused when opened, naming sizes.
    let options = SequenceOptions {
        rgb_topic: Some("/camera/color/thumbnail".into()),
        ..SequenceOptions::default()
    };
    let text = Sequence::open(fixture("synth.mcap"), &options)
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("40x30 but /camera/color/camera_info describes a 160x120 camera"),
        "{text}"
    );
}

/// A recording cut short says so and what recovers it; a file that is no recording is named.
#[test]
fn cut_recordings_are_errors_that_say_so() {
    let dir = tempfile::tempdir().unwrap();
    for (name, expected) in [("synth.bag", "cut short"), ("synth.mcap", "cut short")] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let cut = dir.path().join(name);
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let text = Sequence::open(&cut, &mcap_options())
            .unwrap_err()
            .to_string();
        assert!(
            text.contains(expected) && text.contains(&cut.display().to_string()),
            "{name}: {text}"
        );
    }
    let png = fixture("tum/rgb/1.000000.png");
    let e = Sequence::open(&png, &SequenceOptions::default()).unwrap_err();
    assert!(matches!(e, Error::UnknownLayout { .. }), "{e}");
}

/// Opens `path` and loads every frame, returning the first error, if any.
fn read_all(path: &Path, options: &SequenceOptions) -> Result<usize, Error> {
    let sequence = Sequence::open(path, options)?;
    for i in 0..sequence.len() {
        sequence.load_frame(i)?;
    }
    Ok(sequence.len())
}

/// Seeded damage anywhere in either file (bytes overwritten, or the file cut at any point)
/// gives frames or an error, never a panic; where it fails the error names the file.
#[test]
fn damaged_recordings_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng::new(36);
    let mut outcomes = [0usize; 2];
    for name in ["synth.bag", "synth.mcap"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let damaged = dir.path().join(name);
        for trial in 0..60 {
            let mut copy = bytes.clone();
            if trial % 3 == 0 {
                copy.truncate(rng.below(bytes.len()));
            } else {
                let at = rng.below(bytes.len() - 64);
                for b in &mut copy[at..at + 1 + rng.below(64)] {
                    *b = rng.next_u64() as u8;
                }
            }
            std::fs::write(&damaged, &copy).unwrap();
            match read_all(&damaged, &mcap_options()) {
                Ok(_) => outcomes[0] += 1,
                Err(e) => {
                    outcomes[1] += 1;
                    let text = e.to_string();
                    assert!(text.contains(name), "{name} trial {trial}: {text}");
                }
            }
        }
    }
    // Damage to the structure is caught (damage inside pixels may still decode).
    assert!(outcomes[1] > 0, "{outcomes:?}");
}

/// `sensor_msgs/Image` in ROS 2 CDR, as a recorder writes it.
#[derive(serde::Serialize)]
struct Image<'a> {
    sec: i32,
    nanosec: u32,
    frame_id: &'a str,
    height: u32,
    width: u32,
    encoding: &'a str,
    is_bigendian: u8,
    step: u32,
    #[serde(with = "serde_bytes")]
    data: &'a [u8],
}

/// An MCAP (written here with the `mcap` crate) of two 4x3 frames: `/camera/image` in
/// `colour`'s encoding (`colour_bytes` a pixel) and `/camera/depth` 16UC1, every byte 7.
fn write_mcap(path: &Path, colour: &str, colour_bytes: usize) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = mcap::Writer::new(file).unwrap();
    let schema = writer
        .add_schema("sensor_msgs/msg/Image", "ros2msg", b"")
        .unwrap();
    let meta = Default::default();
    let rgb = writer
        .add_channel(schema, "/camera/image", "cdr", &meta)
        .unwrap();
    let depth = writer
        .add_channel(schema, "/camera/depth", "cdr", &meta)
        .unwrap();
    for k in 0..2u32 {
        for (channel, encoding, bytes_per_pixel) in
            [(rgb, colour, colour_bytes), (depth, "16UC1", 2)]
        {
            let pixels = vec![7u8; 4 * 3 * bytes_per_pixel];
            let message = Image {
                sec: 10,
                nanosec: k * 33_000_000,
                frame_id: "camera",
                height: 3,
                width: 4,
                encoding,
                is_bigendian: 0,
                step: 4 * bytes_per_pixel as u32,
                data: &pixels,
            };
            let data = cdr::serialize::<_, _, cdr::CdrLe>(&message, cdr::Infinite).unwrap();
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: k,
                log_time: 10_000_000_000 + u64::from(k) * 33_000_000,
                publish_time: 0,
            };
            writer.write_to_known_channel(&header, &data).unwrap();
        }
    }
    writer.finish().unwrap();
}

/// A colour topic in an encoding pvmap does not decode (yuv422) is no candidate: the error
/// names the file, the topic and its encoding; named, it says what is read. The same file
/// with mono8 colour opens and loads.
#[test]
fn unknown_encodings_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("yuv.mcap");
    write_mcap(&path, "yuv422", 2);
    let text = Sequence::open(&path, &SequenceOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        text.contains(&path.display().to_string())
            && text.contains("no colour images")
            && text.contains("/camera/image (yuv422)"),
        "{text}"
    );
    let options = SequenceOptions {
        rgb_topic: Some("/camera/image".into()),
        camera: pvmap_core::CameraChoice::Preset(pvmap_core::CameraPreset::PrimeSense),
        ..SequenceOptions::default()
    };
    let text = Sequence::open(&path, &options).unwrap_err().to_string();
    assert!(
        text.contains("topic /camera/image holds yuv422 images, not colour images pvmap reads"),
        "{text}"
    );
    let path = dir.path().join("mono.mcap");
    write_mcap(&path, "mono8", 1);
    let sequence = Sequence::open(&path, &SequenceOptions::default()).unwrap();
    assert_eq!(sequence.len(), 2);
    let frame = sequence.load_frame(1).unwrap();
    assert_eq!(frame.rgb.as_slice()[0], [7, 7, 7]);
    assert_eq!(
        frame.depth_m.as_slice()[0],
        f32::from(0x0707u16) * (1.0 / 1000.0)
    );
}

/// The input on which the `recording` fuzz target once aborted (an MCAP whose depth image
/// claims more pixels than it holds: allocated before it was checked) is now an error.
#[test]
fn the_fuzzers_forged_image_size_is_an_error() {
    let input = fixture("../fuzz/recording-forged-image-size.bin");
    let bytes = std::fs::read(input).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("forged.mcap");
    // The fuzz input's first byte chose the colour topic (odd: the compressed one).
    std::fs::write(&path, &bytes[1..]).unwrap();
    let options = SequenceOptions {
        rgb_topic: (bytes[0] % 2 == 1).then(|| MCAP_COLOUR.to_string()),
        ..SequenceOptions::default()
    };
    let outcome = read_all(&path, &options);
    assert!(outcome.is_err(), "{outcome:?}");
}
