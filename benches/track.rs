//! Criterion benches of the SLAM front end on real Kinect frames (the TUM desk pair fixture in
//! `tests/data/`): ORB extraction of a 640×480 frame, and tracking the second frame against the
//! first (features, guided matching, RANSAC, refinement).

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use pvmap::core::{RgbdFrame, Sequence, SequenceOptions};
use pvmap::slam::features::{FeatureExtractor, GreyImage, OrbExtractor};
use pvmap::slam::{Slam, SlamConfig};

fn fixture() -> (Sequence, Vec<RgbdFrame>) {
    let root =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/rgbd_dataset_freiburg2_desk_pair");
    let sequence = match Sequence::open(&root, &SequenceOptions::default()) {
        Ok(s) => s,
        Err(e) => panic!("bench fixture {}: {e}", root.display()),
    };
    let frames = sequence
        .frames()
        .map(|f| f.unwrap_or_else(|e| panic!("{e}")))
        .collect();
    (sequence, frames)
}

fn orb(c: &mut Criterion) {
    let (_, frames) = fixture();
    let grey = GreyImage::from_rgb(&frames[0].rgb);
    let mut extractor = OrbExtractor::default();
    c.bench_function("orb_extract_640x480", |b| {
        b.iter(|| extractor.extract(&grey).0.len())
    });
}

fn track(c: &mut Criterion) {
    let (sequence, frames) = fixture();
    c.bench_function("track_second_frame_640x480", |b| {
        b.iter_batched(
            || {
                let mut slam = Slam::new(*sequence.camera(), SlamConfig::default())
                    .unwrap_or_else(|e| panic!("{e}"));
                slam.track(&frames[0]).unwrap_or_else(|e| panic!("{e}"));
                slam
            },
            |mut slam| slam.track(&frames[1]).map(|o| o.inliers),
            criterion::BatchSize::LargeInput,
        )
    });
}

// criterion_group! generates an undocumented function.
#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group! {
        name = benches;
        config = Criterion::default().sample_size(30);
        targets = orb, track
    }
}
use group::benches;
criterion_main!(benches);
