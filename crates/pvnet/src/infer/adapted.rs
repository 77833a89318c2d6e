//! The adapted network's trainable part compiled ([`CpuAdapted`]): the pixel branch's
//! correction as one GEMM over the trunk's features, VoxelNet and the fusion stack as for
//! [`super::CpuPvNet`].

use faer::{Accum, MatMut, MatRef, Par};
use pvmap_nn::gemm;

use super::fusion::CpuFusion;
use super::{param, CpuVoxelNet};
use crate::adapted::{AdaptedPvNet, TrunkOutput};
use crate::data::CpuGrid;
use crate::{Branch, PvNetError, Result};

/// [`AdaptedPvNet`] compiled for the CPU engine.
#[derive(Debug, Clone)]
pub struct CpuAdapted {
    /// `feature_channels × classes`, row-major (burn's `Linear` layout).
    weight: Vec<f32>,
    bias: Vec<f32>,
    feature_channels: usize,
    /// Whether the correction acts on each class.
    corrected: Vec<bool>,
    /// VoxelNet.
    pub voxel: CpuVoxelNet,
    fusion: CpuFusion,
}

impl CpuAdapted {
    /// Compiles the trainable part.
    pub fn compile(net: &AdaptedPvNet) -> Result<Self> {
        let [f, c] = net.pixel.weight.dims();
        let weight = param(&net.pixel.weight, "pixel correction weight")?;
        let bias = match &net.pixel.bias {
            Some(b) => param(b, "pixel correction bias")?,
            None => vec![0.0; c],
        };
        let voxel = CpuVoxelNet::compile(&net.voxel)?;
        if voxel.classes() != c {
            return Err(PvNetError::Config(format!(
                "the pixel branch scores {c} classes and VoxelNet {}",
                voxel.classes()
            )));
        }
        Ok(Self {
            weight,
            bias,
            feature_channels: f,
            corrected: if net.corrected.len() == c {
                net.corrected.clone()
            } else {
                vec![true; c]
            },
            voxel,
            fusion: CpuFusion::compile(&net.fusion)?,
        })
    }

    /// Classes scored.
    pub fn classes(&self) -> usize {
        self.bias.len()
    }

    /// The pixel branch's scores, `classes × n` channel-major.
    pub fn pixel_scores(&self, trunk: &TrunkOutput) -> Result<Vec<f32>> {
        let (n, f, c) = (trunk.cells(), self.feature_channels, self.classes());
        if trunk.feature_channels != f
            || trunk.features.len() != n * f
            || trunk.classes != c
            || trunk.remap_log.len() != n * c
        {
            return Err(PvNetError::Input(format!(
                "the network takes {f} feature channels and {c} classes; the trunk gave {} and {} \
                 on {n} cells",
                trunk.feature_channels, trunk.classes
            )));
        }
        // scoresᵀ (c × n) = Wᵀ (c × f) · featuresᵀ (f × n) + b + remap_log ᵀ
        let mut out = vec![0.0f32; c * n];
        for (k, row) in out.chunks_exact_mut(n).enumerate() {
            for (p, v) in row.iter_mut().enumerate() {
                *v = self.bias[k] + trunk.remap_log[p * c + k];
            }
        }
        gemm(
            MatMut::from_row_major_slice_mut(&mut out, c, n),
            Accum::Add,
            MatRef::from_row_major_slice(&self.weight, f, c).transpose(),
            MatRef::from_row_major_slice(&trunk.features, n, f).transpose(),
            Par::rayon(rayon::current_num_threads().max(1)),
        );
        if self.corrected.iter().any(|&b| !b) {
            // Restricted correction (crate::adapted's module doc): per cell, the corrected
            // classes are renormalised to the trunk's total on them, the rest keep r.
            let seen: Vec<usize> = (0..c).filter(|&k| self.corrected[k]).collect();
            let lse = |value: &dyn Fn(usize) -> f32| -> f32 {
                let m = seen.iter().map(|&k| value(k)).fold(f32::MIN, f32::max);
                m + seen.iter().map(|&k| (value(k) - m).exp()).sum::<f32>().ln()
            };
            for p in 0..n {
                let r = &trunk.remap_log[p * c..(p + 1) * c];
                let shift = lse(&|k| r[k]) - lse(&|k| out[k * n + p]);
                for k in 0..c {
                    out[k * n + p] = if self.corrected[k] {
                        out[k * n + p] + shift
                    } else {
                        r[k]
                    };
                }
            }
        }
        Ok(out)
    }

    /// [`AdaptedPvNet::forward`] for one frame: `classes × n` scores on the trunk's grid.
    pub fn forward(
        &self,
        trunk: &TrunkOutput,
        cloud: &CpuGrid,
        branch: Branch,
    ) -> Result<Vec<f32>> {
        let n = trunk.cells();
        if cloud.grid != trunk.grid || cloud.valid.len() != n {
            return Err(PvNetError::Input(format!(
                "a {}x{} point grid for a {}x{} trunk grid",
                cloud.grid[0], cloud.grid[1], trunk.grid[0], trunk.grid[1]
            )));
        }
        match branch {
            Branch::Pixel => self.pixel_scores(trunk),
            Branch::Voxel => self.voxel.point_scores(&cloud.points, &cloud.valid),
            Branch::Fused => {
                let p = self.pixel_scores(trunk)?;
                let v = self.voxel.point_scores(&cloud.points, &cloud.valid)?;
                self.fusion.forward(&[&p, &v], self.classes(), n)
            }
        }
    }
}
