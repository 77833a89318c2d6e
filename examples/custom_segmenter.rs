//! A user's own segmentation model in the map, two ways, on a short synthetic sequence:
//!
//! 1. implement `Segmenter` (here a toy model: near pixels "table", far ones "wall");
//! 2. an ONNX model exported from PyTorch or TensorFlow, described by a model card
//!    (`pvmap::onnx::OnnxSegmenter::from_card`; README "Bring your own model"). Without an
//!    argument the shipped ADE20K model stands in, its 150 classes summed into SUN RGB-D's 37.
//!
//! `cargo run --release --example custom_segmenter [-- path/to/card.toml]`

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
    let near_far = NearFar {
        labels: LabelSet::sun_rgbd_37(),
    };
    map_with(&sequence, Box::new(near_far))?;

    // An ONNX model: a card names the file, its input size and normalisation, and its labels.
    let onnx = match std::env::args().nth(1) {
        Some(card) => pvmap::onnx::OnnxSegmenter::from_card(card)?,
        None => pvmap::models::shipped_ade20k()?
            .with_input_size([257, 257])?
            .with_remap(LabelSet::sun_rgbd_37())?,
    };
    map_with(&sequence, Box::new(onnx))
}

fn map_with(sequence: &Sequence, segmenter: Box<dyn Segmenter>) -> Result<()> {
    let name = segmenter.name().to_string();
    let mut pipeline = Pipeline::new(*sequence.camera(), PipelineConfig::default(), segmenter)?;
    for frame in sequence.frames() {
        pipeline.push(frame?)?;
    }
    let out = pipeline.finish()?;
    let voxels = out.map.voxels();
    let mut counts = vec![0usize; out.labels.len()];
    for v in &voxels {
        counts[usize::from(v.label)] += 1;
    }
    let (top, n) = counts
        .iter()
        .enumerate()
        .max_by_key(|(_, &n)| n)
        .unwrap_or((0, &0));
    let top = out
        .labels
        .class(top as u16)
        .map_or("?", |c| c.name.as_str());
    println!(
        "{name}: {} voxels over {} classes, most of them {top} ({n})",
        voxels.len(),
        out.labels.len()
    );
    Ok(())
}
