//! Depthwise convolutions (`group = cin = cout`) of unpadded channel-last images, one output row
//! a task.
//!
//! On AVX2, an interior pixel (every tap inside the image) is computed one vector of 8 channels
//! at a time with its sum in a register over all taps (XNNPACK's order): two loads per
//! multiply-add, where summing tap by tap over the pixel's channels in memory takes three
//! loads and a store. Border pixels, channels past the last whole vector, and CPUs without
//! AVX2 sum tap by tap (the compiler vectorises it). Both add in the same order (the bias, then
//! the taps by rows and columns) with separate multiplies and adds, so the results are the same
//! to the bit.

use rayon::prelude::*;

use pvmap_core::cpu::Avx2;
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
    // Interior columns: every tap of the kernel row inside the image.
    let kw = window.kernel[1];
    let inside = |ox: usize| {
        kw > 0 && window.source(1, ox, 0).is_some() && window.source(1, ox, kw - 1).is_some()
    };
    let first = (0..ow).find(|&ox| inside(ox)).unwrap_or(ow);
    let end = (first..ow).find(|&ox| !inside(ox)).unwrap_or(ow);
    let avx2 = Avx2::detect().filter(|_| c >= LANES);
    let vector = if avx2.is_some() { c - c % LANES } else { 0 };
    out.par_chunks_mut(ow * c)
        .enumerate()
        .for_each(|(oy, row)| {
            if let Some(token) = avx2 {
                interior_avx2(token, input, window, weights, oy, row, first..end);
            }
            let done = Done {
                columns: first..end,
                channels: vector,
            };
            depthwise_row(input, window, weights, activation, oy, row, &done);
        });
    out
}

/// Channels per AVX2 vector.
const LANES: usize = 8;

/// What the AVX2 pass computed already: channels `..channels` of the pixels in `columns`.
struct Done {
    columns: std::ops::Range<usize>,
    channels: usize,
}

/// The sums (bias and taps, no activation) of channels `..c - c % 8` of the row's interior
/// pixels `columns`, one vector of 8 channels at a time in a register.
#[allow(unsafe_code)]
fn interior_avx2(
    token: Avx2,
    input: &[f32],
    window: &Window,
    weights: &DepthwiseWeights,
    oy: usize,
    row: &mut [f32],
    columns: std::ops::Range<usize>,
) {
    let _ = token;
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the token proves the CPU has AVX2.
    unsafe {
        interior_avx2_on(input, window, weights, oy, row, columns)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (input, window, weights, oy, row, columns);
}

/// Taps up to which the AVX2 pass runs (7×7 kernels); larger kernels sum tap by tap.
const MAX_TAPS: usize = 49;

// Unsafe: AVX2 loads and stores through pointers into slices whose bounds are checked once a
// pixel (every tap's input run and weight run of `c` values lies inside its slice).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(unsafe_code)]
unsafe fn interior_avx2_on(
    input: &[f32],
    window: &Window,
    weights: &DepthwiseWeights,
    oy: usize,
    row: &mut [f32],
    columns: std::ops::Range<usize>,
) {
    use std::arch::x86_64::*;
    let c = weights.channels;
    let vector = c - c % LANES;
    if window.kernel[0] * window.kernel[1] > MAX_TAPS
        || weights.bias.len() < c
        || row.len() < columns.end * c
    {
        return;
    }
    // Per pixel: the taps inside the image, as offsets of their input runs and weight runs (an
    // indirection list, as XNNPACK's), in row-major tap order.
    let mut src = [0usize; MAX_TAPS];
    let mut wts = [0usize; MAX_TAPS];
    for ox in columns {
        let mut n = 0;
        let mut inside = true;
        window.for_each_tap(oy, ox, |tap, pixel| {
            src[n] = pixel * c;
            wts[n] = tap * c;
            inside &= (pixel + 1) * c <= input.len() && (tap + 1) * c <= weights.taps.len();
            n += 1;
        });
        if !inside {
            continue;
        }
        let (inp, w, bias) = (input.as_ptr(), weights.taps.as_ptr(), weights.bias.as_ptr());
        let out = row.as_mut_ptr().add(ox * c);
        // Four vectors at a time (independent sums for the out-of-order core), then one.
        let mut cb = 0;
        while cb + 4 * LANES <= vector {
            // SAFETY: cb + 32 <= c: within the bias, each checked run and the output pixel.
            let mut acc = [0; 4].map(|_| _mm256_setzero_ps());
            for (j, a) in acc.iter_mut().enumerate() {
                *a = _mm256_loadu_ps(bias.add(cb + j * LANES));
            }
            for t in 0..n {
                let (s, k) = (inp.add(src[t] + cb), w.add(wts[t] + cb));
                for (j, a) in acc.iter_mut().enumerate() {
                    let p = _mm256_mul_ps(
                        _mm256_loadu_ps(s.add(j * LANES)),
                        _mm256_loadu_ps(k.add(j * LANES)),
                    );
                    *a = _mm256_add_ps(*a, p);
                }
            }
            for (j, a) in acc.iter().enumerate() {
                _mm256_storeu_ps(out.add(cb + j * LANES), *a);
            }
            cb += 4 * LANES;
        }
        while cb < vector {
            // SAFETY: cb + 8 <= c, as above.
            let mut acc = _mm256_loadu_ps(bias.add(cb));
            for t in 0..n {
                let s = _mm256_loadu_ps(inp.add(src[t] + cb));
                let k = _mm256_loadu_ps(w.add(wts[t] + cb));
                acc = _mm256_add_ps(acc, _mm256_mul_ps(s, k));
            }
            _mm256_storeu_ps(out.add(cb), acc);
            cb += LANES;
        }
    }
}

multiversion! {
    /// One output row of a depthwise convolution, except what the AVX2 pass did (`done`):
    /// per output pixel, its taps accumulated while the pixel's channels stay in L1, then the
    /// activation on the whole pixel.
    fn depthwise_row(
        input: &[f32],
        window: &Window,
        weights: &DepthwiseWeights,
        activation: Activation,
        oy: usize,
        row: &mut [f32],
        done: &Done,
    ) {
        let c = weights.channels;
        for (ox, px) in row.chunks_exact_mut(c).enumerate() {
            let from = if done.columns.contains(&ox) { done.channels } else { 0 };
            let rest = &mut px[from..];
            rest.copy_from_slice(&weights.bias[from..]);
            window.for_each_tap(oy, ox, |tap, pixel| {
                let tap = &weights.taps[tap * c + from..][..c - from];
                let src = &input[pixel * c + from..][..c - from];
                for ((o, &s), &w) in rest.iter_mut().zip(src).zip(tap) {
                    *o += s * w;
                }
            });
            activation.apply_slice(px);
        }
    }
}
