//! Resampling 8-bit images exactly as PIL (Pillow) does.
//!
//! Most published segmentation models document their preprocessing as
//! `Image.resize((w, h), Image.BILINEAR)` (or `BICUBIC`, `LANCZOS`, `BOX`). Pillow's resize is a
//! separable convolution, not textbook interpolation: when shrinking, the filter is widened by
//! the scale factor (so it averages like an antialiasing filter), the weights are rounded to
//! 22-bit fixed point, and the horizontal pass is rounded to 8 bits before the vertical pass.
//! [`Resize`] reproduces that arithmetic (`libImaging/Resample.c`: `precompute_coeffs`,
//! `normalize_coeffs_8bpc`, `ImagingResampleHorizontal_8bpc`, `ImagingResampleVertical_8bpc`)
//! step for step, so its output equals Pillow's to the last bit; `tests/data/pil/` holds
//! Pillow-made fixtures of a real frame that the tests compare against.
//!
//! Conventions: sizes are `(width, height)` as everywhere in `pvmap-core`; pixel centres sit at
//! half-integers (input pixel `x` covers `[x, x + 1)`), which is Pillow's convention and
//! OpenCV's `INTER_LINEAR` one; an axis whose size does not change is copied, not filtered (as
//! Pillow skips that pass).
//!
//! ```
//! use pvmap_core::resample::{Filter, Resize};
//! use pvmap_core::RgbImage;
//!
//! let frame = RgbImage::from_fn(640, 480, |x, y| [x as u8, y as u8, 128]);
//! let to_model = Resize::new((640, 480), (513, 513), Filter::Bilinear)?;
//! let input = to_model.apply(&frame)?;
//! assert_eq!(input.dimensions(), (513, 513));
//! assert_eq!(input.get(256, 256).map(|p| p[2]), Some(128));
//! # Ok::<(), pvmap_core::Error>(())
//! ```

use crate::error::{Error, Result};
use crate::image::Image;
use rayon::prelude::*;

/// Fixed-point precision of the weights: Pillow's `PRECISION_BITS` (32 − 8 − 2), which leaves
/// room for a 255 × weight sum with negative lobes in an `i32`.
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Pillow's resampling filters (`Image.Resampling`), by the names Pillow gives them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Filter {
    /// `BOX`: each output averages the inputs under it (support 0.5).
    Box,
    /// `BILINEAR`: the triangle (tent) filter, support 1.
    Bilinear,
    /// `BICUBIC`: Keys' cubic convolution with a = −0.5, support 2.
    Bicubic,
    /// `LANCZOS`: a sinc windowed by a sinc three lobes wide, support 3.
    Lanczos,
}

impl Filter {
    /// The filter's half-width at scale 1, in input pixels.
    fn support(self) -> f64 {
        match self {
            Filter::Box => 0.5,
            Filter::Bilinear => 1.0,
            Filter::Bicubic => 2.0,
            Filter::Lanczos => 3.0,
        }
    }

    /// The filter's weight at `x` (Pillow's `box_filter`, `bilinear_filter`, ...).
    fn weight(self, x: f64) -> f64 {
        match self {
            Filter::Box => {
                if x > -0.5 && x <= 0.5 {
                    1.0
                } else {
                    0.0
                }
            }
            Filter::Bilinear => {
                let x = x.abs();
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            Filter::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            Filter::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
        }
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

/// One axis's taps: for each output, the first input and its fixed-point weights.
#[derive(Debug, Clone)]
struct Taps {
    /// Inputs per output (the longest list; shorter ones are padded with zero weights).
    width: usize,
    /// The first input of each output.
    first: Vec<usize>,
    /// The number of inputs of each output.
    count: Vec<usize>,
    /// `width` weights per output, in units of 2^-22.
    weights: Vec<i32>,
}

impl Taps {
    /// Pillow's `precompute_coeffs` then `normalize_coeffs_8bpc` for `from` inputs to `to`
    /// outputs over the whole axis.
    fn new(from: usize, to: usize, filter: Filter) -> Self {
        let scale = from as f64 / to as f64;
        let filter_scale = scale.max(1.0);
        let support = filter.support() * filter_scale;
        let width = support.ceil() as usize * 2 + 1;
        let inverse = 1.0 / filter_scale;
        let mut first = Vec::with_capacity(to);
        let mut count = Vec::with_capacity(to);
        let mut weights = vec![0i32; to * width];
        let mut k = vec![0.0f64; width];
        for (o, row) in weights.chunks_exact_mut(width).enumerate() {
            let center = (o as f64 + 0.5) * scale;
            // C's `(int)` truncates toward zero, as `as i64` does.
            let lo = ((center - support + 0.5) as i64).max(0);
            let hi = ((center + support + 0.5) as i64).min(from as i64);
            let n = (hi - lo).max(0) as usize;
            let mut sum = 0.0;
            for (x, w) in k.iter_mut().enumerate().take(n) {
                *w = filter.weight((x as f64 + lo as f64 - center + 0.5) * inverse);
                sum += *w;
            }
            for (dst, &w) in row.iter_mut().zip(&k[..n]) {
                let w = if sum != 0.0 { w / sum } else { w };
                let fixed = w * f64::from(1u32 << PRECISION_BITS);
                *dst = if w < 0.0 {
                    (-0.5 + fixed) as i32
                } else {
                    (0.5 + fixed) as i32
                };
            }
            first.push(lo as usize);
            count.push(n);
        }
        Self {
            width,
            first,
            count,
            weights,
        }
    }

    fn of(&self, o: usize) -> (usize, &[i32]) {
        let w = &self.weights[o * self.width..][..self.count[o]];
        (self.first[o], w)
    }
}

/// Pillow's `clip8`: the accumulator back to 8 bits, saturating.
#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// The rounding offset every accumulator starts from (one half in fixed point).
const HALF: i32 = 1 << (PRECISION_BITS - 1);

/// A resize from one image size to another with one of Pillow's filters, its weights computed
/// once (a segmenter resizes every frame of a sequence between the same two sizes).
#[derive(Debug, Clone)]
pub struct Resize {
    from: (u32, u32),
    to: (u32, u32),
    /// `None` where the width does not change (Pillow skips that pass).
    horizontal: Option<Taps>,
    /// `None` where the height does not change.
    vertical: Option<Taps>,
}

impl Resize {
    /// A resize from `from = (width, height)` to `to = (width, height)`; fails on a zero size.
    pub fn new(from: (u32, u32), to: (u32, u32), filter: Filter) -> Result<Self> {
        if from.0 == 0 || from.1 == 0 || to.0 == 0 || to.1 == 0 {
            return Err(Error::InvalidArgument(format!(
                "cannot resize {}x{} to {}x{}: a size is zero",
                from.0, from.1, to.0, to.1
            )));
        }
        let axis = |f: u32, t: u32| (f != t).then(|| Taps::new(f as usize, t as usize, filter));
        Ok(Self {
            from,
            to,
            horizontal: axis(from.0, to.0),
            vertical: axis(from.1, to.1),
        })
    }

    /// The input size `(width, height)` this resize takes.
    pub fn from_size(&self) -> (u32, u32) {
        self.from
    }

    /// The output size `(width, height)` it makes.
    pub fn to_size(&self) -> (u32, u32) {
        self.to
    }

    /// `image` resized; fails if its size is not [`Resize::from_size`].
    pub fn apply<const N: usize>(&self, image: &Image<[u8; N]>) -> Result<Image<[u8; N]>> {
        if image.dimensions() != self.from {
            return Err(Error::InvalidArgument(format!(
                "a resize made for {}x{} images was given a {}x{} image",
                self.from.0,
                self.from.1,
                image.width(),
                image.height()
            )));
        }
        let (w, h) = (self.from.0 as usize, self.from.1 as usize);
        let (ow, oh) = (self.to.0 as usize, self.to.1 as usize);
        let mid: Vec<[u8; N]> = match &self.horizontal {
            None => image.as_slice().to_vec(),
            Some(taps) => {
                let mut mid = vec![[0u8; N]; h * ow];
                mid.par_chunks_mut(ow)
                    .zip(image.as_slice().par_chunks(w))
                    .for_each(|(row, line)| {
                        for (o, px) in row.iter_mut().enumerate() {
                            let (lo, weights) = taps.of(o);
                            let mut acc = [HALF; N];
                            for (src, &k) in line[lo..].iter().zip(weights) {
                                for c in 0..N {
                                    acc[c] += i32::from(src[c]) * k;
                                }
                            }
                            *px = acc.map(clip8);
                        }
                    });
                mid
            }
        };
        let out = match &self.vertical {
            None => mid,
            Some(taps) => {
                let mut out = vec![[0u8; N]; oh * ow];
                out.par_chunks_mut(ow).enumerate().for_each_init(
                    || vec![[HALF; N]; ow],
                    |acc, (y, row)| {
                        acc.fill([HALF; N]);
                        let (lo, weights) = taps.of(y);
                        for (r, &k) in weights.iter().enumerate() {
                            let line = &mid[(lo + r) * ow..][..ow];
                            for (a, src) in acc.iter_mut().zip(line) {
                                for c in 0..N {
                                    a[c] += i32::from(src[c]) * k;
                                }
                            }
                        }
                        for (px, a) in row.iter_mut().zip(acc.iter()) {
                            *px = a.map(clip8);
                        }
                    },
                );
                out
            }
        };
        Image::from_vec(self.to.0, self.to.1, out)
    }
}

/// `image` resized to `to = (width, height)` with `filter`, as Pillow's
/// `image.resize(to, filter)` (weights computed for this call; keep a [`Resize`] to reuse them).
pub fn resize<const N: usize>(
    image: &Image<[u8; N]>,
    to: (u32, u32),
    filter: Filter,
) -> Result<Image<[u8; N]>> {
    Resize::new(image.dimensions(), to, filter)?.apply(image)
}

/// Pillow's `NEAREST` source index for each of `to` outputs over `from` inputs along one axis.
///
/// Pillow resizes by nearest neighbour as an affine transform (`ImagingScaleAffine`): the source
/// coordinate starts at half a step and *accumulates* the step `from / to` in `f64`, each index
/// its floor. That is `⌊(o + ½) · from / to⌋` up to the accumulated rounding, which differs at a
/// few outputs for some sizes (128 → 480 has 28), so this follows the accumulation. `to` or
/// `from` of zero gives no indices.
pub fn nearest_indices(from: u32, to: u32) -> Vec<u32> {
    if from == 0 {
        return Vec::new();
    }
    let step = f64::from(from) / f64::from(to);
    let mut x = step * 0.5;
    (0..to)
        .map(|_| {
            let i = (x as u32).min(from - 1);
            x += step;
            i
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every filter's fixed-point weights sum to one (2^22) within the rounding of each weight,
    /// for shrinking, growing and unit scales.
    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for filter in [
            Filter::Box,
            Filter::Bilinear,
            Filter::Bicubic,
            Filter::Lanczos,
        ] {
            for (from, to) in [(640, 513), (480, 513), (7, 3), (3, 11), (100, 1)] {
                let taps = Taps::new(from, to, filter);
                for o in 0..to {
                    let (lo, w) = taps.of(o);
                    assert!(lo + w.len() <= from, "{filter:?} {from}->{to} output {o}");
                    let sum: i64 = w.iter().map(|&k| i64::from(k)).sum();
                    let slack = w.len() as i64;
                    assert!(
                        (sum - (1 << PRECISION_BITS)).abs() <= slack,
                        "{filter:?} {from}->{to} output {o}: {sum}"
                    );
                }
            }
        }
    }

    /// A constant image stays that constant under every filter and scale (the weights are
    /// normalised, and a half in fixed point rounds the sum back).
    #[test]
    fn constants_stay_constant() {
        let flat = Image::filled(37, 23, [0u8, 97, 255]);
        for filter in [
            Filter::Box,
            Filter::Bilinear,
            Filter::Bicubic,
            Filter::Lanczos,
        ] {
            for to in [(13, 9), (80, 51), (37, 50), (5, 23), (1, 1)] {
                let out = resize(&flat, to, filter).unwrap();
                assert!(
                    out.as_slice().iter().all(|&p| p == [0, 97, 255]),
                    "{filter:?} to {to:?}"
                );
            }
        }
    }

    /// Halving a two-pixel-period stripe with the box filter averages each pair, the textbook
    /// answer: (0 + 200) / 2 = 100 everywhere.
    #[test]
    fn box_halving_averages_pairs() {
        let stripes = Image::from_fn(8, 2, |x, _| [if x % 2 == 0 { 0u8 } else { 200 }]);
        let out = resize(&stripes, (4, 2), Filter::Box).unwrap();
        assert!(out.as_slice().iter().all(|&p| p == [100]));
    }

    /// Growing a horizontal ramp 0, 100, 200 to six pixels with the bilinear filter gives the
    /// tent interpolation at centres (x + 0.5) / 2 - 0.5, clamped at the edges: 0, 25, 75, 125,
    /// 175, 200 (by hand).
    #[test]
    fn bilinear_growth_interpolates_between_centres() {
        let ramp = Image::from_fn(3, 1, |x, _| [(x * 100) as u8]);
        let out = resize(&ramp, (6, 1), Filter::Bilinear).unwrap();
        let values: Vec<u8> = out.as_slice().iter().map(|p| p[0]).collect();
        assert_eq!(values, [0, 25, 75, 125, 175, 200]);
    }

    /// Zero sizes and an image of the wrong size are errors, not panics.
    #[test]
    fn bad_sizes_are_errors() {
        assert!(Resize::new((0, 4), (2, 2), Filter::Bilinear).is_err());
        assert!(Resize::new((4, 4), (2, 0), Filter::Bilinear).is_err());
        let r = Resize::new((4, 4), (2, 2), Filter::Bilinear).unwrap();
        assert!(r.apply(&Image::filled(5, 4, [0u8; 3])).is_err());
    }
}
