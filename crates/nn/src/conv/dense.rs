//! Dense (`group = 1`) convolutions of unpadded channel-last images by `im2col` and GEMM.
//!
//! The output is cut into blocks of [`BLOCK_PIXELS`] pixels, one block per rayon task: a
//! block's `im2col` rows (none for 1×1 convolutions, which read the image itself), one GEMM on
//! faer's kernels into the output, then bias and activation while the block is in cache.

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use pvmap_core::multiversion;

use crate::gemm::gemm;
use crate::workspace::fit;
use crate::{Activation, Window};

/// Output pixels per convolution block (rows of its GEMM): measured on the ADE20K model at
/// 513×513 (`pvmap bench onnx`), 1024 beat 128–512 and 2048 by 4–10 %.
pub const BLOCK_PIXELS: usize = 1024;

/// A dense (`group = 1`) convolution's weights: `(kh · kw · cin) × cout`, rows in
/// `(dy, dx, ci)` order, and the bias.
#[derive(Debug, Clone)]
pub struct DenseWeights {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// The weights (layout in the type doc).
    pub matrix: Vec<f32>,
    /// One per output channel.
    pub bias: Vec<f32>,
    /// The same weights as int8 codes, where the model's are and integer arithmetic is on
    /// (`crate::int8`): then the convolution runs on them instead of `matrix`.
    pub quantised: Option<Box<super::int8::QuantisedDense>>,
}

/// A dense convolution of an `h × w × cin` image.
pub fn conv_dense(
    input: &[f32],
    window: &Window,
    weights: &DenseWeights,
    activation: Activation,
    out: Vec<f32>,
) -> Vec<f32> {
    if let Some(q) = &weights.quantised {
        return super::int8::conv_dense(input, window, q, &weights.bias, activation, out);
    }
    let [oh, ow] = window.output;
    let (cin, cout) = (weights.cin, weights.cout);
    let taps = window.kernel[0] * window.kernel[1];
    let depth = taps * cin;
    let pointwise = taps == 1
        && window.stride == [1, 1]
        && window.pad_begin == [0, 0]
        && window.input == window.output;
    let pixels = oh * ow;
    let mut out = fit(out, pixels * cout);
    let rhs = MatRef::from_row_major_slice(&weights.matrix, depth, cout);
    out.par_chunks_mut(BLOCK_PIXELS * cout)
        .enumerate()
        .for_each_init(Vec::new, |cols, (b, block)| {
            let first = b * BLOCK_PIXELS;
            let rows = block.len() / cout;
            let dst = MatMut::from_row_major_slice_mut(block, rows, cout);
            if pointwise {
                let lhs = MatRef::from_row_major_slice(
                    &input[first * cin..(first + rows) * cin],
                    rows,
                    cin,
                );
                gemm(dst, Accum::Replace, lhs, rhs, Par::Seq);
            } else {
                im2col(input, window, cin, first, rows, cols);
                let lhs = MatRef::from_row_major_slice(cols, rows, depth);
                gemm(dst, Accum::Replace, lhs, rhs, Par::Seq);
            }
            epilogue(block, &weights.bias, activation);
        });
    out
}

/// The `im2col` rows of output pixels `first .. first + rows` of a convolution over `cin`
/// channels: each row the taps `(dy, dx, ci)` it reads, zeros in the padding.
pub fn im2col(
    input: &[f32],
    window: &Window,
    cin: usize,
    first: usize,
    rows: usize,
    cols: &mut Vec<f32>,
) {
    let depth = window.kernel[0] * window.kernel[1] * cin;
    let ow = window.output[1];
    cols.clear();
    cols.resize(rows * depth, 0.0);
    for (r, col) in cols.chunks_exact_mut(depth).enumerate() {
        let (oy, ox) = ((first + r) / ow, (first + r) % ow);
        window.for_each_tap(oy, ox, |tap, pixel| {
            col[tap * cin..(tap + 1) * cin].copy_from_slice(&input[pixel * cin..(pixel + 1) * cin]);
        });
    }
}

multiversion! {
    /// Bias and activation on a block of pixels.
    pub fn epilogue(block: &mut [f32], bias: &[f32], activation: Activation) {
        let c = bias.len();
        for px in block.chunks_exact_mut(c) {
            for (v, &b) in px.iter_mut().zip(bias) {
                *v += b;
            }
            activation.apply_slice(px);
        }
    }
}
