//! The class-weighted negative log-likelihood (paper, Sec. III-E).
//!
//! Class `j` with pixel frequency `p_j` in the training set weighs `2^⌈log10(δ / p_j)⌉` with
//! δ = 2.5 %: a class at 2.5 % or more weighs at most 1, one at 0.25 % weighs 2, at 0.025 % 4.
//! Void pixels are ignored. The loss is the weighted sum over pixels divided by the number of
//! non-void pixels (the paper writes the sum; the mean keeps the learning rate independent of
//! the image size and batch).

use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor};

/// The paper's δ.
pub const DELTA: f64 = 0.025;

/// Loss weights from class frequencies (fractions of labelled pixels; absent classes weigh 0).
pub fn class_weights(frequencies: &[f64], delta: f64) -> Vec<f32> {
    frequencies
        .iter()
        .map(|&p| {
            if p > 0.0 && p.is_finite() {
                2f64.powf((delta / p).log10().ceil()) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// Pixel frequency of each class over label images (void, if given, left out; ids at or
/// beyond `classes` are ignored).
pub fn class_frequencies<'a>(
    labels: impl IntoIterator<Item = &'a [u16]>,
    classes: usize,
    void: Option<u16>,
) -> Vec<f64> {
    let mut counts = vec![0u64; classes];
    for image in labels {
        for &l in image {
            if Some(l) != void {
                if let Some(c) = counts.get_mut(l as usize) {
                    *c += 1;
                }
            }
        }
    }
    let total: u64 = counts.iter().sum();
    counts
        .iter()
        .map(|&c| {
            if total > 0 {
                c as f64 / total as f64
            } else {
                0.0
            }
        })
        .collect()
}

/// The weighted NLL of `scores` (logits) against `labels`.
///
/// # Shapes
/// - `scores`: `[batch, classes, h, w]`
/// - `labels`: `[batch, h, w]` class ids (any id < classes); `mask`: `[batch, h, w]`, 1 where
///   the pixel counts (not void), 0 elsewhere
/// - `weights`: `[classes]`
/// - output: `[1]`
pub fn weighted_nll(
    scores: Tensor<4>,
    labels: Tensor<3, Int>,
    mask: Tensor<3>,
    weights: Tensor<1>,
) -> Tensor<1> {
    let [b, c, h, w] = scores.dims();
    let log_p = log_softmax(scores, 1);
    let index = labels.clone().reshape([b, 1, h, w]);
    let picked = log_p.gather(1, index).reshape([b, h, w]);
    let per_pixel_weight = weights
        .reshape([1, c])
        .repeat_dim(0, b * h * w)
        .gather(1, labels.reshape([b * h * w, 1]))
        .reshape([b, h, w]);
    let weighted = -(picked * per_pixel_weight * mask.clone());
    let count = mask.sum().clamp_min(1.0);
    weighted.sum() / count
}
