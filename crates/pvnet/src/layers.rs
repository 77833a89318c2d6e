//! Building blocks: `Conv + BN + ReLU` in 2D (images) and 1D (per-point MLPs).

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// A `k×k` convolution (stride 1, "same" padding), batch norm and ReLU.
#[derive(Module, Debug)]
pub struct ConvBnRelu {
    pub(crate) conv: Conv2d,
    pub(crate) norm: BatchNorm,
}

impl ConvBnRelu {
    /// `channels_in → channels_out` with a `kernel × kernel` kernel.
    pub fn new(channels_in: usize, channels_out: usize, kernel: usize, device: &Device) -> Self {
        Self {
            conv: Conv2dConfig::new([channels_in, channels_out], [kernel, kernel])
                .with_padding(PaddingConfig2d::Same)
                .init(device),
            norm: BatchNormConfig::new(channels_out).init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[batch, channels_in, h, w]` → `[batch, channels_out, h, w]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.norm.forward(self.conv.forward(x)))
    }
}

/// A 1×1 convolution producing class scores (no normalisation, no activation).
#[derive(Module, Debug)]
pub struct Score {
    pub(crate) conv: Conv2d,
}

impl Score {
    /// `channels_in → classes`.
    pub fn new(channels_in: usize, classes: usize, device: &Device) -> Self {
        Self {
            conv: Conv2dConfig::new([channels_in, classes], [1, 1]).init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[batch, channels_in, h, w]` → `[batch, classes, h, w]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.conv.forward(x)
    }
}

/// A shared per-point MLP layer: a 1×1 convolution over points, batch norm and ReLU.
#[derive(Module, Debug)]
pub struct PointMlp {
    pub(crate) conv: Conv1d,
    pub(crate) norm: BatchNorm,
}

impl PointMlp {
    /// `channels_in → channels_out` per point.
    pub fn new(channels_in: usize, channels_out: usize, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(channels_in, channels_out, 1).init(device),
            norm: BatchNormConfig::new(channels_out).init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[batch, channels_in, points]` → `[batch, channels_out, points]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        relu(self.norm.forward(self.conv.forward(x)))
    }
}

/// Resizes score or feature maps bilinearly (half-pixel centres).
///
/// # Shapes
/// - `x`: `[batch, channels, h, w]` → `[batch, channels, size[0], size[1]]`
pub fn resize(x: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if [h, w] == size {
        return x;
    }
    burn::nn::interpolate::Interpolate2dConfig::new()
        .with_output_size(Some(size))
        .with_mode(burn::nn::interpolate::InterpolateMode::Linear)
        .with_align_corners(false)
        .init()
        .forward(x)
}
