//! Channel concatenation and elementwise binary operators on channel-last images.

use rayon::prelude::*;

use crate::workspace::fit;
use crate::Activation;

/// Concatenates images of the same `h × w` along channels.
pub fn concat_channels(parts: &[(&[f32], usize)], pixels: usize, out: Vec<f32>) -> Vec<f32> {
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
pub enum Binary {
    /// `a + b`.
    Add,
    /// `a − b`.
    Sub,
    /// `a · b`.
    Mul,
    /// `a / b`.
    Div,
}

impl Binary {
    /// `a ∘ b`.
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
pub fn binary(a: &mut [f32], b: &[f32], op: Binary, b_first: bool, activation: Activation) {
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

/// `a += b`, value by value.
pub fn add_into(a: &mut [f32], b: &[f32]) {
    for (x, y) in a.iter_mut().zip(b) {
        *x += y;
    }
}

/// `activation` on every value, in parallel blocks.
pub fn activate(values: &mut [f32], activation: Activation) {
    if activation != Activation::Identity {
        values
            .par_chunks_mut(4096)
            .for_each(|block| activation.apply_slice(block));
    }
}
