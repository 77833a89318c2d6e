//! Transposed convolutions (`group = 1`) of unpadded channel-last images.

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::dense::BLOCK_PIXELS;
use crate::gemm::gemm;
use crate::workspace::fit;
use crate::Activation;

/// A transposed convolution's weights (`group = 1`): `cin × (kh · kw · cout)` row-major,
/// columns in `(ky, kx, co)` order, and the bias.
#[derive(Debug, Clone)]
pub struct TransposedWeights {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Taps `[rows, columns]`.
    pub kernel: [usize; 2],
    /// Output steps per input pixel `[rows, columns]`.
    pub stride: [usize; 2],
    /// Steps between taps `[rows, columns]`.
    pub dilation: [usize; 2],
    /// `[top, left]` padding removed from the full output.
    pub pad_begin: [usize; 2],
    /// The weights (layout in the type doc).
    pub matrix: Vec<f32>,
    /// One per output channel.
    pub bias: Vec<f32>,
}

/// A transposed convolution of an `h × w × cin` image to `output` (`[oh, ow]`): one GEMM gives
/// every input pixel's contribution to each tap, and each output pixel gathers the taps that
/// land on it (`oy = iy · stride − pad + ky · dilation`), so output rows run in parallel
/// without scattered writes.
pub fn conv_transpose(
    input: &[f32],
    size: [usize; 2],
    output: [usize; 2],
    weights: &TransposedWeights,
    activation: Activation,
    out: Vec<f32>,
) -> Vec<f32> {
    let [h, w] = size;
    let [oh, ow] = output;
    let (cin, cout) = (weights.cin, weights.cout);
    let taps = weights.kernel[0] * weights.kernel[1];
    let width = taps * cout;
    let mut cols = vec![0.0f32; h * w * width];
    let rhs = MatRef::from_row_major_slice(&weights.matrix, cin, width);
    cols.par_chunks_mut(BLOCK_PIXELS * width)
        .enumerate()
        .for_each(|(b, block)| {
            let first = b * BLOCK_PIXELS;
            let rows = block.len() / width;
            let lhs =
                MatRef::from_row_major_slice(&input[first * cin..(first + rows) * cin], rows, cin);
            gemm(
                MatMut::from_row_major_slice_mut(block, rows, width),
                Accum::Replace,
                lhs,
                rhs,
                Par::Seq,
            );
        });
    // The input coordinate a tap of an output coordinate reads, on one axis.
    let source = |axis: usize, o: usize, k: usize, n: usize| -> Option<usize> {
        let t = (o + weights.pad_begin[axis]) as isize - (k * weights.dilation[axis]) as isize;
        let s = weights.stride[axis] as isize;
        (t >= 0 && t % s == 0 && ((t / s) as usize) < n).then(|| (t / s) as usize)
    };
    let mut out = fit(out, oh * ow * cout);
    out.par_chunks_mut(ow * cout)
        .enumerate()
        .for_each(|(oy, row)| {
            for (ox, px) in row.chunks_exact_mut(cout).enumerate() {
                px.copy_from_slice(&weights.bias);
                for ky in 0..weights.kernel[0] {
                    let Some(iy) = source(0, oy, ky, h) else {
                        continue;
                    };
                    for kx in 0..weights.kernel[1] {
                        let Some(ix) = source(1, ox, kx, w) else {
                            continue;
                        };
                        let at = (iy * w + ix) * width + (ky * weights.kernel[1] + kx) * cout;
                        px.iter_mut()
                            .zip(&cols[at..at + cout])
                            .for_each(|(o, &c)| *o += c);
                    }
                }
                activation.apply_slice(px);
            }
        });
    out
}
