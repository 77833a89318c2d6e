//! Criterion benches of the RGB-D input path: reading + decoding a 640×480 colour/depth pair,
//! and back-projecting it to a coloured point cloud.
//!
//! Data: the TUM desk pair fixture in `tests/data/` (real Kinect frames).

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use pvmap::core::{back_project, BackProjectOptions, Sequence, SequenceOptions};

fn fixture() -> Sequence {
    let root =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/rgbd_dataset_freiburg2_desk_pair");
    match Sequence::open(&root, &SequenceOptions::default()) {
        Ok(s) => s,
        Err(e) => panic!("bench fixture {}: {e}", root.display()),
    }
}

fn read_decode(c: &mut Criterion) {
    let sequence = fixture();
    c.bench_function("read_decode_rgbd_640x480", |b| {
        b.iter(|| sequence.load_frame(0).map(|f| f.depth_m.width()))
    });
}

fn back_projection(c: &mut Criterion) {
    let sequence = fixture();
    let frame = match sequence.load_frame(0) {
        Ok(f) => f,
        Err(e) => panic!("{e}"),
    };
    let options = BackProjectOptions::default();
    c.bench_function("back_project_640x480_coloured", |b| {
        b.iter(|| {
            back_project(
                &frame.depth_m,
                Some(&frame.rgb),
                sequence.camera(),
                &options,
            )
            .map(|c| c.len())
        })
    });
    c.bench_function("back_project_640x480_positions", |b| {
        b.iter(|| back_project(&frame.depth_m, None, sequence.camera(), &options).map(|c| c.len()))
    });
}

// criterion_group! generates an undocumented function.
#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group!(benches, read_decode, back_projection);
}
use group::benches;
criterion_main!(benches);
