//! Padded channel-last images in pooled buffers: the layout of the row-GEMM and Winograd
//! convolutions ([`crate::PaddedConv`]).
//!
//! An image is `(h + 2·pad + 1) × (w + 2·pad) × c` values with zero borders and one spare row:
//! a `k×k` convolution then reads each kernel row's `k` taps as one contiguous run of `k·c`
//! values (module [`crate::conv`]), and its output lands in the next layer's padded layout.

use rayon::prelude::*;
use std::sync::Arc;

use pvmap_core::cpu::Isa;

use crate::workspace::Workspace;
use crate::NnError;

/// A channel-last image with zero borders: `(h + 2·pad + 1) × (w + 2·pad) × c`, its buffer
/// from (and, when dropped, back to) its network's [`Workspace`].
///
/// ```
/// use pvmap_nn::{Image, Workspace};
/// let ws = Workspace::new(pvmap_core::cpu::isa());
/// // One channel, 2×3, padded by 1: planes in, planes out.
/// let planes = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
/// let image = Image::from_planes(&ws, &planes, 1, 2, 3, 1);
/// assert_eq!(image.data.len(), (2 + 2 + 1) * (3 + 2));
/// assert_eq!(image.to_planes(), planes);
/// ```
#[derive(Debug)]
pub struct Image {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels.
    pub c: usize,
    /// Zero rows and columns on each side.
    pub pad: usize,
    /// `(h + 2·pad + 1) · (w + 2·pad) · c` values.
    pub data: Vec<f32>,
    /// Where the buffer came from and goes back to.
    pub ws: Arc<Workspace>,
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
    pub fn zeros_in(ws: &Arc<Workspace>, h: usize, w: usize, c: usize, pad: usize) -> Self {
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
    pub fn blank(&self, h: usize, w: usize, c: usize, pad: usize) -> Self {
        Self::zeros_in(&self.ws, h, w, c, pad)
    }

    /// An image in `ws` whose border is zero and whose interior is unspecified (stale
    /// values of a reused buffer): for producers that write every interior value, which
    /// saves clearing tens of megabytes a layer.
    pub fn bordered_in(ws: &Arc<Workspace>, h: usize, w: usize, c: usize, pad: usize) -> Self {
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
    pub fn bordered(&self, h: usize, w: usize, c: usize, pad: usize) -> Self {
        Self::bordered_in(&self.ws, h, w, c, pad)
    }

    /// A scratch buffer of `len` values from the workspace (contents unspecified).
    pub fn take(&self, len: usize) -> Vec<f32> {
        self.ws.pool.take(len)
    }

    /// Gives a scratch buffer back to the workspace.
    pub fn give(&self, buf: Vec<f32>) {
        self.ws.pool.give(buf);
    }

    /// The instruction set this image's layers run on.
    pub fn isa(&self) -> Isa {
        self.ws.isa
    }

    /// Columns with the padding.
    pub fn padded_width(&self) -> usize {
        self.w + 2 * self.pad
    }

    /// Pixel `(y, x)` of the unpadded image.
    pub fn at(&self, y: usize, x: usize) -> usize {
        ((y + self.pad) * self.padded_width() + x + self.pad) * self.c
    }

    /// From unpadded channel-last `h × w × c` values (the layout of the engine's other
    /// operators).
    pub fn from_pixels(
        ws: &Arc<Workspace>,
        pixels: &[f32],
        [h, w, c]: [usize; 3],
        pad: usize,
    ) -> Result<Self, NnError> {
        if pixels.len() != h * w * c {
            return Err(NnError::Shape(format!(
                "{} values for a {h}x{w} image of {c} channels",
                pixels.len()
            )));
        }
        let mut img = Self::bordered_in(ws, h, w, c, pad);
        let line = w * c;
        if line > 0 {
            for (y, src) in pixels.chunks_exact(line).enumerate() {
                let at = img.at(y, 0);
                img.data[at..at + line].copy_from_slice(src);
            }
        }
        Ok(img)
    }

    /// The unpadded channel-last `h × w × c` values, into `out` (resized to fit; every value
    /// written).
    pub fn to_pixels(&self, out: Vec<f32>) -> Vec<f32> {
        let line = self.w * self.c;
        let mut out = crate::workspace::fit(out, self.h * line);
        if line > 0 {
            for (y, dst) in out.chunks_exact_mut(line).enumerate() {
                let at = self.at(y, 0);
                dst.copy_from_slice(&self.data[at..at + line]);
            }
        }
        out
    }

    /// From channel-major `c × h × w` values.
    pub fn from_planes(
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
    pub fn to_planes(&self) -> Vec<f32> {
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
    pub fn max_pool(&self, pad: usize) -> Self {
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
    pub fn max_pool3(&self) -> Self {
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
    pub fn add_relu(mut self, other: &Image) -> Result<Self, NnError> {
        if (self.h, self.w, self.c, self.pad) != (other.h, other.w, other.c, other.pad) {
            return Err(NnError::Shape(format!(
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
    pub fn repad(&self, pad: usize) -> Self {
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
