//! Convolutions compiled from burn's `Conv2d`/`Conv1d` with their batch norm folded in (the one
//! place a batch norm is folded), run as GEMMs, direct 3×3 kernels or Winograd.

use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, PaddingConfig2d};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::OnceLock;

use super::{gemm, param, values, Image, Winograd, LANES};
use crate::{PvNetError, Result};

/// Batch norm as a per-channel scale and shift (eval mode).
pub(super) fn norm_affine(norm: &BatchNorm, channels: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let gamma = param(&norm.gamma, "batch norm gamma")?;
    let beta = param(&norm.beta, "batch norm beta")?;
    let mean = values(norm.running_mean.value(), "batch norm mean")?;
    let var = values(norm.running_var.value(), "batch norm variance")?;
    if [gamma.len(), beta.len(), mean.len(), var.len()] != [channels; 4] {
        return Err(PvNetError::Config(format!(
            "batch norm of {} channels after a layer of {channels}",
            gamma.len()
        )));
    }
    let scale: Vec<f64> = gamma
        .iter()
        .zip(&var)
        .map(|(&g, &v)| f64::from(g) / (f64::from(v) + norm.epsilon).sqrt())
        .collect();
    let shift = (0..channels)
        .map(|c| f64::from(beta[c]) - f64::from(mean[c]) * scale[c])
        .collect();
    Ok((scale, shift))
}

/// A `k×k` convolution (stride 1, "same" padding) with folded batch norm and optional ReLU.
#[derive(Debug, Clone)]
pub(super) struct Conv {
    pub(super) kernel: usize,
    pub(super) cin: usize,
    pub(super) cout: usize,
    /// Per kernel row `dy`: `(k·cin) × cout` row-major, rows ordered `(dx, ci)`.
    pub(super) rows: Vec<Vec<f32>>,
    pub(super) bias: Vec<f32>,
    pub(super) relu: bool,
    /// 1 or 2 (ResNets' down-sampling convolutions).
    pub(super) stride: usize,
    /// The same convolution by Winograd's `F(4×4, 3×3)` and `F(2×2, k×k)`, made on first use
    /// (only the variants an input size needs take memory).
    pub(super) winograd: [OnceLock<Winograd>; 2],
}

impl Conv {
    pub(super) fn from_burn(conv: &Conv2d, norm: Option<&BatchNorm>, relu: bool) -> Result<Self> {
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
        let (scale, shift) = match norm {
            Some(n) => norm_affine(n, cout)?,
            None => (vec![1.0; cout], vec![0.0; cout]),
        };
        // Folded weights, w'[co][ci][dy][dx].
        let folded: Vec<f64> = w
            .iter()
            .enumerate()
            .map(|(i, &v)| f64::from(v) * scale[i / (cin * k * k)])
            .collect();
        let rows = (0..k)
            .map(|dy| {
                let mut m = vec![0.0f32; k * cin * cout];
                for dx in 0..k {
                    for ci in 0..cin {
                        for co in 0..cout {
                            m[(dx * cin + ci) * cout + co] =
                                folded[((co * cin + ci) * k + dy) * k + dx] as f32;
                        }
                    }
                }
                m
            })
            .collect();
        let bias = (0..cout)
            .map(|co| (f64::from(bias[co]) * scale[co] + shift[co]) as f32)
            .collect();
        Ok(Self {
            kernel: k,
            cin,
            cout,
            rows,
            bias,
            relu,
            stride: conv.stride[0],
            winograd: Default::default(),
        })
    }

    /// The Winograd variant for an `h × w` image: `F(4×4, 3×3)` where 4 divides both,
    /// else `F(2×2, k×k)` where 2 does; none for 1×1 kernels or channels not in lanes.
    pub(super) fn winograd_for(&self, h: usize, w: usize) -> Option<&Winograd> {
        let k = self.kernel;
        if k == 1 || self.stride != 1 || self.cin % LANES != 0 || self.cout % LANES != 0 {
            return None;
        }
        let slot = if k == 3 && h % 4 == 0 && w % 4 == 0 {
            (0, 4)
        } else if h % 2 == 0 && w % 2 == 0 {
            (1, 2)
        } else {
            return None;
        };
        let (i, m) = slot;
        Some(self.winograd[i].get_or_init(|| Winograd::new(m, k, self.cin, self.cout, &self.rows)))
    }

    /// Runs on a padded image (its padding at least `k/2`); the output has the same padding.
    pub(super) fn forward(&self, x: &Image) -> Result<Image> {
        let half = self.kernel / 2;
        if x.c != self.cin || x.pad < half {
            return Err(PvNetError::Input(format!(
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
    pub(super) fn forward_strided(&self, x: &Image) -> Result<Image> {
        if x.h % 2 != 0 || x.w % 2 != 0 {
            return Err(PvNetError::Input(format!(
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
    pub(super) fn forward_direct(&self, x: &Image) -> Image {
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
