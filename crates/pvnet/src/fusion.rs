//! Softmax weighted fusion of any number of score maps (paper, Sec. III-D), and the
//! equal-weight baseline.
//!
//! For `n` score maps `F¹ … Fⁿ ∈ ℝ^{c×h×w}`: concatenate them into `n·c` channels, apply a 1×1
//! convolution `W ∈ ℝ^{n·c × n·c × 1 × 1}`, take the softmax over all `n·c` channels at each
//! pixel, slice the result into `n` weight maps `W¹ … Wⁿ ∈ ℝ^{c×h×w}` and return
//! `Σ_j Fʲ ⊙ Wʲ`. As the paper states, the weights are non-negative and the `n·c` of them at a
//! pixel sum to one.
//!
//! One addition: the weighted sum is multiplied by `c`. With weights summing to one over all
//! `n·c` channels, uniform weights are `1/(n·c)` and the plain sum would shrink every score
//! `c`-fold (38× for SUN RGB-D), starving the layers below of gradient; times `c`, uniform
//! weights give exactly the mean of the maps — the equal-weight baseline — which is where the
//! stack starts (its 1×1 convolution is initialised near zero). The factor is a constant
//! temperature: it changes neither the weights nor the argmax.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};

/// How score maps are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FusionKind {
    /// The paper's learned, per-pixel softmax weights.
    SoftmaxWeighted,
    /// The mean of the maps (FCN-style equal weights), the baseline the paper compares with.
    EqualWeight,
}

/// A fusion stack for `inputs` score maps of `classes` channels.
#[derive(Module, Debug)]
pub struct Fusion {
    /// The 1×1 convolution over the concatenated maps (`None` for equal weights).
    pub(crate) conv: Option<Conv2d>,
    inputs: usize,
}

impl Fusion {
    /// A new stack; the softmax-weighted one starts near equal weights (a small random 1×1
    /// convolution).
    pub fn new(kind: FusionKind, inputs: usize, classes: usize, device: &Device) -> Self {
        let nc = inputs.max(1) * classes;
        let conv = (kind == FusionKind::SoftmaxWeighted).then(|| {
            Conv2dConfig::new([nc, nc], [1, 1])
                .with_initializer(burn::nn::Initializer::Normal {
                    mean: 0.0,
                    std: 0.01,
                })
                .init(device)
        });
        Self {
            conv,
            inputs: inputs.max(1),
        }
    }

    /// The weights `[W¹ … Wⁿ]` concatenated over channels (softmax-weighted stacks only).
    ///
    /// # Shapes
    /// - `maps`: `n` tensors `[batch, c, h, w]` → `[batch, n·c, h, w]`
    pub fn weights(&self, maps: &[Tensor<4>]) -> Option<Tensor<4>> {
        let conv = self.conv.as_ref()?;
        let cat = Tensor::cat(maps.to_vec(), 1);
        Some(softmax(conv.forward(cat), 1))
    }

    /// Fuses the maps.
    ///
    /// # Shapes
    /// - `maps`: `n` tensors `[batch, c, h, w]` (n as built) → `[batch, c, h, w]`
    pub fn forward(&self, maps: Vec<Tensor<4>>) -> Tensor<4> {
        let n = maps.len().max(1);
        let Some([_, c, _, _]) = maps.first().map(|m| m.dims()) else {
            return Tensor::empty([0, 0, 0, 0], &Device::default());
        };
        match self.weights(&maps) {
            Some(w) => {
                let mut sum: Option<Tensor<4>> = None;
                for (j, f) in maps.into_iter().enumerate() {
                    let term = f * w.clone().narrow(1, j * c, c);
                    sum = Some(match sum {
                        Some(s) => s + term,
                        None => term,
                    });
                }
                sum.map(|s| s * c as f32).unwrap_or(w)
            }
            None => {
                let mut it = maps.into_iter();
                let first = it.next();
                let sum = it.fold(first, |acc, m| acc.map(|a| a + m));
                match sum {
                    Some(s) => s / n as f32,
                    None => Tensor::empty([0, 0, 0, 0], &Device::default()),
                }
            }
        }
    }

    /// Score maps this stack was built for.
    pub fn inputs(&self) -> usize {
        self.inputs
    }
}
