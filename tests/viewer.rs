//! The rerun view (`--features rerun`): a run saved to an `.rrd` file, read back with rerun's
//! own decoder.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::num::NonZeroUsize;
use std::path::Path;

use pvmap::core::{Sequence, SequenceOptions};
use pvmap::run::{RunOptions, RunOutcome, Runner};
use pvmap::semantics::Segmenter;
use pvmap::viewer::{RerunView, ViewOptions, ViewerError};
use re_log_encoding::DecoderApp;
use re_sdk::log::{Chunk, LogMsg};

mod common;

/// What an `.rrd` holds: rows per entity (static rows apart), and the `frame` timeline's range.
#[derive(Debug, Default)]
struct Contents {
    rows: BTreeMap<String, usize>,
    static_rows: BTreeMap<String, usize>,
    frames: BTreeMap<String, (i64, i64)>,
}

fn read_rrd(path: &Path) -> Contents {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut contents = Contents::default();
    for message in DecoderApp::decode_lazy(file) {
        let LogMsg::ArrowMsg(_, arrow) = message.unwrap() else {
            continue;
        };
        let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
        let entity = chunk.entity_path().to_string();
        if chunk.is_static() {
            *contents.static_rows.entry(entity).or_default() += chunk.num_rows();
            continue;
        }
        *contents.rows.entry(entity.clone()).or_default() += chunk.num_rows();
        if let Some(frame) = chunk.timelines().get(&"frame".into()) {
            let range = frame.time_range();
            let (lo, hi) = contents
                .frames
                .entry(entity)
                .or_insert((i64::MAX, i64::MIN));
            *lo = (*lo).min(range.min().as_i64());
            *hi = (*hi).max(range.max().as_i64());
        }
    }
    contents
}

/// The 12-frame synthetic fixture mapped by the shipped Pixel-Voxel network, logged to `rrd`.
fn map_fixture(rrd: &Path, options: ViewOptions) -> RunOutcome {
    let sequence = Sequence::open(
        common::fixture("synth_recording/tum"),
        &SequenceOptions::default(),
    )
    .unwrap();
    let segmenter = pvmap::models::shipped_pvnet().unwrap();
    let mut view = RerunView::save(rrd, &sequence, segmenter.label_set(), options).unwrap();
    let run = RunOptions {
        keyframe_labels: true,
        ..RunOptions::default()
    };
    let outcome = Runner::new(sequence, Box::new(segmenter), run)
        .unwrap()
        .run_observed(&mut view)
        .unwrap();
    view.finish(&outcome).unwrap();
    outcome
}

#[test]
fn a_saved_run_holds_every_frame_pose_keyframe_label_image_and_the_map() {
    // Expect one image pair per frame, one pose per tracked frame, one label image per
    // segmented keyframe, the map and the mesh once, and the label set as annotation context.
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("run.rrd");
    let outcome = map_fixture(&rrd, ViewOptions::default());
    let frames = outcome.sequence.len();
    let contents = read_rrd(&rrd);
    let rows = |e: &str| contents.rows.get(e).copied().unwrap_or(0);
    assert_eq!(rows("/world/camera/image/rgb"), frames, "{contents:?}");
    assert_eq!(rows("/world/camera/image/depth"), frames);
    assert_eq!(rows("/world/camera"), outcome.output.trajectory.len());
    assert_eq!(
        rows("/world/camera/image/labels"),
        outcome.output.stats.segmented
    );
    assert!(outcome.output.stats.segmented > 0);
    assert_eq!(rows("/world/map/points"), 1);
    assert_eq!(rows("/world/map/mesh"), 1);
    // The annotation context and the upright view coordinates.
    assert_eq!(contents.static_rows.get("/world"), Some(&2));
    assert_eq!(contents.static_rows.get("/world/camera/image"), Some(&1));
    // Keyframes, as tracked then final: at least once per keyframe event plus the end.
    assert!(rows("/world/keyframes") >= 2);
    assert_eq!(
        contents.frames.get("/world/camera/image/rgb"),
        Some(&(0, frames as i64 - 1))
    );
}

#[test]
fn image_every_logs_every_nth_frames_images_and_every_pose() {
    // Expect ceil(12 / 5) = 3 image pairs (frames 0, 5, 10) but a pose for every frame.
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("run.rrd");
    let options = ViewOptions {
        image_every: NonZeroUsize::new(5).unwrap(),
        ..ViewOptions::default()
    };
    let outcome = map_fixture(&rrd, options);
    let contents = read_rrd(&rrd);
    assert_eq!(outcome.sequence.len(), 12);
    assert_eq!(contents.rows.get("/world/camera/image/rgb"), Some(&3));
    assert_eq!(contents.rows.get("/world/camera/image/depth"), Some(&3));
    assert_eq!(
        contents.rows.get("/world/camera"),
        Some(&outcome.output.trajectory.len())
    );
}

#[test]
fn a_file_that_cannot_be_created_is_an_error_naming_it() {
    // Expect ViewerError::Start naming the file.
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("missing").join("run.rrd");
    let sequence = Sequence::open(
        common::fixture("synth_recording/tum"),
        &SequenceOptions::default(),
    )
    .unwrap();
    let labels = pvmap::semantics::LabelSet::sun_rgbd_37();
    let err = RerunView::save(&rrd, &sequence, &labels, ViewOptions::default()).unwrap_err();
    assert!(matches!(err, ViewerError::Start { .. }), "{err}");
    assert!(err.to_string().contains("run.rrd"), "{err}");
}

#[test]
fn pvmap_map_saves_a_recording_beside_its_outputs() {
    // Expect `pvmap map --rerun` to write every usual output and an .rrd with one image pair
    // per frame and the map, and to say where it is.
    let dir = tempfile::tempdir().unwrap();
    let input = common::fixture("synth_recording/tum");
    let out = dir.path().join("out");
    let rrd = dir.path().join("run.rrd");
    let (ok, stdout, err) = common::pvmap(&[
        "map",
        input.to_str().unwrap(),
        "--segmenter",
        "pvnet",
        "--out",
        out.to_str().unwrap(),
        "--rerun",
        rrd.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("rerun recording in"), "{stdout}");
    assert!(out.join("map.pvmap").is_file() && out.join("mesh.ply").is_file());
    let contents = read_rrd(&rrd);
    assert_eq!(contents.rows.get("/world/camera/image/rgb"), Some(&12));
    assert_eq!(contents.rows.get("/world/map/mesh"), Some(&1));
}
