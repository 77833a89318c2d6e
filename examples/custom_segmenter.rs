//! A user's own segmentation model in the map: implement `Segmenter` and hand it to the
//! pipeline. Here a toy model labels near pixels "table" and far ones "wall", on a short
//! synthetic sequence: `cargo run --release --example custom_segmenter`.

use anyhow::Result;
use pvmap::core::{PinholeCamera, RgbdFrame, Sequence, SequenceOptions};
use pvmap::pipeline::{Pipeline, PipelineConfig};
use pvmap::semantics::{LabelSet, ProbabilityImage, Segmenter};

struct NearFar {
    labels: LabelSet,
}

impl Segmenter for NearFar {
    fn name(&self) -> &str {
        "near-far"
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn segment(
        &mut self,
        frame: &RgbdFrame,
        _camera: &PinholeCamera,
    ) -> pvmap::semantics::Result<ProbabilityImage> {
        let c = self.labels.len();
        let table = usize::from(self.labels.id_of("table").unwrap_or(7));
        let wall = usize::from(self.labels.id_of("wall").unwrap_or(1));
        // 80 % on the chosen class, the rest spread evenly over the others.
        let mut data = vec![0.2 / (c as f32 - 1.0); frame.depth_m.as_slice().len() * c];
        for (p, &d) in data.chunks_exact_mut(c).zip(frame.depth_m.as_slice()) {
            p[if d > 0.0 && d < 2.0 { table } else { wall }] = 0.8;
        }
        ProbabilityImage::new(frame.width(), frame.height(), c, data)
    }
}

fn main() -> Result<()> {
    let dir = std::env::temp_dir().join("pvmap_custom_segmenter");
    let config = pvmap::sim::SynthConfig {
        frames: 90,
        ..Default::default()
    };
    pvmap::sim::synthesize(&config, &dir, &mut |_, _| {})?;
    let sequence = Sequence::open(&dir, &SequenceOptions::default())?;
    let segmenter = NearFar {
        labels: LabelSet::sun_rgbd_37(),
    };
    let mut pipeline = Pipeline::new(
        *sequence.camera(),
        PipelineConfig::default(),
        Box::new(segmenter),
    )?;
    for frame in sequence.frames() {
        pipeline.push(frame?)?;
    }
    let out = pipeline.finish()?;
    let voxels = out.map.voxels();
    let tables = voxels
        .iter()
        .filter(|v| Some(v.label) == out.labels.id_of("table"))
        .count();
    println!(
        "{} voxels, {tables} labelled table by the custom model",
        voxels.len()
    );
    Ok(())
}
