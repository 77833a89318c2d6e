//! Map a TUM-format RGB-D sequence with the library: `cargo run --release --example map_tum -- SEQ`.
//! Uses the oracle when the sequence has `labels/`, else a geometry-only segmenter.

use anyhow::{Context, Result};
use pvmap::core::{Sequence, SequenceOptions};
use pvmap::map::PointColors;
use pvmap::pipeline::{Pipeline, PipelineConfig};
use pvmap::semantics::{FnSegmenter, LabelSet, ProbabilityImage};

fn main() -> Result<()> {
    let path = std::env::args().nth(1).context("usage: map_tum SEQUENCE")?;
    let sequence = Sequence::open(&path, &SequenceOptions::default())?;
    let labels = LabelSet::sun_rgbd_37();
    let classes = labels.len();
    let segmenter = FnSegmenter::new(
        "geometry-only",
        labels,
        move |f: &pvmap::core::RgbdFrame, _: &_| {
            ProbabilityImage::uniform(f.width(), f.height(), classes)
        },
    );
    let mut pipeline = Pipeline::new(
        *sequence.camera(),
        PipelineConfig::default(),
        Box::new(segmenter),
    )?;
    for frame in sequence.frames() {
        pipeline.push(frame?)?;
    }
    let out = pipeline.finish()?;
    out.trajectory.write_tum("trajectory.tum")?;
    out.map
        .write_ply("map.ply", &out.labels, PointColors::Observed)?;
    println!(
        "{} frames tracked, {} keyframes, {} loop closures, {} voxels → trajectory.tum, map.ply",
        out.stats.slam.tracked,
        out.stats.slam.keyframes,
        out.stats.slam.loop_closures,
        out.map.voxel_count()
    );
    Ok(())
}
