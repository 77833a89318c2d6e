//! Resizes: ONNX's coordinate modes and interpolations on channel-last images, and
//! half-pixel bilinear resizes of channel-major score maps.

use rayon::prelude::*;

use pvmap_core::multiversion;

use crate::workspace::fit;

/// How output coordinates map to input coordinates in a resize (ONNX's
/// `coordinate_transformation_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Coordinates {
    /// `x = (o + ½)/scale − ½`.
    HalfPixel,
    /// As `HalfPixel`, but 0 where the output has one position.
    PytorchHalfPixel,
    /// `x = o · (n − 1)/(out − 1)`.
    AlignCorners,
    /// `x = o / scale`.
    Asymmetric,
    /// `x = (o + ½)/scale`.
    TfHalfPixelForNn,
}

/// How a resize picks or blends input pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interpolation {
    /// Bilinear.
    Linear,
    /// Nearest, with ONNX's `nearest_mode`: round half down, round half up, floor, ceil.
    Nearest(NearestMode),
}

/// ONNX's `nearest_mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NearestMode {
    /// Round, halves down.
    RoundPreferFloor,
    /// Round, halves up.
    RoundPreferCeil,
    /// Round down.
    Floor,
    /// Round up.
    Ceil,
}

/// Per output coordinate on one axis: the two input indices and the second one's weight.
pub fn axis_taps(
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
pub fn resize(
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

/// For each of `out` output positions over `n` inputs, half-pixel centres (PyTorch's and
/// burn's `align_corners = false`, ONNX's `half_pixel`): the two inputs and the weight of the
/// second ([`axis_taps`] with that mode).
pub fn bilinear_axis(out: usize, n: usize) -> Vec<(usize, usize, f32)> {
    axis_taps(
        n,
        out,
        out as f32 / n.max(1) as f32,
        Coordinates::HalfPixel,
        Interpolation::Linear,
    )
}

/// Bilinear resize of channel-major `c × h × w` maps, half-pixel centres (PyTorch's and
/// burn's `align_corners = false`).
pub fn resize_planes(p: &[f32], c: usize, from: [usize; 2], to: [usize; 2]) -> Vec<f32> {
    if from == to {
        return p.to_vec();
    }
    let ([h, w], [rows, columns]) = (from, to);
    let (ys, xs) = (bilinear_axis(rows, h), bilinear_axis(columns, w));
    let mut out = vec![0.0f32; c * rows * columns];
    // Separable: each output row blends its two input rows (contiguous, vectorised), then
    // samples the blend along the row.
    out.par_chunks_mut(rows * columns)
        .zip(p.par_chunks(h * w))
        .for_each(|(o, src)| {
            let mut blend = vec![0.0f32; w];
            for (row, &(y0, y1, ty)) in o.chunks_exact_mut(columns).zip(&ys) {
                let (r0, r1) = (&src[y0 * w..(y0 + 1) * w], &src[y1 * w..(y1 + 1) * w]);
                for ((b, &a), &c) in blend.iter_mut().zip(r0).zip(r1) {
                    *b = a + (c - a) * ty;
                }
                for (v, &(x0, x1, tx)) in row.iter_mut().zip(&xs) {
                    *v = blend[x0] + (blend[x1] - blend[x0]) * tx;
                }
            }
        });
    out
}
