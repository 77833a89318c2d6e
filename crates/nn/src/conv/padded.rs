//! `k×k` convolutions of padded channel-last images ([`Image`]) as `k` GEMMs over the image
//! itself (no `im2col` copy), or by Winograd's transforms (module `winograd`).
//!
//! In the padded layout (`(h + 2p + 1) × (w + 2p) × c`, zero borders) the `k` taps of a kernel
//! row read `k` consecutive pixels, one contiguous run of `k·c` values, so the GEMM's left side
//! is the padded image viewed with a row stride of `c` and `k·c` columns. The output is
//! computed over the padded width and lands, shifted by `p` rows and `p` columns, exactly in
//! the next layer's padded layout; the `2p` wrapped columns fall on the border and are zeroed.
//! The output is cut into blocks of rows, each accumulated over its `k` GEMMs, given its bias
//! and ReLU while in cache, one block per thread (rayon). Stride-2 convolutions (ResNets) are
//! one GEMM per output row and kernel row over the input viewed with a row stride of `2·c`.

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::OnceLock;

use super::winograd::{Winograd, LANES};
use crate::gemm::gemm;
use crate::{BatchNorm, Image, NnError};

/// A `k×k` convolution ("same" padding, stride 1 or 2) with its batch norm folded in and an
/// optional ReLU, on padded images.
///
/// ```
/// use pvmap_nn::{Image, PaddedConv, Workspace};
/// // A 3×3 box filter of one channel on a 4×4 image of ones: 9 inside, 4 in the corners.
/// let conv = PaddedConv::new(3, 1, 1, 1, false, &[1.0; 9], &[0.0], None)?;
/// let ws = Workspace::new(pvmap_core::cpu::isa());
/// let y = conv.forward(&Image::from_planes(&ws, &[1.0; 16], 1, 4, 4, 1))?;
/// assert_eq!(y.to_planes()[0], 4.0);
/// assert_eq!(y.to_planes()[5], 9.0);
/// # Ok::<(), pvmap_nn::NnError>(())
/// ```
#[derive(Debug, Clone)]
pub struct PaddedConv {
    /// Taps per side (odd).
    pub kernel: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Per kernel row `dy`: `(k·cin) × cout` row-major, rows ordered `(dx, ci)`.
    pub rows: Vec<Vec<f32>>,
    /// One per output channel.
    pub bias: Vec<f32>,
    /// Whether a ReLU follows.
    pub relu: bool,
    /// 1 or 2 (ResNets' down-sampling convolutions).
    pub stride: usize,
    /// The same convolution by Winograd's `F(4×4, 3×3)` and `F(2×2, k×k)`, made on first use
    /// (only the variants an input size needs take memory).
    winograd: [OnceLock<Winograd>; 2],
}

impl PaddedConv {
    /// From weights `[cout][cin][k][k]` (PyTorch's and burn's order), a bias per output, and
    /// the batch norm after it, if any (folded in, [`BatchNorm::fold`]).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        kernel: usize,
        cin: usize,
        cout: usize,
        stride: usize,
        relu: bool,
        weights: &[f32],
        bias: &[f32],
        norm: Option<&BatchNorm>,
    ) -> Result<Self, NnError> {
        let k = kernel;
        if k.is_multiple_of(2) || !(stride == 1 || stride == 2) {
            return Err(NnError::Unsupported(format!(
                "padded convolutions take odd kernels and stride 1 or 2, not {k}x{k} at stride {stride}"
            )));
        }
        if weights.len() != cout * cin * k * k || bias.len() != cout {
            return Err(NnError::Shape(format!(
                "a {k}x{k} convolution of {cin} to {cout} channels got {} weights and {} biases",
                weights.len(),
                bias.len()
            )));
        }
        let rows: Vec<Vec<f32>> = (0..k)
            .map(|dy| {
                let mut m = vec![0.0f32; k * cin * cout];
                for dx in 0..k {
                    for ci in 0..cin {
                        for co in 0..cout {
                            m[(dx * cin + ci) * cout + co] =
                                weights[((co * cin + ci) * k + dy) * k + dx];
                        }
                    }
                }
                m
            })
            .collect();
        let mut conv = Self {
            kernel: k,
            cin,
            cout,
            rows,
            bias: bias.to_vec(),
            relu,
            stride,
            winograd: Default::default(),
        };
        if let Some(norm) = norm {
            conv.fold(norm)?;
        }
        Ok(conv)
    }

    /// Folds a batch norm after the convolution into it ([`BatchNorm::fold`]; the Winograd
    /// weights are made afresh on next use).
    pub fn fold(&mut self, norm: &BatchNorm) -> Result<(), NnError> {
        if norm.channels() != self.cout {
            return Err(NnError::Shape(format!(
                "batch norm of {} channels after a layer of {}",
                norm.channels(),
                self.cout
            )));
        }
        for row in &mut self.rows {
            norm.scale_columns(row);
        }
        norm.fold(&mut [], &mut self.bias)?;
        self.winograd = Default::default();
        Ok(())
    }

    /// Whether an `h × w` input runs by Winograd's transforms (else by the `k` row GEMMs).
    pub fn runs_winograd(&self, h: usize, w: usize) -> bool {
        self.winograd_slot(h, w).is_some()
    }

    /// Values its weights hold, the Winograd weights of an `h × w` input included.
    pub fn weight_values(&self, h: usize, w: usize) -> usize {
        let direct: usize = self.rows.iter().map(Vec::len).sum::<usize>() + self.bias.len();
        // F(4×4, 3×3) and F(2×2, k×k) keep n² = (m + k − 1)² matrices of cin × cout.
        let winograd = if self.winograd_slot(h, w).is_some() {
            let m = self.winograd_slot(h, w).map_or(2, |(_, m)| m);
            (m + self.kernel - 1).pow(2) * self.cin * self.cout
        } else {
            0
        };
        direct + winograd
    }

    /// The Winograd variant for an `h × w` image: `F(4×4, 3×3)` where 4 divides both,
    /// else `F(2×2, k×k)` where 2 does; none for 1×1 kernels or channels not in lanes.
    pub(crate) fn winograd_for(&self, h: usize, w: usize) -> Option<&Winograd> {
        let (i, m) = self.winograd_slot(h, w)?;
        let (k, cin, cout) = (self.kernel, self.cin, self.cout);
        Some(self.winograd[i].get_or_init(|| Winograd::new(m, k, cin, cout, &self.rows)))
    }

    /// The cache slot and tile size `m` of the Winograd variant for an `h × w` image.
    fn winograd_slot(&self, h: usize, w: usize) -> Option<(usize, usize)> {
        let k = self.kernel;
        if k == 1
            || self.stride != 1
            || !self.cin.is_multiple_of(LANES)
            || !self.cout.is_multiple_of(LANES)
        {
            return None;
        }
        if k == 3 && h.is_multiple_of(4) && w.is_multiple_of(4) {
            Some((0, 4))
        } else if h.is_multiple_of(2) && w.is_multiple_of(2) {
            Some((1, 2))
        } else {
            None
        }
    }

    /// Runs on a padded image (its padding at least `k/2`); the output has the same padding.
    pub fn forward(&self, x: &Image) -> Result<Image, NnError> {
        let half = self.kernel / 2;
        if x.c != self.cin || x.pad < half {
            return Err(NnError::Shape(format!(
                "a {k}x{k} convolution of {} channels got {} channels padded by {}",
                self.cin,
                x.c,
                x.pad,
                k = self.kernel
            )));
        }
        if self.stride == 2 {
            return self.forward_strided(x);
        }
        Ok(match self.winograd_for(x.h, x.w) {
            Some(wg) => self.forward_winograd(wg, x),
            None => self.forward_direct(x),
        })
    }

    /// A stride-2 convolution ("same" padding, `h` and `w` even) into an image padded by 1:
    /// per output row and kernel row one GEMM, whose left side is the padded input viewed with
    /// a row stride of `2·cin` (the `k` taps of a kernel row are again `k·cin` contiguous
    /// values).
    pub fn forward_strided(&self, x: &Image) -> Result<Image, NnError> {
        if !x.h.is_multiple_of(2) || !x.w.is_multiple_of(2) {
            return Err(NnError::Shape(format!(
                "a stride-2 convolution takes even sizes, not {}x{}",
                x.h, x.w
            )));
        }
        let (k, cin, cout) = (self.kernel, self.cin, self.cout);
        let off = x.pad - k / 2;
        let wp = x.padded_width();
        let (h, w) = (x.h / 2, x.w / 2);
        let mut out = x.bordered(h, w, cout, 1);
        let owp = out.padded_width();
        let rows = &mut out.data[owp * cout..(h + 1) * owp * cout];
        rows.par_chunks_mut(owp * cout)
            .enumerate()
            .for_each(|(y, row)| {
                let dst = &mut row[cout..(w + 1) * cout];
                for c in dst.chunks_exact_mut(cout) {
                    c.copy_from_slice(&self.bias);
                }
                for (dy, weights) in self.rows.iter().enumerate() {
                    let start = ((2 * y + dy + off) * wp + off) * cin;
                    let len = (w - 1) * 2 * cin + k * cin;
                    let lhs = MatRef::from_row_major_slice_with_stride(
                        &x.data[start..start + len],
                        w,
                        k * cin,
                        2 * cin,
                    );
                    let rhs = MatRef::from_row_major_slice(weights, k * cin, cout);
                    let out = MatMut::from_row_major_slice_mut(dst, w, cout);
                    gemm(out, Accum::Add, lhs, rhs, Par::Seq);
                }
                if self.relu {
                    for v in dst {
                        *v = v.max(0.0);
                    }
                }
            });
        Ok(out)
    }

    /// The direct convolution: `k` GEMMs over the padded image.
    pub fn forward_direct(&self, x: &Image) -> Image {
        let half = self.kernel / 2;
        let mut out = x.bordered(x.h, x.w, self.cout, x.pad);
        let wp = x.padded_width();
        let (cin, cout) = (self.cin, self.cout);
        // Output row r = y·wp + x (over the padded width) reads input row
        // r + (dy + off)·wp + (dx + off) and is stored at r + pad·wp + pad.
        let off = x.pad - half;
        let total = x.h * wp;
        let base = x.pad * wp + x.pad;
        let block = (131_072 / cout).clamp(64, 4096);
        let threads = rayon::current_num_threads().max(1);
        let region = &mut out.data[base * cout..(base + total) * cout];
        let run = |r0: usize, chunk: &mut [f32], par: Par| {
            let rows = chunk.len() / cout;
            for c in chunk.chunks_exact_mut(cout) {
                c.copy_from_slice(&self.bias);
            }
            for (dy, weights) in self.rows.iter().enumerate() {
                let start = (r0 + (dy + off) * wp + off) * cin;
                let len = (rows - 1) * cin + self.kernel * cin;
                let lhs = MatRef::from_row_major_slice_with_stride(
                    &x.data[start..start + len],
                    rows,
                    self.kernel * cin,
                    cin,
                );
                let rhs = MatRef::from_row_major_slice(weights, self.kernel * cin, cout);
                let dst = MatMut::from_row_major_slice_mut(chunk, rows, cout);
                gemm(dst, Accum::Add, lhs, rhs, par);
            }
            for (i, c) in chunk.chunks_exact_mut(cout).enumerate() {
                if (r0 + i) % wp >= x.w {
                    c.fill(0.0);
                } else if self.relu {
                    for v in c {
                        *v = v.max(0.0);
                    }
                }
            }
        };
        if total / block >= 2 * threads {
            region
                .par_chunks_mut(block * cout)
                .enumerate()
                .for_each(|(i, chunk)| run(i * block, chunk, Par::Seq));
        } else {
            run(0, region, Par::rayon(threads));
        }
        out
    }
}
