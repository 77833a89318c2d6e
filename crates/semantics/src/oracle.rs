//! `OracleSegmenter`: ground-truth labels turned into imperfect probability images through a
//! seeded, controllable error model, so fusion can be measured without a trained network.
//!
//! Per frame (each frame draws from its own random stream, so errors differ between views as
//! a real network's do):
//! 1. **Boundary blobs**: `boundary_blobs` discs of radius ~`blob_radius_px` centred on random
//!    object-boundary pixels take the label of the object across the boundary (bleeding).
//! 2. **Confusions**: for each `(true, predicted, rate)`, about `rate` of the pixels of `true`
//!    are relabelled `predicted`, in blobs.
//! 3. **Label noise**: each pixel takes a random label with probability `label_noise`.
//! 4. **Calibration**: the predicted label gets `confidence_correct` where it is right and
//!    `confidence_wrong` where it is wrong (equal values: a miscalibrated, overconfident net);
//!    the rest is spread over the other non-void classes. Void ground truth gives a uniform
//!    distribution over non-void classes.

use pvmap_core::rng::Rng;
use pvmap_core::{LabelImage, PinholeCamera, RgbdFrame};

use crate::error::{Result, SemanticsError};
use crate::labels::LabelSet;
use crate::probability::ProbabilityImage;
use crate::segmenter::Segmenter;

/// The error model of an [`OracleSegmenter`]; `Default` is a moderately noisy network.
#[derive(Debug, Clone, PartialEq)]
pub struct OracleConfig {
    /// Seed of the error model.
    pub seed: u64,
    /// Boundary blobs per frame.
    pub boundary_blobs: usize,
    /// Mean blob radius, pixels at 640 px width (scaled with the image).
    pub blob_radius_px: f32,
    /// Systematic confusions `(true, predicted, fraction of true's pixels)`.
    pub confusions: Vec<(u16, u16, f32)>,
    /// Probability that a pixel gets a random label.
    pub label_noise: f32,
    /// Probability given to the predicted label where it is right.
    pub confidence_correct: f32,
    /// Probability given to the predicted label where it is wrong.
    pub confidence_wrong: f32,
}

impl Default for OracleConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            boundary_blobs: 60,
            blob_radius_px: 24.0,
            confusions: Vec::new(),
            label_noise: 0.05,
            confidence_correct: 0.7,
            confidence_wrong: 0.5,
        }
    }
}

/// Where an oracle gets the ground truth of the frame it is asked to segment.
pub type TruthProvider = Box<dyn FnMut(&RgbdFrame) -> Option<LabelImage> + Send>;

/// A segmenter that corrupts ground truth (see the module documentation).
pub struct OracleSegmenter {
    labels: LabelSet,
    config: OracleConfig,
    truth: TruthProvider,
    frames: u64,
}

impl OracleSegmenter {
    /// An oracle over `labels`, asking `truth` for each frame's ground-truth labels.
    pub fn new(labels: LabelSet, config: OracleConfig, truth: TruthProvider) -> Self {
        Self {
            labels,
            config,
            truth,
            frames: 0,
        }
    }

    /// The corrupted labels and probabilities for ground truth `truth`; `frame_key` selects
    /// the random stream.
    pub fn corrupt(
        &self,
        truth: &LabelImage,
        frame_key: u64,
    ) -> Result<(LabelImage, ProbabilityImage)> {
        let (w, h) = truth.dimensions();
        let c = self.labels.len();
        let void = self.labels.void();
        let non_void: Vec<u16> = (0..c as u16).filter(|&l| Some(l) != void).collect();
        if non_void.is_empty() {
            return Err(SemanticsError::Shape(
                "the oracle needs a non-void class".into(),
            ));
        }
        if let Some(bad) = truth.as_slice().iter().find(|&&l| usize::from(l) >= c) {
            return Err(SemanticsError::Shape(format!(
                "ground-truth label {bad} is outside the {c} classes of {}",
                self.labels.name()
            )));
        }
        let mut rng = Rng::stream(self.config.seed, frame_key);
        let t = truth.as_slice();
        let mut predicted: Vec<u16> = t.to_vec();
        let (wi, hi) = (w as i64, h as i64);
        let radius_scale = w as f32 / 640.0;
        let paint =
            |predicted: &mut Vec<u16>, cx: i64, cy: i64, r: f32, label: u16, only: Option<u16>| {
                let ri = r.ceil() as i64;
                for y in (cy - ri).max(0)..(cy + ri + 1).min(hi) {
                    for x in (cx - ri).max(0)..(cx + ri + 1).min(wi) {
                        let (dx, dy) = ((x - cx) as f32, (y - cy) as f32);
                        if dx * dx + dy * dy <= r * r {
                            let i = (y * wi + x) as usize;
                            if only.is_none_or(|o| t[i] == o) && Some(t[i]) != void {
                                predicted[i] = label;
                            }
                        }
                    }
                }
            };
        // 1. Boundary blobs: pick random pixels, walk right to the next boundary.
        for _ in 0..self.config.boundary_blobs {
            let (x0, y) = (rng.below(w as usize) as i64, rng.below(h as usize) as i64);
            let row = &t[(y * wi) as usize..((y + 1) * wi) as usize];
            if let Some(dx) =
                (x0 as usize..row.len().saturating_sub(1)).find(|&x| row[x] != row[x + 1])
            {
                let across = row[dx + 1];
                let r = self.config.blob_radius_px * radius_scale * rng.range(0.5, 1.5) as f32;
                if Some(across) != void {
                    paint(&mut predicted, dx as i64, y, r, across, None);
                }
            }
        }
        // 2. Confusions, in blobs over pixels of the true class.
        for &(from, to, rate) in &self.config.confusions {
            let pixels: Vec<usize> = (0..t.len()).filter(|&i| t[i] == from).collect();
            if pixels.is_empty() || rate <= 0.0 {
                continue;
            }
            let r = self.config.blob_radius_px * radius_scale;
            let blob_area = std::f32::consts::PI * r * r;
            let blobs = ((rate * pixels.len() as f32 / blob_area).ceil() as usize).max(1);
            for _ in 0..blobs {
                let i = pixels[rng.below(pixels.len())];
                paint(
                    &mut predicted,
                    i as i64 % wi,
                    i as i64 / wi,
                    r,
                    to,
                    Some(from),
                );
            }
        }
        // 3. Label noise, 4. calibrated probabilities.
        let mut probabilities = Vec::with_capacity(t.len() * c);
        let n_other = (non_void.len() - 1).max(1) as f32;
        for (i, p) in predicted.iter_mut().enumerate() {
            if self.config.label_noise > 0.0
                && (rng.uniform() as f32) < self.config.label_noise
                && Some(t[i]) != void
            {
                *p = non_void[rng.below(non_void.len())];
            }
            let start = probabilities.len();
            probabilities.resize(start + c, 0.0);
            let pixel = &mut probabilities[start..];
            if Some(t[i]) == void {
                let u = 1.0 / non_void.len() as f32;
                for &l in &non_void {
                    pixel[usize::from(l)] = u;
                }
                *p = non_void[0];
                continue;
            }
            let conf = if *p == t[i] {
                self.config.confidence_correct
            } else {
                self.config.confidence_wrong
            };
            let rest = if non_void.len() > 1 {
                (1.0 - conf) / n_other
            } else {
                0.0
            };
            for &l in &non_void {
                pixel[usize::from(l)] = rest;
            }
            pixel[usize::from(*p)] = if non_void.len() > 1 { conf } else { 1.0 };
        }
        // Void ground truth predicts the argmax of a uniform distribution: report the truth's
        // void there so metrics ignore it.
        for (i, p) in predicted.iter_mut().enumerate() {
            if Some(t[i]) == void {
                *p = t[i];
            }
        }
        let labels = LabelImage::from_vec(w, h, predicted)?;
        Ok((labels, ProbabilityImage::new(w, h, c, probabilities)?))
    }
}

impl Segmenter for OracleSegmenter {
    fn name(&self) -> &str {
        "oracle"
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn segment(&mut self, frame: &RgbdFrame, _camera: &PinholeCamera) -> Result<ProbabilityImage> {
        let truth = (self.truth)(frame).ok_or_else(|| SemanticsError::Segmenter {
            name: "oracle".into(),
            message: format!(
                "no ground-truth labels for the frame at {} s",
                frame.timestamp_s
            ),
        })?;
        if truth.dimensions() != (frame.width(), frame.height()) {
            return Err(SemanticsError::Shape(format!(
                "ground truth is {:?} but the frame is {}x{}",
                truth.dimensions(),
                frame.width(),
                frame.height()
            )));
        }
        let key = self.frames;
        self.frames += 1;
        Ok(self.corrupt(&truth, key)?.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::ConfusionMatrix;

    fn truth() -> LabelImage {
        // Four vertical stripes of classes 1..4 with a void column.
        LabelImage::from_fn(160, 120, |x, _| if x < 4 { 0 } else { 1 + (x / 40) as u16 })
    }

    /// No errors configured: the oracle returns the truth with the configured confidence.
    #[test]
    fn perfect_oracle() {
        let labels = LabelSet::nyuv2_13();
        let config = OracleConfig {
            boundary_blobs: 0,
            label_noise: 0.0,
            ..OracleConfig::default()
        };
        let oracle = OracleSegmenter::new(labels, config, Box::new(|_| None));
        let (pred, probs) = oracle.corrupt(&truth(), 0).unwrap();
        assert_eq!(pred, truth());
        assert!((probs.pixel(50, 10).unwrap()[2] - 0.7).abs() < 1e-6);
        probs.validate().unwrap();
    }

    /// More noise, lower accuracy; the same key, the same output; another key, other errors.
    #[test]
    fn errors_are_controllable_and_seeded() {
        let labels = LabelSet::nyuv2_13();
        let accuracy = |noise: f32, blobs: usize| {
            let config = OracleConfig {
                label_noise: noise,
                boundary_blobs: blobs,
                ..OracleConfig::default()
            };
            let oracle = OracleSegmenter::new(labels.clone(), config, Box::new(|_| None));
            let (pred, _) = oracle.corrupt(&truth(), 3).unwrap();
            let mut m = ConfusionMatrix::new(14, Some(0));
            m.add_images(&truth(), &pred).unwrap();
            m.pixel_accuracy().unwrap()
        };
        let (a, b) = (accuracy(0.05, 10), accuracy(0.3, 40));
        assert!(a > b + 0.1, "{a} vs {b}");
        let oracle = OracleSegmenter::new(labels, OracleConfig::default(), Box::new(|_| None));
        assert_eq!(
            oracle.corrupt(&truth(), 1).unwrap().0,
            oracle.corrupt(&truth(), 1).unwrap().0
        );
        assert_ne!(
            oracle.corrupt(&truth(), 1).unwrap().0,
            oracle.corrupt(&truth(), 2).unwrap().0
        );
    }

    /// Confusion pairs move pixels of the true class to the chosen class, about at the rate.
    #[test]
    fn confusion_pairs() {
        let config = OracleConfig {
            boundary_blobs: 0,
            label_noise: 0.0,
            confusions: vec![(2, 3, 0.3)],
            ..OracleConfig::default()
        };
        let oracle = OracleSegmenter::new(LabelSet::nyuv2_13(), config, Box::new(|_| None));
        let (pred, _) = oracle.corrupt(&truth(), 0).unwrap();
        let mut m = ConfusionMatrix::new(14, Some(0));
        m.add_images(&truth(), &pred).unwrap();
        let moved = m.count(2, 3) as f64 / (m.count(2, 2) + m.count(2, 3)) as f64;
        assert!(moved > 0.1 && moved < 0.6, "{moved}");
        assert_eq!(m.count(1, 3), 0);
    }
}
