//! burn's `Conv2d` and `BatchNorm` read into the engine's layers ([`PaddedConv`],
//! [`BatchNorm`](pvmap_nn::BatchNorm)); the fold itself is the engine's one
//! ([`pvmap_nn::batch_norm`]).

use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, PaddingConfig2d};
use pvmap_nn::PaddedConv;

use super::{param, values};
use crate::{PvNetError, Result};

/// A burn batch norm (eval mode) as the engine's per-channel affine map.
pub(super) fn norm_affine(norm: &BatchNorm, channels: usize) -> Result<pvmap_nn::BatchNorm> {
    let gamma = param(&norm.gamma, "batch norm gamma")?;
    let beta = param(&norm.beta, "batch norm beta")?;
    let mean = values(norm.running_mean.value(), "batch norm mean")?;
    let var = values(norm.running_var.value(), "batch norm variance")?;
    if gamma.len() != channels {
        return Err(PvNetError::Config(format!(
            "batch norm of {} channels after a layer of {channels}",
            gamma.len()
        )));
    }
    pvmap_nn::BatchNorm::new(&gamma, &beta, &mean, &var, norm.epsilon)
        .map_err(|e| PvNetError::Config(e.to_string()))
}

/// A `k×k` convolution of burn (stride 1 or 2, "same" padding) with its batch norm folded in
/// and an optional ReLU.
pub(super) fn conv_from_burn(
    conv: &Conv2d,
    norm: Option<&BatchNorm>,
    relu: bool,
) -> Result<PaddedConv> {
    let weight = conv.weight.val();
    let [cout, cin, kh, kw] = weight.dims();
    let k = kh;
    let padding_ok = match conv.padding {
        PaddingConfig2d::Same => true,
        PaddingConfig2d::Valid => k == 1,
        PaddingConfig2d::Explicit(t, l, b, r) => [t, l, b, r] == [k / 2; 4],
    };
    if kh != kw
        || k % 2 == 0
        || !(conv.stride == [1, 1] || conv.stride == [2, 2])
        || conv.dilation != [1, 1]
        || conv.groups != 1
        || !padding_ok
    {
        return Err(PvNetError::Config(format!(
            "the CPU engine runs square odd kernels with stride 1 or 2 and same padding; \
             got {kh}x{kw}, stride {:?}, dilation {:?}, groups {}",
            conv.stride, conv.dilation, conv.groups
        )));
    }
    let w = values(weight, "convolution weight")?;
    let bias = match &conv.bias {
        Some(b) => param(b, "convolution bias")?,
        None => vec![0.0; cout],
    };
    let norm = norm.map(|n| norm_affine(n, cout)).transpose()?;
    PaddedConv::new(k, cin, cout, conv.stride[0], relu, &w, &bias, norm.as_ref())
        .map_err(|e| PvNetError::Config(e.to_string()))
}
