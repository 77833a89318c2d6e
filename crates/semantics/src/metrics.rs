//! Segmentation metrics over a confusion matrix, as FCN (Long et al.) and the paper define them.
//!
//! With `n_ij` the number of pixels of ground-truth class `i` predicted as `j` and
//! `t_i = Σ_j n_ij`:
//! - pixel accuracy `Σ_i n_ii / Σ_i t_i`;
//! - mean accuracy `(1/n_cl) Σ_i n_ii / t_i` over classes present in the ground truth;
//! - mean IoU `(1/n_cl) Σ_i n_ii / (t_i + Σ_j n_ji − n_ii)` over classes present in the ground
//!   truth or the prediction (a class predicted but absent scores 0 and counts).
//!
//! Pixels whose ground truth is void are ignored; a void *prediction* of a non-void pixel
//! counts as wrong. The void class itself is never averaged.

use pvmap_core::LabelImage;

use crate::error::{Result, SemanticsError};

/// A square confusion matrix: rows ground truth, columns prediction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfusionMatrix {
    classes: usize,
    void: Option<u16>,
    counts: Vec<u64>,
}

impl ConfusionMatrix {
    /// An empty matrix over `classes` ids, ignoring ground truth `void`.
    pub fn new(classes: usize, void: Option<u16>) -> Self {
        Self {
            classes,
            void,
            counts: vec![0; classes * classes],
        }
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The count of ground truth `gt` predicted as `predicted`.
    pub fn count(&self, gt: u16, predicted: u16) -> u64 {
        let (i, j) = (usize::from(gt), usize::from(predicted));
        if i < self.classes && j < self.classes {
            self.counts[i * self.classes + j]
        } else {
            0
        }
    }

    /// Adds one pixel.
    pub fn add_pixel(&mut self, gt: u16, predicted: u16) -> Result<()> {
        if Some(gt) == self.void {
            return Ok(());
        }
        let (i, j) = (usize::from(gt), usize::from(predicted));
        if i >= self.classes || j >= self.classes {
            return Err(SemanticsError::Shape(format!(
                "label {} is outside the {} classes",
                i.max(j),
                self.classes
            )));
        }
        self.counts[i * self.classes + j] += 1;
        Ok(())
    }

    /// Adds every pixel of a ground-truth / prediction pair of the same size.
    pub fn add_images(&mut self, gt: &LabelImage, predicted: &LabelImage) -> Result<()> {
        if gt.dimensions() != predicted.dimensions() {
            return Err(SemanticsError::Shape(format!(
                "ground truth is {:?} but prediction is {:?}",
                gt.dimensions(),
                predicted.dimensions()
            )));
        }
        for (&g, &p) in gt.as_slice().iter().zip(predicted.as_slice()) {
            self.add_pixel(g, p)?;
        }
        Ok(())
    }

    /// Adds another matrix (e.g. of another frame).
    pub fn merge(&mut self, other: &ConfusionMatrix) -> Result<()> {
        if other.classes != self.classes || other.void != self.void {
            return Err(SemanticsError::Shape(format!(
                "cannot merge a {}-class matrix into a {}-class one",
                other.classes, self.classes
            )));
        }
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        Ok(())
    }

    fn row_sum(&self, i: usize) -> u64 {
        self.counts[i * self.classes..(i + 1) * self.classes]
            .iter()
            .sum()
    }

    fn col_sum(&self, j: usize) -> u64 {
        (0..self.classes)
            .map(|i| self.counts[i * self.classes + j])
            .sum()
    }

    fn scored_classes(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.classes).filter(move |&i| self.void != Some(i as u16))
    }

    /// Pixel accuracy; `None` with no counted pixel.
    pub fn pixel_accuracy(&self) -> Option<f64> {
        let total: u64 = self.counts.iter().sum();
        let correct: u64 = (0..self.classes)
            .map(|i| self.counts[i * self.classes + i])
            .sum();
        (total > 0).then(|| correct as f64 / total as f64)
    }

    /// Per-class accuracy `n_ii / t_i`; `None` for classes absent from the ground truth.
    pub fn class_accuracy(&self) -> Vec<Option<f64>> {
        (0..self.classes)
            .map(|i| {
                let t = self.row_sum(i);
                (t > 0 && self.void != Some(i as u16))
                    .then(|| self.counts[i * self.classes + i] as f64 / t as f64)
            })
            .collect()
    }

    /// Per-class IoU; `None` for the void class and classes in neither ground truth nor
    /// prediction.
    pub fn class_iou(&self) -> Vec<Option<f64>> {
        (0..self.classes)
            .map(|i| {
                let n_ii = self.counts[i * self.classes + i];
                let union = self.row_sum(i) + self.col_sum(i) - n_ii;
                (union > 0 && self.void != Some(i as u16)).then(|| n_ii as f64 / union as f64)
            })
            .collect()
    }

    /// Mean of the defined per-class accuracies.
    pub fn mean_accuracy(&self) -> Option<f64> {
        mean_defined(&self.class_accuracy())
    }

    /// Mean IoU over the classes present in the ground truth only (a class predicted but
    /// absent does not count): the convention of many mapping papers, next to FCN's.
    pub fn mean_iou_present(&self) -> Option<f64> {
        let ious = self.class_iou();
        mean_defined(
            &self
                .scored_classes()
                .filter(|&i| self.row_sum(i) > 0)
                .map(|i| ious[i])
                .collect::<Vec<_>>(),
        )
    }

    /// Mean of the defined per-class IoUs.
    pub fn mean_iou(&self) -> Option<f64> {
        let ious = self.class_iou();
        mean_defined(&self.scored_classes().map(|i| ious[i]).collect::<Vec<_>>())
    }
}

fn mean_defined(values: &[Option<f64>]) -> Option<f64> {
    let defined: Vec<f64> = values.iter().flatten().copied().collect();
    (!defined.is_empty()).then(|| defined.iter().sum::<f64>() / defined.len() as f64)
}

/// The paper's class weight threshold δ (2.5 %).
pub const CLASS_WEIGHT_DELTA: f64 = 0.025;

/// Loss weights `w_j = 2^⌈log10(δ / p_j)⌉` from per-class pixel counts, `p_j` the class's
/// frequency among non-void pixels; void and absent classes get weight 0.
pub fn class_weights(counts: &[u64], void: Option<u16>, delta: f64) -> Vec<f64> {
    let total: u64 = counts
        .iter()
        .enumerate()
        .filter(|(i, _)| void != Some(*i as u16))
        .map(|(_, c)| c)
        .sum();
    counts
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            if c == 0 || total == 0 || void == Some(i as u16) {
                0.0
            } else {
                let p = c as f64 / total as f64;
                2f64.powf((delta / p).log10().ceil())
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hand-computed 3-class case (void = 0).
    ///
    /// gt:   1 1 1 2 2 0
    /// pred: 1 1 2 2 0 1
    /// Counted (gt ≠ void): (1,1)×2, (1,2)×1, (2,2)×1, (2,0)×1.
    /// pixel acc 3/5; acc_1 = 2/3, acc_2 = 1/2; IoU_1 = 2/3, IoU_2 = 1/(2+2−1) = 1/3.
    #[test]
    fn hand_computed() {
        let gt = LabelImage::from_vec(6, 1, vec![1, 1, 1, 2, 2, 0]).unwrap();
        let pred = LabelImage::from_vec(6, 1, vec![1, 1, 2, 2, 0, 1]).unwrap();
        let mut m = ConfusionMatrix::new(3, Some(0));
        m.add_images(&gt, &pred).unwrap();
        assert_eq!(m.pixel_accuracy(), Some(0.6));
        assert!((m.mean_accuracy().unwrap() - (2.0 / 3.0 + 0.5) / 2.0).abs() < 1e-12);
        assert!((m.mean_iou().unwrap() - (2.0 / 3.0 + 1.0 / 3.0) / 2.0).abs() < 1e-12);
        // A class predicted but absent from the ground truth counts for FCN's mean only.
        let mut h = ConfusionMatrix::new(4, Some(0));
        h.add_images(&gt, &pred).unwrap();
        h.add_pixel(1, 3).unwrap();
        let (iou1, iou2) = (2.0 / 4.0, 1.0 / 3.0);
        assert!((h.mean_iou().unwrap() - (iou1 + iou2 + 0.0) / 3.0).abs() < 1e-12);
        assert!((h.mean_iou_present().unwrap() - (iou1 + iou2) / 2.0).abs() < 1e-12);
        assert_eq!(m.class_iou()[0], None);
    }

    /// Merging two halves equals counting the whole.
    #[test]
    fn merge_equals_whole() {
        let gt = LabelImage::from_vec(4, 1, vec![1, 2, 2, 1]).unwrap();
        let pred = LabelImage::from_vec(4, 1, vec![1, 1, 2, 2]).unwrap();
        let mut whole = ConfusionMatrix::new(3, None);
        whole.add_images(&gt, &pred).unwrap();
        let mut a = ConfusionMatrix::new(3, None);
        let mut b = ConfusionMatrix::new(3, None);
        for i in 0..4u32 {
            let target = if i < 2 { &mut a } else { &mut b };
            target
                .add_pixel(*gt.get(i, 0).unwrap(), *pred.get(i, 0).unwrap())
                .unwrap();
        }
        a.merge(&b).unwrap();
        assert_eq!(a, whole);
        assert!(a.add_pixel(5, 1).is_err());
    }

    /// Weights: a class at 25 % gets 2^⌈log10(0.1)⌉ = 2^−1, one at 0.25 % gets 2^1.
    #[test]
    fn weights() {
        let w = class_weights(&[1000, 2500, 7475, 25], Some(0), CLASS_WEIGHT_DELTA);
        assert_eq!(w, vec![0.0, 0.5, 0.5, 2.0]);
    }
}
