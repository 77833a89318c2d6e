//! Max, average and global average pooling of channel-last images.

use rayon::prelude::*;

use crate::workspace::fit;
use crate::Window;

/// Max or average pooling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoolKind {
    /// The largest value of the window.
    Max,
    /// Average; `true` counts the padding in the divisor.
    Average(bool),
}

/// A `k × k` pool of an `h × w × c` image.
pub fn pool(input: &[f32], c: usize, window: &Window, kind: PoolKind, out: Vec<f32>) -> Vec<f32> {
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
                window.for_each_tap(oy, ox, |_, pixel| {
                    count += 1;
                    let src = &input[pixel * c..][..c];
                    match kind {
                        PoolKind::Max => px.iter_mut().zip(src).for_each(|(o, &s)| *o = o.max(s)),
                        PoolKind::Average(_) => px.iter_mut().zip(src).for_each(|(o, &s)| *o += s),
                    }
                });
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
pub fn global_average(input: &[f32], c: usize) -> Vec<f32> {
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
