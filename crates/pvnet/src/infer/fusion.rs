//! The softmax weighted fusion stack compiled.

use faer::{Accum, MatMut, MatRef, Par};

use pvmap_nn::elementwise::add_into;
use pvmap_nn::gemm;

use super::param;
use crate::fusion::Fusion;
use crate::{PvNetError, Result};

/// A fusion stack compiled for the CPU engine.
#[derive(Debug, Clone)]
pub(super) struct CpuFusion {
    /// `(n·c) × (n·c)` row-major (output channel, input channel) and bias; `None`: equal
    /// weights.
    pub(super) conv: Option<(Vec<f32>, Vec<f32>)>,
}

impl CpuFusion {
    pub(super) fn compile(f: &Fusion) -> Result<Self> {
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
    pub(super) fn forward(&self, maps: &[&[f32]], c: usize, pixels: usize) -> Result<Vec<f32>> {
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
