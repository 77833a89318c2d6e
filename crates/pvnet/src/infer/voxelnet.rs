//! VoxelNet compiled: the per-point MLPs as GEMMs over blocks of points, the global max pool,
//! the reshape.

use burn::nn::conv::Conv1d;
use burn::nn::{BatchNorm, PaddingConfig1d};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use pvmap_nn::gemm;

use super::{norm_affine, param, values};
use crate::voxelnet::VoxelNet;
use crate::{PvNetError, Result};

/// A per-point layer: `cin × cout` row-major weights with folded batch norm.
#[derive(Debug, Clone)]
pub(super) struct Dense {
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) weight: Vec<f32>,
    pub(super) bias: Vec<f32>,
    pub(super) relu: bool,
}

impl Dense {
    pub(super) fn from_burn(conv: &Conv1d, norm: Option<&BatchNorm>, relu: bool) -> Result<Self> {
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
        let mut weight = vec![0.0f32; cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                weight[ci * cout + co] = w[co * cin + ci];
            }
        }
        let mut bias = bias;
        if let Some(n) = norm {
            norm_affine(n, cout)?
                .fold(&mut weight, &mut bias)
                .map_err(|e| PvNetError::Config(e.to_string()))?;
        }
        Ok(Self {
            cin,
            cout,
            weight,
            bias,
            relu,
        })
    }

    /// `rows × cin` → `rows × cout`, single-threaded (callers parallelise over blocks).
    pub(super) fn forward(&self, x: &[f32]) -> Vec<f32> {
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
    pub(super) fn accumulate(&self, out: &mut [f32], x: &[f32], first: usize, cols: usize) {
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
    pub(super) local: Vec<Dense>,
    pub(super) global: Vec<Dense>,
    pub(super) head: Vec<Dense>,
    pub(super) score: Dense,
}

/// Points per block: a block runs through every layer while it is in cache.
pub(super) const POINT_BLOCK: usize = 512;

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
