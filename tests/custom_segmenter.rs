//! A user's own model plugged in through the `Segmenter` trait, in a few lines, run on a real
//! frame; and a model that breaks the contract is caught with its name.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use pvmap::core::{PinholeCamera, RgbdFrame, Sequence, SequenceOptions};
use pvmap::semantics::{
    check_output, ConfusionMatrix, LabelSet, ProbabilityImage, Result, Segmenter,
};

/// "Near things are furniture, far things are wall": depth-thresholded, 80 % confident.
struct DepthThreshold {
    labels: LabelSet,
    threshold_m: f32,
}

impl Segmenter for DepthThreshold {
    fn name(&self) -> &str {
        "depth-threshold"
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn segment(&mut self, frame: &RgbdFrame, _camera: &PinholeCamera) -> Result<ProbabilityImage> {
        let c = self.labels.len();
        let (wall, cabinet) = (
            self.labels.id_of("wall").unwrap(),
            self.labels.id_of("cabinet").unwrap(),
        );
        let rest = 0.2 / (c - 1) as f32;
        let mut data = Vec::with_capacity(frame.depth_m.as_slice().len() * c);
        for &d in frame.depth_m.as_slice() {
            let top = if d > self.threshold_m { wall } else { cabinet };
            data.extend((0..c).map(|i| if i == usize::from(top) { 0.8 } else { rest }));
        }
        ProbabilityImage::new(frame.width(), frame.height(), c, data)
    }
}

/// On a real Redwood frame the custom model's output is valid, its argmax follows the depth
/// rule pixel for pixel, and scoring it against that rule gives 100 % pixel accuracy.
#[test]
fn custom_segmenter_on_real_frame() {
    let seq = Sequence::open(common::fixture("redwood_5"), &SequenceOptions::default()).unwrap();
    let frame = seq.load_frame(0).unwrap();
    let mut model = DepthThreshold {
        labels: LabelSet::sun_rgbd_37(),
        threshold_m: 2.0,
    };
    let probabilities = model.segment(&frame, seq.camera()).unwrap();
    check_output(&model, &frame, &probabilities).unwrap();
    let labels = probabilities.argmax();
    let expected = pvmap::core::LabelImage::from_vec(
        frame.width(),
        frame.height(),
        frame
            .depth_m
            .as_slice()
            .iter()
            .map(|&d| if d > 2.0 { 1 } else { 3 })
            .collect(),
    )
    .unwrap();
    assert_eq!(labels, expected);
    let mut confusion = ConfusionMatrix::new(model.label_set().len(), model.label_set().void());
    confusion.add_images(&expected, &labels).unwrap();
    assert_eq!(confusion.pixel_accuracy(), Some(1.0));
    assert!(probabilities
        .confidence()
        .as_slice()
        .iter()
        .all(|&p| (p - 0.8).abs() < 1e-6));
}

/// A model returning the wrong number of classes is named in the error.
#[test]
fn contract_violation_names_the_segmenter() {
    let seq = Sequence::open(
        common::fixture("threedmatch_mini"),
        &SequenceOptions::default(),
    )
    .unwrap();
    let frame = seq.load_frame(0).unwrap();
    let mut wrong = pvmap::semantics::FnSegmenter::new(
        "too-few-classes",
        LabelSet::nyuv2_13(),
        |f: &RgbdFrame, _: &PinholeCamera| ProbabilityImage::uniform(f.width(), f.height(), 5),
    );
    let e = wrong.segment(&frame, seq.camera()).unwrap_err().to_string();
    assert!(
        e.contains("too-few-classes") && e.contains("5 classes"),
        "{e}"
    );
}
