//! The class-weighted negative log-likelihood (paper, Sec. III-E).
//!
//! Class `j` with pixel frequency `p_j` in the training set weighs `2^⌈log10(δ / p_j)⌉` with
//! δ = 2.5 % ([`class_weights`], shared with the semantics crate's metrics): a class at 2.5 % or more weighs at most 1, one at 0.25 % weighs 2, at 0.025 % 4.
//! Void pixels are ignored. The loss is the weighted sum over pixels divided by the number of
//! non-void pixels (the paper writes the sum; the mean keeps the learning rate independent of
//! the image size and batch).

use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor};

pub use pvmap_semantics::metrics::{class_weights, CLASS_WEIGHT_DELTA};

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
