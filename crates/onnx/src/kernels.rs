//! The engine's operators on channel-last (`h × w × c`) `f32` images of one batch.
//!
//! Convolutions are cut into blocks of output rows, one block per rayon task: a block's
//! `im2col` rows (none for 1×1 convolutions, which read the image itself), one GEMM on faer's
//! kernels into the output, then bias and activation while the block is in cache. Depthwise
//! convolutions run per output row, tap by tap, each tap one multiply-add over the row's
//! channels (contiguous, so the compiler vectorises them).

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Output pixels per convolution block (rows of its GEMM): measured on the ADE20K model at
/// 513×513 (`pvmap bench onnx`), 1024 beat 128–512 and 2048 by 4–10 %.
pub(crate) const BLOCK_PIXELS: usize = 1024;

use pvmap_core::multiversion;

/// An activation applied in place after an operator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Activation {
    /// None.
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `min(max(x, lo), hi)`.
    Clip(f32, f32),
    /// `1 / (1 + e^{-x})`.
    Sigmoid,
    /// `max(0, min(1, αx + β))`.
    HardSigmoid(f32, f32),
    /// `x · max(0, min(1, x/6 + 1/2))`.
    HardSwish,
    /// `x` for `x ≥ 0`, else `αx`.
    LeakyRelu(f32),
}

impl Activation {
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Self::Identity => x,
            Self::Relu => x.max(0.0),
            Self::Clip(lo, hi) => x.max(lo).min(hi),
            Self::Sigmoid => 1.0 / (1.0 + (-x).exp()),
            Self::HardSigmoid(a, b) => (a * x + b).clamp(0.0, 1.0),
            Self::HardSwish => x * (x / 6.0 + 0.5).clamp(0.0, 1.0),
            Self::LeakyRelu(a) => {
                if x >= 0.0 {
                    x
                } else {
                    a * x
                }
            }
        }
    }

    /// The activation on every value of `xs` (the common ones as plain loops the compiler
    /// vectorises).
    #[inline(always)]
    pub fn apply_slice(self, xs: &mut [f32]) {
        match self {
            Self::Identity => {}
            Self::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
            Self::Clip(lo, hi) => xs.iter_mut().for_each(|x| *x = x.max(lo).min(hi)),
            other => xs.iter_mut().for_each(|x| *x = other.apply(*x)),
        }
    }
}

/// `buffer` resized to `len` without clearing what it holds: every kernel writes each value
/// of its output, so stale values are never read (a reused buffer's pages are already mapped,
/// which is the point: fresh ones fault in one page at a time).
pub(crate) fn fit(mut buffer: Vec<f32>, len: usize) -> Vec<f32> {
    if buffer.len() >= len {
        buffer.truncate(len);
    } else {
        buffer.resize(len, 0.0);
    }
    buffer
}

/// `dst = lhs · rhs` on faer's GEMM, one thread, then the upper vector state cleared (faer's
/// x86 kernels return without `vzeroupper`; see `pvmap_core::cpu`).
fn gemm(dst: MatMut<'_, f32>, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) {
    matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
    pvmap_core::cpu::clear_upper_vector_state();
}

/// Where a convolution or pool reads: kernel, stride, dilation and padding per axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Window {
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub dilation: [usize; 2],
    /// `[top, left]`.
    pub pad_begin: [usize; 2],
    /// Input and output sizes `[h, w]`.
    pub input: [usize; 2],
    pub output: [usize; 2],
}

impl Window {
    /// The input coordinate of output `o`, tap `k`, on `axis` (`None` in the padding).
    #[inline]
    fn source(&self, axis: usize, o: usize, k: usize) -> Option<usize> {
        let i = (o * self.stride[axis] + k * self.dilation[axis]) as isize
            - self.pad_begin[axis] as isize;
        (i >= 0 && (i as usize) < self.input[axis]).then_some(i as usize)
    }
}

/// A dense (`group = 1`) convolution's weights: `(kh · kw · cin) × cout`, rows in
/// `(dy, dx, ci)` order, and the bias.
#[derive(Debug, Clone)]
pub(crate) struct DenseWeights {
    pub cin: usize,
    pub cout: usize,
    pub matrix: Vec<f32>,
    pub bias: Vec<f32>,
    /// The same weights as int8 codes, where the model's are and integer arithmetic is on
    /// (`crate::int8`): then the convolution runs on them instead of `matrix`.
    pub quantised: Option<Box<crate::int8::QuantisedDense>>,
}

/// A dense convolution of an `h × w × cin` image.
pub(crate) fn conv_dense(
    input: &[f32],
    window: &Window,
    weights: &DenseWeights,
    activation: Activation,
    out: Vec<f32>,
) -> Vec<f32> {
    if let Some(q) = &weights.quantised {
        return crate::int8::conv_dense(input, window, q, &weights.bias, activation, out);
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
                gemm(dst, lhs, rhs);
            } else {
                im2col(input, window, cin, first, rows, cols);
                let lhs = MatRef::from_row_major_slice(cols, rows, depth);
                gemm(dst, lhs, rhs);
            }
            epilogue(block, &weights.bias, activation);
        });
    out
}

/// The `im2col` rows of output pixels `first .. first + rows` of a convolution over `cin`
/// channels: each row the taps `(dy, dx, ci)` it reads, zeros in the padding.
pub(crate) fn im2col(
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
        for dy in 0..window.kernel[0] {
            let Some(iy) = window.source(0, oy, dy) else {
                continue;
            };
            for dx in 0..window.kernel[1] {
                let Some(ix) = window.source(1, ox, dx) else {
                    continue;
                };
                let at = (dy * window.kernel[1] + dx) * cin;
                let src = (iy * window.input[1] + ix) * cin;
                col[at..at + cin].copy_from_slice(&input[src..src + cin]);
            }
        }
    }
}

multiversion! {
    /// Bias and activation on a block of pixels.
    pub(crate) fn epilogue(block: &mut [f32], bias: &[f32], activation: Activation) {
        let c = bias.len();
        for px in block.chunks_exact_mut(c) {
            for (v, &b) in px.iter_mut().zip(bias) {
                *v += b;
            }
            activation.apply_slice(px);
        }
    }
}

/// A transposed convolution's weights (`group = 1`): `cin × (kh · kw · cout)` row-major,
/// columns in `(ky, kx, co)` order, and the bias.
#[derive(Debug, Clone)]
pub(crate) struct TransposedWeights {
    pub cin: usize,
    pub cout: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub dilation: [usize; 2],
    /// `[top, left]` padding removed from the full output.
    pub pad_begin: [usize; 2],
    pub matrix: Vec<f32>,
    pub bias: Vec<f32>,
}

/// A transposed convolution of an `h × w × cin` image to `output` (`[oh, ow]`): one GEMM gives
/// every input pixel's contribution to each tap, and each output pixel gathers the taps that
/// land on it (`oy = iy · stride − pad + ky · dilation`), so output rows run in parallel
/// without scattered writes.
pub(crate) fn conv_transpose(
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
                lhs,
                rhs,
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

/// A depthwise convolution's weights (`group = cin = cout`): `kh · kw` taps of `c` values.
#[derive(Debug, Clone)]
pub(crate) struct DepthwiseWeights {
    pub channels: usize,
    pub taps: Vec<f32>,
    pub bias: Vec<f32>,
}

/// A depthwise convolution of an `h × w × c` image.
pub(crate) fn conv_depthwise(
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
            for dy in 0..window.kernel[0] {
                let Some(iy) = window.source(0, oy, dy) else {
                    continue;
                };
                for dx in 0..window.kernel[1] {
                    let Some(ix) = window.source(1, ox, dx) else {
                        continue;
                    };
                    let tap = &weights.taps[(dy * window.kernel[1] + dx) * c..][..c];
                    let src = &input[(iy * window.input[1] + ix) * c..][..c];
                    for ((o, &s), &w) in px.iter_mut().zip(src).zip(tap) {
                        *o += s * w;
                    }
                }
            }
            activation.apply_slice(px);
        }
    }
}

/// Max or average pooling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PoolKind {
    Max,
    /// Average; `true` counts the padding in the divisor.
    Average(bool),
}

/// A `k × k` pool of an `h × w × c` image.
pub(crate) fn pool(
    input: &[f32],
    c: usize,
    window: &Window,
    kind: PoolKind,
    out: Vec<f32>,
) -> Vec<f32> {
    let [oh, ow] = window.output;
    let mut out = fit(out, oh * ow * c);
    out.par_chunks_mut(ow * c)
        .enumerate()
        .for_each(|(oy, row)| {
            for (ox, px) in row.chunks_exact_mut(c).enumerate() {
                let init = if kind == PoolKind::Max {
                    f32::NEG_INFINITY
                } else {
                    0.0
                };
                px.iter_mut().for_each(|v| *v = init);
                let mut count = 0usize;
                for dy in 0..window.kernel[0] {
                    let Some(iy) = window.source(0, oy, dy) else {
                        continue;
                    };
                    for dx in 0..window.kernel[1] {
                        let Some(ix) = window.source(1, ox, dx) else {
                            continue;
                        };
                        count += 1;
                        let src = &input[(iy * window.input[1] + ix) * c..][..c];
                        match kind {
                            PoolKind::Max => {
                                px.iter_mut().zip(src).for_each(|(o, &s)| *o = o.max(s))
                            }
                            PoolKind::Average(_) => {
                                px.iter_mut().zip(src).for_each(|(o, &s)| *o += s)
                            }
                        }
                    }
                }
                if let PoolKind::Average(with_pad) = kind {
                    let n = if with_pad {
                        window.kernel[0] * window.kernel[1]
                    } else {
                        count.max(1)
                    };
                    let inv = 1.0 / n as f32;
                    px.iter_mut().for_each(|v| *v *= inv);
                }
            }
        });
    out
}

/// The mean over all pixels of an `h × w × c` image: `c` values.
pub(crate) fn global_average(input: &[f32], c: usize) -> Vec<f32> {
    let pixels = (input.len() / c.max(1)).max(1);
    let sums = input
        .par_chunks(c * 1024)
        .map(|chunk| {
            let mut s = vec![0.0f64; c];
            for px in chunk.chunks_exact(c) {
                s.iter_mut().zip(px).for_each(|(a, &v)| *a += f64::from(v));
            }
            s
        })
        .reduce(
            || vec![0.0f64; c],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        );
    sums.into_iter()
        .map(|s| (s / pixels as f64) as f32)
        .collect()
}

/// How output coordinates map to input coordinates in a resize (ONNX's
/// `coordinate_transformation_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Coordinates {
    HalfPixel,
    PytorchHalfPixel,
    AlignCorners,
    Asymmetric,
    TfHalfPixelForNn,
}

/// How a resize picks or blends input pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Interpolation {
    Linear,
    /// Nearest, with ONNX's `nearest_mode`: round half down, round half up, floor, ceil.
    Nearest(NearestMode),
}

/// ONNX's `nearest_mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NearestMode {
    RoundPreferFloor,
    RoundPreferCeil,
    Floor,
    Ceil,
}

/// Per output coordinate on one axis: the two input indices and the second one's weight.
pub(crate) fn axis_taps(
    input: usize,
    output: usize,
    scale: f32,
    coordinates: Coordinates,
    interpolation: Interpolation,
) -> Vec<(usize, usize, f32)> {
    (0..output)
        .map(|o| {
            let o = o as f32;
            let x = match coordinates {
                Coordinates::HalfPixel => (o + 0.5) / scale - 0.5,
                Coordinates::PytorchHalfPixel => {
                    if output > 1 {
                        (o + 0.5) / scale - 0.5
                    } else {
                        0.0
                    }
                }
                Coordinates::AlignCorners => {
                    if output > 1 {
                        o * (input as f32 - 1.0) / (output as f32 - 1.0)
                    } else {
                        0.0
                    }
                }
                Coordinates::Asymmetric => o / scale,
                Coordinates::TfHalfPixelForNn => (o + 0.5) / scale,
            };
            let last = input.saturating_sub(1);
            match interpolation {
                Interpolation::Linear => {
                    let x = x.clamp(0.0, last as f32);
                    let i0 = (x.floor() as usize).min(last);
                    let i1 = (i0 + 1).min(last);
                    (i0, i1, x - i0 as f32)
                }
                Interpolation::Nearest(mode) => {
                    let i = match mode {
                        NearestMode::RoundPreferFloor => {
                            if x.fract() == 0.5 {
                                x.floor()
                            } else {
                                x.round()
                            }
                        }
                        NearestMode::RoundPreferCeil => (x + 0.5).floor(),
                        NearestMode::Floor => x.floor(),
                        NearestMode::Ceil => x.ceil(),
                    };
                    let i = (i.max(0.0) as usize).min(last);
                    (i, i, 0.0)
                }
            }
        })
        .collect()
}

/// Resizes an `h × w × c` image to `to` with per-axis taps from [`axis_taps`].
pub(crate) fn resize(
    input: &[f32],
    c: usize,
    from: [usize; 2],
    ys: &[(usize, usize, f32)],
    xs: &[(usize, usize, f32)],
    out: Vec<f32>,
) -> Vec<f32> {
    let ow = xs.len();
    let mut out = fit(out, ys.len() * ow * c);
    out.par_chunks_mut(ow * c)
        .enumerate()
        .for_each(|(oy, row)| resize_row(input, c, from[1], ys[oy], xs, row));
    out
}

multiversion! {
    /// One output row of a bilinear resize.
    fn resize_row(
        input: &[f32],
        c: usize,
        width: usize,
        y: (usize, usize, f32),
        xs: &[(usize, usize, f32)],
        row: &mut [f32],
    ) {
        let (y0, y1, fy) = y;
        let line0 = &input[y0 * width * c..(y0 + 1) * width * c];
        let line1 = &input[y1 * width * c..(y1 + 1) * width * c];
        for (px, &(x0, x1, fx)) in row.chunks_exact_mut(c).zip(xs) {
            let (a, b) = (&line0[x0 * c..][..c], &line0[x1 * c..][..c]);
            let (d, e) = (&line1[x0 * c..][..c], &line1[x1 * c..][..c]);
            let w00 = (1.0 - fy) * (1.0 - fx);
            let w01 = (1.0 - fy) * fx;
            let w10 = fy * (1.0 - fx);
            let w11 = fy * fx;
            for ((((o, &a), &b), &d), &e) in px.iter_mut().zip(a).zip(b).zip(d).zip(e) {
                *o = w00 * a + w01 * b + w10 * d + w11 * e;
            }
        }
    }
}

/// Concatenates images of the same `h × w` along channels.
pub(crate) fn concat_channels(parts: &[(&[f32], usize)], pixels: usize, out: Vec<f32>) -> Vec<f32> {
    let total: usize = parts.iter().map(|p| p.1).sum();
    let mut out = fit(out, pixels * total);
    out.par_chunks_mut(total * 256)
        .enumerate()
        .for_each(|(b, block)| {
            for (r, px) in block.chunks_exact_mut(total).enumerate() {
                let p = b * 256 + r;
                let mut at = 0;
                for &(data, c) in parts {
                    px[at..at + c].copy_from_slice(&data[p * c..(p + 1) * c]);
                    at += c;
                }
            }
        });
    out
}

/// An elementwise binary operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Binary {
    Add,
    Sub,
    Mul,
    Div,
}

impl Binary {
    #[inline]
    pub fn apply(self, a: f32, b: f32) -> f32 {
        match self {
            Self::Add => a + b,
            Self::Sub => a - b,
            Self::Mul => a * b,
            Self::Div => a / b,
        }
    }
}

/// `a ∘ b` where `b` is as large as `a` (`period = a.len()`), one value per channel
/// (`period = c`) or one value (`period = 1`); `b_first` swaps the operands.
pub(crate) fn binary(a: &mut [f32], b: &[f32], op: Binary, b_first: bool, activation: Activation) {
    let period = b.len().max(1);
    let apply = |v: &mut f32, w: f32| {
        let r = if b_first {
            op.apply(w, *v)
        } else {
            op.apply(*v, w)
        };
        *v = activation.apply(r);
    };
    if period == a.len() {
        a.par_chunks_mut(4096)
            .zip(b.par_chunks(4096))
            .for_each(|(x, y)| x.iter_mut().zip(y).for_each(|(v, &w)| apply(v, w)));
    } else {
        // `b` repeats every `period` values (one per channel, or one value): blocks of whole
        // periods, each zipped with `b`.
        a.par_chunks_mut(period * (4096 / period).max(1))
            .for_each(|block| {
                for x in block.chunks_mut(period) {
                    x.iter_mut().zip(b).for_each(|(v, &w)| apply(v, w));
                }
            });
    }
}

/// Per-pixel softmax over `c` channels, in place; `false` where some pixel's scores were not
/// all finite: the softmax every segmenter shares ([`pvmap_semantics::softmax`]).
pub(crate) fn softmax_pixels(data: &mut [f32], c: usize) -> bool {
    pvmap_semantics::softmax::softmax_pixels(data, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A depthwise convolution with a kernel taller than 16 rows sums every row: a 17×1 kernel
    /// of ones over a column ramp gives the sum of 17 consecutive rows.
    #[test]
    fn tall_depthwise_kernels_use_every_row() {
        let (h, w) = (20, 3);
        let input: Vec<f32> = (0..h * w).map(|i| (i / w) as f32).collect();
        let window = Window {
            kernel: [17, 1],
            stride: [1, 1],
            dilation: [1, 1],
            pad_begin: [0, 0],
            input: [h, w],
            output: [h - 16, w],
        };
        let weights = DepthwiseWeights {
            channels: 1,
            taps: vec![1.0; 17],
            bias: vec![0.5],
        };
        let out = conv_depthwise(&input, &window, &weights, Activation::Identity, Vec::new());
        for (i, &v) in out.iter().enumerate() {
            let top = (i / w) as f32;
            let expected: f32 = (0..17).map(|k| top + k as f32).sum::<f32>() + 0.5;
            assert_eq!(v, expected, "output {i}");
        }
    }

    /// Softmax rows sum to one and keep the order of their inputs.
    #[test]
    fn softmax_sums_to_one() {
        let mut v: Vec<f32> = (0..151 * 3)
            .map(|i| ((i * 37) % 101) as f32 * 0.3 - 12.0)
            .collect();
        let before = v.clone();
        assert!(softmax_pixels(&mut v, 151));
        for (px, raw) in v.chunks_exact(151).zip(before.chunks_exact(151)) {
            let sum: f32 = px.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5);
            let (am, bm) = (
                px.iter()
                    .enumerate()
                    .fold(0, |b, (i, &x)| if x > px[b] { i } else { b }),
                raw.iter()
                    .enumerate()
                    .fold(0, |b, (i, &x)| if x > raw[b] { i } else { b }),
            );
            assert_eq!(am, bm);
        }
    }
}
