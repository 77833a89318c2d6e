//! A CPU inference engine for trained networks: [`CpuPixelNet`], [`CpuVoxelNet`] and
//! [`CpuPvNet`], compiled once from the burn modules and run on plain `f32` buffers.
//!
//! burn's CPU backend runs each layer as its own tensor operation (im2col, GEMM, batch norm,
//! ReLU, each through fresh buffers). For inference the layers can be compiled into something
//! leaner, with the same arithmetic up to floating-point rounding:
//!
//! - **Batch norm folded** into the convolution before it (eval-mode statistics):
//!   `w' = w·γ/√(σ²+ε)`, `b' = (b − μ)·γ/√(σ²+ε) + β`, computed in `f64`.
//! - **Images channel-last and padded** (`(h + 2p + 1) × (w + 2p) × c`, zero borders, one spare
//!   row). A `k×k` convolution is then `k` GEMMs on [faer]'s kernels, one per kernel row `dy`:
//!   the `k` taps of a kernel row read `k` consecutive pixels, which in this layout are one
//!   contiguous run of `k·c` values, so the GEMM's left side is the padded image itself viewed
//!   with a row stride of `c` and `k·c` columns — no im2col copy. The output is computed over
//!   the padded width and lands, shifted by `p` rows and `p` columns, exactly in the next
//!   layer's padded layout; the `2p` wrapped columns fall on the border and are zeroed.
//! - **Cache blocking**: the output is cut into blocks of rows, each accumulated over its `k`
//!   GEMMs, given its bias and ReLU while in cache, one block per thread (rayon).
//! - **Winograd convolutions** where the channels come in multiples of 8: `F(4×4, 3×3)` when 4
//!   divides the image's rows and columns, else `F(2×2, k×k)` when 2 does (the 5×5 context
//!   stack), else the direct path above. `F(4×4, 3×3)` needs 36 multiplies per 16 outputs and
//!   input channel against the direct 144 (4× fewer); `F(2×2, 5×5)` 36 per 4 against 100. The
//!   tiles' products over input channels are `n²` GEMMs (`n = m + k − 1`); the transforms run
//!   on one vector of channels at a time (module `winograd`), in bands of tile rows (one per
//!   task) cut into blocks of tiles, or for few tiles in one pass with every step parallel.
//!   The transformed weights of a variant are made on its first use. Winograd
//!   trades exactness for speed only in rounding: on PixelNet-VGG16 at 512×512 the engine and
//!   PyTorch differ by at most 6e-5 on scores up to 20 (burn's forward: 4e-5).
//! - **VoxelNet's global feature factored out**: the first head layer sees `[local; global]`
//!   with `global` the same for every point, so `W·[l; g] + b = W_l·l + (W_g·g + b)`; the
//!   second term is computed once per cloud, which removes about 60 % of VoxelNet's
//!   multiply-adds at the paper's widths.
//!
//! - **Kernels chosen at run time** ([`Kernels`]): the transforms are compiled for AVX-512,
//!   AVX2 + FMA and baseline x86-64, and the best the CPU reports runs (the release build
//!   targets baseline x86-64, whose SSE would otherwise be all they get); faer's GEMMs make
//!   the same choice themselves. After each GEMM the upper vector state is cleared
//!   ([`pvmap_core::cpu::clear_upper_vector_state`]): faer's x86 kernels return without
//!   `vzeroupper`, and on Intel CPUs all later SSE code on that thread then runs many times
//!   slower.
//! - **Buffers reused** (module `workspace`): every image of a forward comes from its
//!   network's pool and goes back to it when dropped, with only its border cleared (the
//!   producers write every interior value), so no layer faults in and zeroes fresh pages.
//!
//! Scores come out channel-major (`classes × h × w`), as burn's `[1, classes, h, w]`. Every
//! trunk compiles: VGG-16 and the small trunk, and the ResNets (their stride-2 convolutions as
//! one GEMM per output row and kernel row over the input viewed with a row stride of `2·c`,
//! the residual sum and ReLU in one pass). The tests compare
//! every network with burn's forward on the same weights.

use burn::module::Param;
use burn::nn::conv::{Conv1d, Conv2d};
use burn::nn::{BatchNorm, PaddingConfig1d, PaddingConfig2d};
use burn::tensor::Tensor;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::{Arc, OnceLock};

use crate::backbone::Backbone;
use crate::fusion::Fusion;
use crate::net::{PvNet, POINT_STRIDES};
use crate::pixelnet::{PixelNet, SkipStack};
use crate::voxelnet::VoxelNet;
use crate::{PvNetError, Result};

mod kernels;
mod winograd;
mod workspace;

pub use kernels::Kernels;
use winograd::{Winograd, LANES};
use workspace::Workspace;

fn values<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| PvNetError::Config(format!("reading {what}: {e:?}")))
}

fn param<const D: usize>(p: &Param<Tensor<D>>, what: &str) -> Result<Vec<f32>> {
    values(p.val(), what)
}

/// `dst (+)= lhs · rhs` on faer's GEMM, then this thread's (or, for a parallel call, every
/// pool thread's) upper vector state cleared: faer's x86 micro-kernels return without
/// `vzeroupper`, which on Intel CPUs slows all later plain-Rust (SSE) code on the thread by
/// several times ([`pvmap_core::cpu::clear_upper_vector_state`]).
fn gemm(dst: MatMut<'_, f32>, accum: Accum, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>, par: Par) {
    matmul(dst, accum, lhs, rhs, 1.0f32, par);
    if matches!(par, Par::Seq) {
        pvmap_core::cpu::clear_upper_vector_state();
    } else {
        pvmap_core::cpu::clear_upper_vector_state_everywhere();
    }
}

/// Batch norm as a per-channel scale and shift (eval mode).
fn norm_affine(norm: &BatchNorm, channels: usize) -> Result<(Vec<f64>, Vec<f64>)> {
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
struct Conv {
    kernel: usize,
    cin: usize,
    cout: usize,
    /// Per kernel row `dy`: `(k·cin) × cout` row-major, rows ordered `(dx, ci)`.
    rows: Vec<Vec<f32>>,
    bias: Vec<f32>,
    relu: bool,
    /// 1 or 2 (ResNets' down-sampling convolutions).
    stride: usize,
    /// The same convolution by Winograd's `F(4×4, 3×3)` and `F(2×2, k×k)`, made on first use
    /// (only the variants an input size needs take memory).
    winograd: [OnceLock<Winograd>; 2],
}

impl Conv {
    fn from_burn(conv: &Conv2d, norm: Option<&BatchNorm>, relu: bool) -> Result<Self> {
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
    fn winograd_for(&self, h: usize, w: usize) -> Option<&Winograd> {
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
    fn forward(&self, x: &Image) -> Result<Image> {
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
    fn forward_strided(&self, x: &Image) -> Result<Image> {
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
    fn forward_direct(&self, x: &Image) -> Image {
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

/// A channel-last image with zero borders: `(h + 2·pad + 1) × (w + 2·pad) × c`, its buffer
/// from (and, when dropped, back to) its network's [`Workspace`].
#[derive(Debug)]
struct Image {
    h: usize,
    w: usize,
    c: usize,
    pad: usize,
    data: Vec<f32>,
    ws: Arc<Workspace>,
}

impl Drop for Image {
    fn drop(&mut self) {
        self.ws.pool.give(std::mem::take(&mut self.data));
    }
}

impl Clone for Image {
    fn clone(&self) -> Self {
        let mut data = self.take(self.data.len());
        data.copy_from_slice(&self.data);
        Self {
            data,
            ws: Arc::clone(&self.ws),
            ..*self
        }
    }
}

impl Image {
    /// A zero image in `ws`.
    fn zeros_in(ws: &Arc<Workspace>, h: usize, w: usize, c: usize, pad: usize) -> Self {
        Self {
            h,
            w,
            c,
            pad,
            data: ws.pool.take_zeroed((h + 2 * pad + 1) * (w + 2 * pad) * c),
            ws: Arc::clone(ws),
        }
    }

    /// A zero image in this image's workspace.
    fn blank(&self, h: usize, w: usize, c: usize, pad: usize) -> Self {
        Self::zeros_in(&self.ws, h, w, c, pad)
    }

    /// An image in `ws` whose border is zero and whose interior is unspecified (stale
    /// values of a reused buffer): for producers that write every interior value, which
    /// saves clearing tens of megabytes a layer.
    fn bordered_in(ws: &Arc<Workspace>, h: usize, w: usize, c: usize, pad: usize) -> Self {
        let wp = w + 2 * pad;
        let mut data = ws.pool.take((h + 2 * pad + 1) * wp * c);
        let (top, rest) = data.split_at_mut(pad * wp * c);
        top.fill(0.0);
        let (interior, bottom) = rest.split_at_mut(h * wp * c);
        bottom.fill(0.0);
        for row in interior.chunks_exact_mut(wp * c) {
            row[..pad * c].fill(0.0);
            row[(pad + w) * c..].fill(0.0);
        }
        Self {
            h,
            w,
            c,
            pad,
            data,
            ws: Arc::clone(ws),
        }
    }

    /// [`Image::bordered_in`] this image's workspace.
    fn bordered(&self, h: usize, w: usize, c: usize, pad: usize) -> Self {
        Self::bordered_in(&self.ws, h, w, c, pad)
    }

    /// A scratch buffer of `len` values from the workspace (contents unspecified).
    fn take(&self, len: usize) -> Vec<f32> {
        self.ws.pool.take(len)
    }

    /// Gives a scratch buffer back to the workspace.
    fn give(&self, buf: Vec<f32>) {
        self.ws.pool.give(buf);
    }

    /// The kernels this image's layers run on.
    fn kernels(&self) -> Kernels {
        self.ws.kernels
    }

    fn padded_width(&self) -> usize {
        self.w + 2 * self.pad
    }

    /// Pixel `(y, x)` of the unpadded image.
    fn at(&self, y: usize, x: usize) -> usize {
        ((y + self.pad) * self.padded_width() + x + self.pad) * self.c
    }

    /// From channel-major `c × h × w` values.
    fn from_planes(
        ws: &Arc<Workspace>,
        planes: &[f32],
        c: usize,
        h: usize,
        w: usize,
        pad: usize,
    ) -> Self {
        let mut img = Self::bordered_in(ws, h, w, c, pad);
        for y in 0..h {
            for x in 0..w {
                let i = img.at(y, x);
                for (k, v) in img.data[i..i + c].iter_mut().enumerate() {
                    *v = planes[(k * h + y) * w + x];
                }
            }
        }
        img
    }

    /// Channel-major `c × h × w` values.
    fn to_planes(&self) -> Vec<f32> {
        let (h, w, c) = (self.h, self.w, self.c);
        let mut out = vec![0.0; c * h * w];
        for y in 0..h {
            for x in 0..w {
                let i = self.at(y, x);
                for (k, v) in self.data[i..i + c].iter().enumerate() {
                    out[(k * h + y) * w + x] = *v;
                }
            }
        }
        out
    }

    /// A 2×2 max pool with stride 2 (`h`, `w` even), padded by `pad`.
    fn max_pool(&self, pad: usize) -> Self {
        let (h, w, c) = (self.h / 2, self.w / 2, self.c);
        let mut out = self.bordered(h, w, c, pad);
        let wp = out.padded_width();
        let rows = out.data[pad * wp * c..(pad + h) * wp * c].par_chunks_mut(wp * c);
        rows.enumerate().for_each(|(y, row)| {
            for x in 0..w {
                let o = &mut row[(x + pad) * c..(x + pad + 1) * c];
                let taps = [
                    self.at(2 * y, 2 * x),
                    self.at(2 * y, 2 * x + 1),
                    self.at(2 * y + 1, 2 * x),
                    self.at(2 * y + 1, 2 * x + 1),
                ];
                o.copy_from_slice(&self.data[taps[0]..taps[0] + c]);
                for &t in &taps[1..] {
                    for (a, &b) in o.iter_mut().zip(&self.data[t..t + c]) {
                        *a = a.max(b);
                    }
                }
            }
        });
        out
    }

    /// A 3×3 max pool with stride 2 and padding 1 (`h`, `w` even; values ≥ 0, as after a
    /// ReLU, so the zero border never wins over a real pixel), padded by 1.
    fn max_pool3(&self) -> Self {
        let (h, w, c) = (self.h / 2, self.w / 2, self.c);
        let mut out = self.blank(h, w, c, 1);
        let wp = out.padded_width();
        let rows = out.data[wp * c..(h + 1) * wp * c].par_chunks_mut(wp * c);
        rows.enumerate().for_each(|(y, row)| {
            for x in 0..w {
                let o = &mut row[(x + 1) * c..(x + 2) * c];
                for dy in 0..3 {
                    for dx in 0..3 {
                        let (sy, sx) = (2 * y + dy, 2 * x + dx);
                        if sy == 0 || sx == 0 || sy > self.h || sx > self.w {
                            continue;
                        }
                        let t = self.at(sy - 1, sx - 1);
                        for (a, &b) in o.iter_mut().zip(&self.data[t..t + c]) {
                            *a = a.max(b);
                        }
                    }
                }
            }
        });
        out
    }

    /// `relu(self + other)` for images of the same shape and padding (borders stay zero).
    fn add_relu(mut self, other: &Image) -> Result<Self> {
        if (self.h, self.w, self.c, self.pad) != (other.h, other.w, other.c, other.pad) {
            return Err(PvNetError::Input(format!(
                "a residual sum of a {}x{}x{} and a {}x{}x{} image",
                self.h, self.w, self.c, other.h, other.w, other.c
            )));
        }
        for (a, &b) in self.data.iter_mut().zip(&other.data) {
            *a = (*a + b).max(0.0);
        }
        Ok(self)
    }

    /// The same image with another padding.
    fn repad(&self, pad: usize) -> Self {
        if pad == self.pad {
            return self.clone();
        }
        let mut out = self.bordered(self.h, self.w, self.c, pad);
        let n = self.w * self.c;
        for y in 0..self.h {
            let (i, o) = (self.at(y, 0), out.at(y, 0));
            out.data[o..o + n].copy_from_slice(&self.data[i..i + n]);
        }
        out
    }
}

/// For each of `out` output positions over `n` inputs, half-pixel centres (PyTorch's and
/// burn's `align_corners = false`): the two inputs and the weight of the second.
pub(crate) fn bilinear_axis(out: usize, n: usize) -> Vec<(usize, usize, f32)> {
    (0..out)
        .map(|i| {
            let f = ((i as f64 + 0.5) * n as f64 / out as f64 - 0.5).clamp(0.0, (n - 1) as f64);
            let i0 = f.floor() as usize;
            (i0, (i0 + 1).min(n - 1), (f - f.floor()) as f32)
        })
        .collect()
}

/// Bilinear resize of channel-major `c × h × w` maps, half-pixel centres (PyTorch's and
/// burn's `align_corners = false`).
fn resize_planes(p: &[f32], c: usize, from: [usize; 2], to: [usize; 2]) -> Vec<f32> {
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

fn add_into(a: &mut [f32], b: &[f32]) {
    for (x, y) in a.iter_mut().zip(b) {
        *x += y;
    }
}

/// A skip stack: Conv+BN+ReLU and a 1×1 score layer.
#[derive(Debug, Clone)]
struct Skip {
    conv: Conv,
    score: Conv,
}

impl Skip {
    fn from_burn(s: &SkipStack) -> Result<Self> {
        Ok(Self {
            conv: Conv::from_burn(&s.conv.conv, Some(&s.conv.norm), true)?,
            score: Conv::from_burn(&s.score.conv, None, false)?,
        })
    }

    fn forward(&self, x: &Image) -> Result<Vec<f32>> {
        Ok(self.score.forward(&self.conv.forward(x)?)?.to_planes())
    }
}

/// PixelNet's four score maps, channel-major, at strides 32, 16, 8 and 4.
#[derive(Debug, Clone)]
pub struct CpuPixelScores {
    /// Classes.
    pub classes: usize,
    /// The fused context score (stride 32), and its rows and columns.
    pub context: (Vec<f32>, [usize; 2]),
    /// The pool4 skip score (stride 16).
    pub pool4: (Vec<f32>, [usize; 2]),
    /// The pool3 skip score (stride 8).
    pub pool3: (Vec<f32>, [usize; 2]),
    /// The pool2 skip score (stride 4).
    pub pool2: (Vec<f32>, [usize; 2]),
}

/// A residual block: its convolutions (ReLU after all but the last) and the shortcut.
#[derive(Debug, Clone)]
struct CpuBlock {
    convs: Vec<Conv>,
    downsample: Option<Conv>,
}

impl CpuBlock {
    fn forward(&self, x: &Image) -> Result<Image> {
        let mut y: Option<Image> = None;
        for c in &self.convs {
            y = Some(c.forward(y.as_ref().unwrap_or(x))?);
        }
        let y = y.ok_or_else(|| PvNetError::Config("a residual block without layers".into()))?;
        match &self.downsample {
            Some(d) => y.add_relu(&d.forward(x)?),
            None => y.add_relu(x),
        }
    }
}

/// A compiled trunk.
#[derive(Debug, Clone)]
enum Trunk {
    /// Five stages of 3×3 convolutions, each ending in a 2×2 max pool.
    Vgg(Vec<Vec<Conv>>),
    /// The 7×7 stride-2 stem, a 3×3 stride-2 max pool, four layers of residual blocks.
    ResNet {
        stem: Box<Conv>,
        layers: Vec<Vec<CpuBlock>>,
    },
}

/// PixelNet compiled for the CPU engine.
#[derive(Debug, Clone)]
pub struct CpuPixelNet {
    trunk: Trunk,
    context: Vec<Conv>,
    context_scores: Vec<Conv>,
    skip2: Skip,
    skip3: Skip,
    skip4: Skip,
    classes: usize,
    ws: Arc<Workspace>,
}

impl CpuPixelNet {
    /// Compiles a PixelNet (any trunk).
    pub fn compile(net: &PixelNet) -> Result<Self> {
        let trunk = match &net.backbone {
            Backbone::Vgg(vgg) => {
                if vgg.stages.len() != 5 {
                    return Err(PvNetError::Config(format!(
                        "a VGG trunk of {} stages (5 expected)",
                        vgg.stages.len()
                    )));
                }
                Trunk::Vgg(
                    vgg.stages
                        .iter()
                        .map(|s| {
                            s.iter()
                                .map(|c| Conv::from_burn(&c.conv, c.norm.as_ref(), true))
                                .collect::<Result<Vec<_>>>()
                        })
                        .collect::<Result<Vec<_>>>()?,
                )
            }
            Backbone::ResNet(r) => {
                if r.layers.len() != 4 {
                    return Err(PvNetError::Config(format!(
                        "a ResNet trunk of {} layers (4 expected)",
                        r.layers.len()
                    )));
                }
                let block = |b: &crate::backbone::Block| -> Result<CpuBlock> {
                    let last = b.convs.len().saturating_sub(1);
                    Ok(CpuBlock {
                        convs: b
                            .convs
                            .iter()
                            .enumerate()
                            .map(|(i, c)| Conv::from_burn(&c.conv, Some(&c.norm), i < last))
                            .collect::<Result<Vec<_>>>()?,
                        downsample: b
                            .downsample
                            .as_ref()
                            .map(|d| Conv::from_burn(&d.conv, Some(&d.norm), false))
                            .transpose()?,
                    })
                };
                Trunk::ResNet {
                    stem: Box::new(Conv::from_burn(&r.stem.conv, Some(&r.stem.norm), true)?),
                    layers: r
                        .layers
                        .iter()
                        .map(|l| l.iter().map(block).collect::<Result<Vec<_>>>())
                        .collect::<Result<Vec<_>>>()?,
                }
            }
        };
        let context = net
            .context
            .iter()
            .map(|l| Conv::from_burn(&l.conv, Some(&l.norm), true))
            .collect::<Result<Vec<_>>>()?;
        let context_scores = net
            .context_scores
            .iter()
            .map(|s| Conv::from_burn(&s.conv, None, false))
            .collect::<Result<Vec<_>>>()?;
        let classes = context_scores.first().map(|s| s.cout).unwrap_or(0);
        Ok(Self {
            trunk,
            context,
            context_scores,
            skip2: Skip::from_burn(&net.skip2)?,
            skip3: Skip::from_burn(&net.skip3)?,
            skip4: Skip::from_burn(&net.skip4)?,
            classes,
            ws: Workspace::new(Kernels::detect()),
        })
    }

    /// Classes scored.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The kernels the engine's own loops run on ([`Kernels::detect`] unless chosen with
    /// [`CpuPixelNet::with_kernels`]).
    pub fn kernels(&self) -> Kernels {
        self.ws.kernels
    }

    /// The same network on other kernels (to compare them, or to pin a choice); an error
    /// where this CPU lacks them.
    pub fn with_kernels(mut self, kernels: Kernels) -> Result<Self> {
        if !kernels.is_supported() {
            return Err(PvNetError::Config(format!(
                "the CPU engine's {kernels} kernels need CPU features this machine lacks \
                 (supported here: {})",
                Kernels::supported()
                    .iter()
                    .map(|k| k.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        self.ws = Workspace::new(kernels);
        Ok(self)
    }

    /// Bytes of buffers the engine keeps between forwards for reuse (at most
    /// eight, the largest of its last forward: about that forward's own peak).
    pub fn held_bytes(&self) -> usize {
        self.ws.pool.held_bytes()
    }

    /// Frees the buffers kept for reuse (the next forward allocates afresh).
    pub fn release_buffers(&self) {
        self.ws.pool.clear();
    }

    /// The four score maps ([`PixelNet::scores`]).
    ///
    /// # Shapes
    /// - `rgb`: `3 × h × w` channel-major, `h` and `w` multiples of 32
    pub fn scores(&self, rgb: &[f32], size: [usize; 2]) -> Result<CpuPixelScores> {
        let [h, w] = size;
        if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 || rgb.len() != 3 * h * w {
            return Err(PvNetError::Input(format!(
                "PixelNet takes 3 x h x w colour with h, w positive multiples of 32; got {} \
                 values for {h}x{w}",
                rgb.len()
            )));
        }
        // Padded once for the widest context kernel; the convolutions keep the padding.
        let context_pad = self
            .context
            .iter()
            .map(|c| c.kernel / 2)
            .max()
            .unwrap_or(0)
            .max(1);
        let pools = self.pyramid(rgb, size)?;
        let [pool2, pool3, pool4, pool5] = &pools;
        let pool5 = pool5.repad(context_pad);
        let size_of = |i: &Image| [i.h, i.w];
        let mut y = pool5;
        let mut context: Option<Vec<f32>> = None;
        for (layer, score) in self.context.iter().zip(&self.context_scores) {
            y = layer.forward(&y)?;
            let s = score.forward(&y)?.to_planes();
            match context.as_mut() {
                Some(c) => add_into(c, &s),
                None => context = Some(s),
            }
        }
        let layers = self.context.len().max(1) as f32;
        let mut context = context.unwrap_or_else(|| y.to_planes());
        for v in &mut context {
            *v /= layers;
        }
        Ok(CpuPixelScores {
            classes: self.classes,
            context: (context, size_of(&y)),
            pool4: (self.skip4.forward(pool4)?, size_of(pool4)),
            pool3: (self.skip3.forward(pool3)?, size_of(pool3)),
            pool2: (self.skip2.forward(pool2)?, size_of(pool2)),
        })
    }

    /// The trunk's features after pool2 … pool5, padded by 1.
    fn pyramid(&self, rgb: &[f32], [h, w]: [usize; 2]) -> Result<[Image; 4]> {
        let mut pools = Vec::with_capacity(4);
        match &self.trunk {
            Trunk::Vgg(stages) => {
                let mut x = Image::from_planes(&self.ws, rgb, 3, h, w, 1);
                for (i, stage) in stages.iter().enumerate() {
                    for conv in stage {
                        x = conv.forward(&x)?;
                    }
                    x = x.max_pool(1);
                    if i > 0 {
                        pools.push(x.clone());
                    }
                }
            }
            Trunk::ResNet { stem, layers } => {
                let x = Image::from_planes(&self.ws, rgb, 3, h, w, stem.kernel / 2);
                let mut x = stem.forward(&x)?.max_pool3();
                for layer in layers {
                    for block in layer {
                        x = block.forward(&x)?;
                    }
                    pools.push(x.clone());
                }
            }
        }
        pools.try_into().map_err(|p: Vec<Image>| {
            PvNetError::Config(format!(
                "a trunk of {} feature levels (4 expected)",
                p.len()
            ))
        })
    }

    /// PixelNet alone ([`PixelNet::forward`]): `classes × h × w` scores.
    pub fn forward(&self, rgb: &[f32], size: [usize; 2]) -> Result<Vec<f32>> {
        let s = self.scores(rgb, size)?;
        let c = s.classes;
        let mut x = resize_planes(&s.context.0, c, s.context.1, s.pool4.1);
        add_into(&mut x, &s.pool4.0);
        let mut x = resize_planes(&x, c, s.pool4.1, s.pool3.1);
        add_into(&mut x, &s.pool3.0);
        let mut x = resize_planes(&x, c, s.pool3.1, s.pool2.1);
        add_into(&mut x, &s.pool2.0);
        Ok(resize_planes(&x, c, s.pool2.1, size))
    }
}

/// A per-point layer: `cin × cout` row-major weights with folded batch norm.
#[derive(Debug, Clone)]
struct Dense {
    cin: usize,
    cout: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
    relu: bool,
}

impl Dense {
    fn from_burn(conv: &Conv1d, norm: Option<&BatchNorm>, relu: bool) -> Result<Self> {
        let weight = conv.weight.val();
        let [cout, cin, k] = weight.dims();
        let padding_ok = matches!(
            conv.padding,
            PaddingConfig1d::Valid | PaddingConfig1d::Same | PaddingConfig1d::Explicit(0, 0)
        );
        if k != 1 || conv.stride != 1 || conv.groups != 1 || !padding_ok {
            return Err(PvNetError::Config(format!(
                "the CPU engine runs per-point (kernel 1) layers; got kernel {k}, stride {}",
                conv.stride
            )));
        }
        let w = values(weight, "per-point weight")?;
        let bias = match &conv.bias {
            Some(b) => param(b, "per-point bias")?,
            None => vec![0.0; cout],
        };
        let (scale, shift) = match norm {
            Some(n) => norm_affine(n, cout)?,
            None => (vec![1.0; cout], vec![0.0; cout]),
        };
        let mut weight = vec![0.0f32; cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                weight[ci * cout + co] = (f64::from(w[co * cin + ci]) * scale[co]) as f32;
            }
        }
        let bias = (0..cout)
            .map(|co| (f64::from(bias[co]) * scale[co] + shift[co]) as f32)
            .collect();
        Ok(Self {
            cin,
            cout,
            weight,
            bias,
            relu,
        })
    }

    /// `rows × cin` → `rows × cout`, single-threaded (callers parallelise over blocks).
    fn forward(&self, x: &[f32]) -> Vec<f32> {
        let rows = x.len() / self.cin;
        let mut out = Vec::with_capacity(rows * self.cout);
        for _ in 0..rows {
            out.extend_from_slice(&self.bias);
        }
        self.accumulate(&mut out, x, 0, self.cin);
        if self.relu {
            for v in &mut out {
                *v = v.max(0.0);
            }
        }
        out
    }

    /// `out += x · weight[first..first + cols]` for `x` of `cols` columns.
    fn accumulate(&self, out: &mut [f32], x: &[f32], first: usize, cols: usize) {
        let rows = x.len() / cols;
        let lhs = MatRef::from_row_major_slice(x, rows, cols);
        let w = &self.weight[first * self.cout..(first + cols) * self.cout];
        let rhs = MatRef::from_row_major_slice(w, cols, self.cout);
        let dst = MatMut::from_row_major_slice_mut(out, rows, self.cout);
        gemm(dst, Accum::Add, lhs, rhs, Par::Seq);
    }
}

/// VoxelNet compiled for the CPU engine.
#[derive(Debug, Clone)]
pub struct CpuVoxelNet {
    local: Vec<Dense>,
    global: Vec<Dense>,
    head: Vec<Dense>,
    score: Dense,
}

/// Points per block: a block runs through every layer while it is in cache.
const POINT_BLOCK: usize = 512;

impl CpuVoxelNet {
    /// Compiles a VoxelNet.
    pub fn compile(net: &VoxelNet) -> Result<Self> {
        let chain = |layers: &[crate::layers::PointMlp]| {
            layers
                .iter()
                .map(|l| Dense::from_burn(&l.conv, Some(&l.norm), true))
                .collect::<Result<Vec<_>>>()
        };
        let (local, global, head) = (chain(&net.local)?, chain(&net.global)?, chain(&net.head)?);
        let c_local = local.last().map_or(6, |l| l.cout);
        let c_global = global.last().map_or(c_local, |l| l.cout);
        match head.first() {
            Some(h) if h.cin == c_local + c_global => {}
            _ => {
                return Err(PvNetError::Config(format!(
                    "VoxelNet's head must start from {c_local} local + {c_global} global channels"
                )))
            }
        }
        Ok(Self {
            local,
            global,
            head,
            score: Dense::from_burn(&net.score, None, false)?,
        })
    }

    /// Classes scored.
    pub fn classes(&self) -> usize {
        self.score.cout
    }

    /// Per-point scores ([`VoxelNet::point_scores`]): `classes × n`, channel-major.
    ///
    /// # Shapes
    /// - `points`: `6 × n` channel-major (x, y, z, R, G, B); `valid`: `n` (1 or 0)
    pub fn point_scores(&self, points: &[f32], valid: &[f32]) -> Result<Vec<f32>> {
        let n = valid.len();
        if n == 0 || points.len() != 6 * n {
            return Err(PvNetError::Input(format!(
                "VoxelNet takes 6 x n points and n validity flags; got {} values and {n} flags",
                points.len()
            )));
        }
        let first_cin = self.local.first().map_or(6, |l| l.cin);
        if first_cin != 6 {
            return Err(PvNetError::Config(format!(
                "VoxelNet's first layer takes {first_cin} channels, not 6"
            )));
        }
        let blocks: Vec<(usize, usize)> = (0..n)
            .step_by(POINT_BLOCK)
            .map(|s| (s, (s + POINT_BLOCK).min(n)))
            .collect();
        let chain = |layers: &[Dense], mut x: Vec<f32>| {
            for l in layers {
                x = l.forward(&x);
            }
            x
        };
        // Pass 1: local features and each block's max of the global features (empty cells
        // sink 1e4 below, as in burn's forward).
        let c_local = self.local.last().map_or(6, |l| l.cout);
        let c_global = self.global.last().map_or(c_local, |l| l.cout);
        let pass1: Vec<(Vec<f32>, Vec<f32>)> = blocks
            .par_iter()
            .map(|&(s, e)| {
                let mut x = Vec::with_capacity((e - s) * 6);
                for i in s..e {
                    x.extend((0..6).map(|k| points[k * n + i]));
                }
                let local = chain(&self.local, x);
                let g = chain(&self.global, local.clone());
                let mut max = vec![f32::NEG_INFINITY; c_global];
                for (i, row) in g.chunks_exact(c_global).enumerate() {
                    let sink = (valid[s + i] - 1.0) * 1.0e4;
                    for (m, &v) in max.iter_mut().zip(row) {
                        *m = m.max(v + sink);
                    }
                }
                (local, max)
            })
            .collect();
        let mut global = vec![f32::NEG_INFINITY; c_global];
        for (_, m) in &pass1 {
            for (a, &b) in global.iter_mut().zip(m) {
                *a = a.max(b);
            }
        }
        // The global feature's share of the first head layer, once per cloud.
        let Some((first, rest)) = self.head.split_first() else {
            return Err(PvNetError::Config("VoxelNet without head layers".into()));
        };
        let mut bias = first.bias.clone();
        first.accumulate(&mut bias, &global, c_local, c_global);
        // Pass 2: the head and the scores, per block.
        let scores: Vec<Vec<f32>> = pass1
            .par_iter()
            .zip(&blocks)
            .map(|((local, _), &(s, _))| {
                let rows = local.len() / c_local;
                let mut y = Vec::with_capacity(rows * first.cout);
                for _ in 0..rows {
                    y.extend_from_slice(&bias);
                }
                first.accumulate(&mut y, local, 0, c_local);
                for v in &mut y {
                    *v = v.max(0.0);
                }
                let y = chain(rest, y);
                let mut out = self.score.forward(&y);
                for (i, row) in out.chunks_exact_mut(self.score.cout).enumerate() {
                    let m = valid[s + i];
                    for v in row {
                        *v *= m;
                    }
                }
                out
            })
            .collect();
        let c = self.score.cout;
        let mut out = vec![0.0f32; c * n];
        for (block, &(s, _)) in scores.iter().zip(&blocks) {
            for (i, row) in block.chunks_exact(c).enumerate() {
                for (k, &v) in row.iter().enumerate() {
                    out[k * n + s + i] = v;
                }
            }
        }
        Ok(out)
    }
}

/// A fusion stack compiled for the CPU engine.
#[derive(Debug, Clone)]
struct CpuFusion {
    /// `(n·c) × (n·c)` row-major (output channel, input channel) and bias; `None`: equal
    /// weights.
    conv: Option<(Vec<f32>, Vec<f32>)>,
}

impl CpuFusion {
    fn compile(f: &Fusion) -> Result<Self> {
        let conv = match &f.conv {
            Some(conv) => {
                let [o, i, _, _] = conv.weight.dims();
                if o != i {
                    return Err(PvNetError::Config(format!(
                        "a fusion convolution of {i} to {o} channels"
                    )));
                }
                let w = param(&conv.weight, "fusion weight")?;
                let b = match &conv.bias {
                    Some(b) => param(b, "fusion bias")?,
                    None => vec![0.0; o],
                };
                Some((w, b))
            }
            None => None,
        };
        Ok(Self { conv })
    }

    /// [`Fusion::forward`] on channel-major maps of `c` channels and `pixels` pixels each.
    fn forward(&self, maps: &[&[f32]], c: usize, pixels: usize) -> Result<Vec<f32>> {
        let n = maps.len();
        let nc = n * c;
        let mut out = vec![0.0f32; c * pixels];
        match &self.conv {
            None => {
                for m in maps {
                    add_into(&mut out, m);
                }
                for v in &mut out {
                    *v /= n as f32;
                }
            }
            Some((w, b)) => {
                if w.len() != nc * nc {
                    return Err(PvNetError::Input(format!(
                        "a fusion stack of {} channels got {n} maps of {c}",
                        b.len()
                    )));
                }
                let mut stacked = Vec::with_capacity(nc * pixels);
                for m in maps {
                    stacked.extend_from_slice(m);
                }
                // logits (nc × pixels) = W (nc × nc) · stacked (nc × pixels) + b
                let mut logits = vec![0.0f32; nc * pixels];
                for (row, &bias) in logits.chunks_exact_mut(pixels).zip(b) {
                    row.fill(bias);
                }
                gemm(
                    MatMut::from_row_major_slice_mut(&mut logits, nc, pixels),
                    Accum::Add,
                    MatRef::from_row_major_slice(w, nc, nc),
                    MatRef::from_row_major_slice(&stacked, nc, pixels),
                    Par::rayon(rayon::current_num_threads().max(1)),
                );
                for p in 0..pixels {
                    let max = (0..nc)
                        .map(|k| logits[k * pixels + p])
                        .fold(f32::MIN, f32::max);
                    let mut sum = 0.0f32;
                    for k in 0..nc {
                        let e = (logits[k * pixels + p] - max).exp();
                        logits[k * pixels + p] = e;
                        sum += e;
                    }
                    let scale = c as f32 / sum;
                    for k in 0..c {
                        out[k * pixels + p] = (0..n)
                            .map(|j| {
                                stacked[(j * c + k) * pixels + p] * logits[(j * c + k) * pixels + p]
                            })
                            .sum::<f32>()
                            * scale;
                    }
                }
            }
        }
        Ok(out)
    }
}

/// The whole Pixel-Voxel network compiled for the CPU engine.
#[derive(Debug, Clone)]
pub struct CpuPvNet {
    /// PixelNet.
    pub pixel: CpuPixelNet,
    /// VoxelNet.
    pub voxel: CpuVoxelNet,
    fuse16: CpuFusion,
    fuse8: CpuFusion,
    fuse4: CpuFusion,
}

/// One point sampling for [`CpuPvNet::forward`]: `6 × n` points, `n` flags, the grid.
#[derive(Debug, Clone, Copy)]
pub struct CpuCloud<'a> {
    /// `6 × n` channel-major (x, y, z, R, G, B).
    pub points: &'a [f32],
    /// `n`: 1 where the grid cell has a point.
    pub valid: &'a [f32],
    /// Rows and columns of the grid (`n` = rows · columns).
    pub grid: [usize; 2],
}

impl CpuPvNet {
    /// Compiles a Pixel-Voxel network.
    pub fn compile(net: &PvNet) -> Result<Self> {
        let pixel = CpuPixelNet::compile(&net.pixel)?;
        let voxel = CpuVoxelNet::compile(&net.voxel)?;
        if pixel.classes() != voxel.classes() {
            return Err(PvNetError::Config(format!(
                "PixelNet scores {} classes and VoxelNet {}",
                pixel.classes(),
                voxel.classes()
            )));
        }
        Ok(Self {
            pixel,
            voxel,
            fuse16: CpuFusion::compile(&net.fuse16)?,
            fuse8: CpuFusion::compile(&net.fuse8)?,
            fuse4: CpuFusion::compile(&net.fuse4)?,
        })
    }

    /// The kernels PixelNet's engine runs on ([`CpuPixelNet::kernels`]).
    pub fn kernels(&self) -> Kernels {
        self.pixel.kernels()
    }

    /// The same network on other kernels ([`CpuPixelNet::with_kernels`]); VoxelNet and
    /// the fusion are faer's GEMMs only, which choose their own.
    pub fn with_kernels(mut self, kernels: Kernels) -> Result<Self> {
        self.pixel = self.pixel.with_kernels(kernels)?;
        Ok(self)
    }

    /// [`PvNet::forward`] for one frame: `classes × h × w` scores.
    ///
    /// # Shapes
    /// - `rgb`: `3 × h × w`; `clouds`: the samplings at strides 4, 8 and 16
    pub fn forward(
        &self,
        rgb: &[f32],
        size: [usize; 2],
        clouds: [CpuCloud<'_>; 3],
        branch: crate::Branch,
    ) -> Result<Vec<f32>> {
        let c = self.pixel.classes();
        let [h, w] = size;
        for (cloud, stride) in clouds.iter().zip(POINT_STRIDES) {
            let [gh, gw] = cloud.grid;
            if gh * gw != cloud.valid.len() || gh == 0 || gw == 0 {
                return Err(PvNetError::Input(format!(
                    "a {gh}x{gw} point grid (stride {stride}) with {} flags",
                    cloud.valid.len()
                )));
            }
        }
        let voxel = |cloud: &CpuCloud<'_>| self.voxel.point_scores(cloud.points, cloud.valid);
        match branch {
            crate::Branch::Pixel => self.pixel.forward(rgb, size),
            crate::Branch::Voxel => {
                let v = voxel(&clouds[0])?;
                Ok(resize_planes(&v, c, clouds[0].grid, size))
            }
            crate::Branch::Fused => {
                let s = self.pixel.scores(rgb, size)?;
                let [c4, c8, c16] = &clouds;
                let fuse = |f: &CpuFusion,
                            coarse: (&[f32], [usize; 2]),
                            skip: &(Vec<f32>, [usize; 2]),
                            cloud: &CpuCloud<'_>|
                 -> Result<Vec<f32>> {
                    let at = skip.1;
                    let up = resize_planes(coarse.0, c, coarse.1, at);
                    let v = resize_planes(&voxel(cloud)?, c, cloud.grid, at);
                    f.forward(&[&up, &skip.0, &v], c, at[0] * at[1])
                };
                let f16 = fuse(&self.fuse16, (&s.context.0, s.context.1), &s.pool4, c16)?;
                let f8 = fuse(&self.fuse8, (&f16, s.pool4.1), &s.pool3, c8)?;
                let f4 = fuse(&self.fuse4, (&f8, s.pool3.1), &s.pool2, c4)?;
                Ok(resize_planes(&f4, c, s.pool2.1, [h, w]))
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A deterministic pseudo-random value in [-1, 1).
    fn noise(i: usize, seed: usize) -> f32 {
        let x = (i as u64 ^ (seed as u64) << 32).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        ((x >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }

    fn conv(k: usize, cin: usize, cout: usize, relu: bool, seed: usize, stride: usize) -> Conv {
        let folded: Vec<f32> = (0..cout * cin * k * k)
            .map(|i| 0.3 * noise(i, seed))
            .collect();
        let rows = (0..k)
            .map(|dy| {
                let mut m = vec![0.0f32; k * cin * cout];
                for dx in 0..k {
                    for ci in 0..cin {
                        for co in 0..cout {
                            m[(dx * cin + ci) * cout + co] =
                                folded[((co * cin + ci) * k + dy) * k + dx];
                        }
                    }
                }
                m
            })
            .collect();
        Conv {
            kernel: k,
            cin,
            cout,
            rows,
            bias: (0..cout).map(|i| noise(i, seed + 1)).collect(),
            relu,
            stride,
            winograd: Default::default(),
        }
    }

    /// The convolution by its definition, on the unpadded image.
    fn reference(c: &Conv, x: &Image) -> Vec<f32> {
        let (h, w, k, half) = (
            x.h as isize,
            x.w as isize,
            c.kernel,
            (c.kernel / 2) as isize,
        );
        let s = c.stride as isize;
        let (oh, ow) = (x.h / c.stride, x.w / c.stride);
        let mut out = vec![0.0f32; c.cout * oh * ow];
        for co in 0..c.cout {
            for y in 0..oh as isize {
                for xx in 0..ow as isize {
                    let mut acc = f64::from(c.bias[co]);
                    for ci in 0..c.cin {
                        for dy in 0..k {
                            for dx in 0..k {
                                let sy = s * y + dy as isize - half;
                                let sx = s * xx + dx as isize - half;
                                if sy < 0 || sx < 0 || sy >= h || sx >= w {
                                    continue;
                                }
                                let v = x.data[x.at(sy as usize, sx as usize) + ci];
                                let wt = c.rows[dy][(dx * c.cin + ci) * c.cout + co];
                                acc += f64::from(v) * f64::from(wt);
                            }
                        }
                    }
                    let v = acc as f32;
                    out[(co * oh + y as usize) * ow + xx as usize] =
                        if c.relu { v.max(0.0) } else { v };
                }
            }
        }
        out
    }

    fn has_non_zero_border(y: &Image) -> bool {
        let wp = y.padded_width();
        y.data.chunks_exact(y.c).enumerate().any(|(p, v)| {
            let (row, col) = (p / wp, p % wp);
            let inside = (y.pad..y.pad + y.h).contains(&row) && (y.pad..y.pad + y.w).contains(&col);
            !inside && v.iter().any(|&v| v != 0.0)
        })
    }

    #[test]
    fn every_convolution_path_equals_the_definition() {
        // Expect: direct, F(4x4,3x3), F(2x2,3x3), F(2x2,5x5) and stride-2 convolutions, on
        // images padded more than they need, in both execution modes and on every kernel
        // choice this CPU supports, equal the textbook sum to 1e-4; borders stay zero.
        let cases = [
            // (k, cin, cout, h, w, pad, stride): 12x20 takes F(4,3), 6x10 F(2,3), 5x7 the
            // direct path.
            (3, 8, 16, 12, 20, 1, 1),
            (3, 16, 8, 6, 10, 2, 1),
            (3, 8, 8, 5, 7, 1, 1),
            (5, 8, 16, 6, 8, 2, 1),
            (5, 8, 8, 5, 5, 3, 1),
            (1, 8, 5, 6, 10, 1, 1),
            (3, 3, 8, 8, 8, 1, 1),
            // Channels in 16s: the 16-lane AVX-512 transforms.
            (3, 16, 32, 12, 20, 1, 1),
            (5, 16, 16, 6, 8, 2, 1),
            // Many tile rows: the band mode of the Winograd path and the blocked direct path.
            (3, 8, 8, 200, 96, 1, 1),
            (3, 16, 16, 200, 96, 1, 1),
            // Stride 2: a ResNet stem, a down-sampling 3x3 and a 1x1 shortcut.
            (7, 3, 8, 16, 12, 3, 2),
            (3, 8, 16, 12, 20, 1, 2),
            (1, 8, 16, 10, 6, 1, 2),
        ];
        let supported = Kernels::supported();
        println!("kernels tested here: {supported:?}");
        for kernels in supported {
            // One workspace for all cases: buffers are reused from case to case.
            let ws = Workspace::new(kernels);
            for (i, &(k, cin, cout, h, w, pad, stride)) in cases.iter().enumerate() {
                let c = conv(k, cin, cout, i % 2 == 0, i, stride);
                let planes: Vec<f32> = (0..cin * h * w).map(|j| noise(j, 100 + i)).collect();
                let x = Image::from_planes(&ws, &planes, cin, h, w, pad);
                let y = c.forward(&x).unwrap();
                assert_eq!([y.h, y.w], [h / stride, w / stride], "case {i}");
                let expected = reference(&c, &x);
                let diff = max_diff(&y.to_planes(), &expected);
                assert!(diff < 1e-4, "{kernels} case {i}: max diff {diff}");
                assert!(
                    !has_non_zero_border(&y),
                    "{kernels} case {i}: a non-zero border"
                );
                if stride == 1 {
                    let diff = max_diff(&c.forward_direct(&x).to_planes(), &expected);
                    assert!(diff < 1e-4, "{kernels} case {i} (direct): max diff {diff}");
                }
            }
        }
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn strided_max_pool_and_residual_sum_by_hand() {
        // Expect: the 3x3 stride-2 pool (padding 1) of a 4x4 ramp takes each window's largest
        // value; relu(a + b) of two images keeps zero borders.
        let planes: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let ws = Workspace::new(Kernels::detect());
        let x = Image::from_planes(&ws, &planes, 1, 4, 4, 1);
        let pooled = x.max_pool3();
        // Windows centred on (0,0), (0,2), (2,0), (2,2): rows/cols -1..1 and 1..3.
        assert_eq!(pooled.to_planes(), vec![5.0, 7.0, 13.0, 15.0]);
        assert!(!has_non_zero_border(&pooled));
        let neg = Image::from_planes(
            &ws,
            &planes.iter().map(|v| -2.0 * v).collect::<Vec<_>>(),
            1,
            4,
            4,
            1,
        );
        let sum = x.clone().add_relu(&neg).unwrap();
        assert!(sum.to_planes().iter().all(|&v| v == 0.0));
        let sum = x.clone().add_relu(&x).unwrap().to_planes();
        assert_eq!(sum, planes.iter().map(|v| 2.0 * v).collect::<Vec<_>>());
        assert!(x.add_relu(&pooled).is_err());
    }

    #[test]
    fn resize_matches_half_pixel_bilinear_by_hand() {
        // Expect: 2 -> 4 columns gives PyTorch's align_corners=false values [a, .75a+.25b,
        // .25a+.75b, b]; 2x2 -> 4x4 is that along both axes (the outer product of the axis
        // weights); the same size is a copy.
        let out = resize_planes(&[1.0, 5.0], 1, [1, 2], [1, 4]);
        assert_eq!(out, vec![1.0, 2.0, 4.0, 5.0]);
        let grid = [1.0, 5.0, 9.0, 17.0];
        let out = resize_planes(&grid, 1, [2, 2], [4, 4]);
        let axis = [[1.0, 0.0], [0.75, 0.25], [0.25, 0.75], [0.0, 1.0]];
        for (y, wy) in axis.iter().enumerate() {
            for (x, wx) in axis.iter().enumerate() {
                let expected: f32 = (0..2)
                    .flat_map(|i| (0..2).map(move |j| wy[i] * wx[j] * grid[i * 2 + j]))
                    .sum();
                assert!((out[y * 4 + x] - expected).abs() < 1e-6, "({y}, {x})");
            }
        }
        assert_eq!(
            resize_planes(&[1.0, 5.0], 1, [1, 2], [1, 2]),
            vec![1.0, 5.0]
        );
    }
}
