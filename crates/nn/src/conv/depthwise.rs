//! Depthwise convolutions (`group = cin = cout`) of unpadded channel-last images: per output
//! row, tap by tap, each tap one multiply-add over the pixel's channels (contiguous, so the
//! compiler vectorises them).

use rayon::prelude::*;

use pvmap_core::multiversion;

use crate::workspace::fit;
use crate::{Activation, Window};

/// A depthwise convolution's weights (`group = cin = cout`): `kh · kw` taps of `c` values.
#[derive(Debug, Clone)]
pub struct DepthwiseWeights {
    /// Channels (in and out).
    pub channels: usize,
    /// `kh · kw` taps of `channels` values.
    pub taps: Vec<f32>,
    /// One per output channel.
    pub bias: Vec<f32>,
}

/// A depthwise convolution of an `h × w × c` image.
pub fn conv_depthwise(
    input: &[f32],
    window: &Window,
    weights: &DepthwiseWeights,
    activation: Activation,
    out: Vec<f32>,
) -> Vec<f32> {
    let [oh, ow] = window.output;
    let c = weights.channels;
    let mut out = fit(out, oh * ow * c);
    out.par_chunks_mut(ow * c)
        .enumerate()
        .for_each(|(oy, row)| depthwise_row(input, window, weights, activation, oy, row));
    out
}

multiversion! {
    /// One output row of a depthwise convolution: per output pixel, its taps accumulated while
    /// the pixel's channels stay in L1.
    fn depthwise_row(
        input: &[f32],
        window: &Window,
        weights: &DepthwiseWeights,
        activation: Activation,
        oy: usize,
        row: &mut [f32],
    ) {
        let c = weights.channels;
        for (ox, px) in row.chunks_exact_mut(c).enumerate() {
            px.copy_from_slice(&weights.bias);
            window.for_each_tap(oy, ox, |tap, pixel| {
                let tap = &weights.taps[tap * c..][..c];
                let src = &input[pixel * c..][..c];
                for ((o, &s), &w) in px.iter_mut().zip(src).zip(tap) {
                    *o += s * w;
                }
            });
            activation.apply_slice(px);
        }
    }
}
