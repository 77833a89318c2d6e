//! A CPU inference engine for trained networks: [`CpuPixelNet`], [`CpuVoxelNet`] and
//! [`CpuPvNet`], compiled once from the burn modules and run on plain `f32` buffers.
//!
//! burn's CPU backend runs each layer as its own tensor operation (im2col, GEMM, batch norm,
//! ReLU, each through fresh buffers). For inference the layers are compiled onto pvmap's one
//! engine ([`pvmap_nn`]), with the same arithmetic up to floating-point rounding:
//!
//! - **Batch norm folded** into the convolution before it ([`pvmap_nn::batch_norm`], the one
//!   fold the ONNX planner uses too).
//! - **Convolutions on padded channel-last images** ([`pvmap_nn::PaddedConv`]): `k` GEMMs over
//!   the image itself, no `im2col` copy; Winograd `F(4×4, 3×3)` / `F(2×2, k×k)` where the
//!   channels come in multiples of 8 and the sizes allow (on PixelNet-VGG16 at 512×512 the
//!   engine and PyTorch differ by at most 6e-5 on scores up to 20; burn's forward: 4e-5);
//!   ResNets' stride-2 convolutions as one GEMM per output row and kernel row.
//! - **VoxelNet's global feature factored out**: the first head layer sees `[local; global]`
//!   with `global` the same for every point, so `W·[l; g] + b = W_l·l + (W_g·g + b)`; the
//!   second term is computed once per cloud, which removes about 60 % of VoxelNet's
//!   multiply-adds at the paper's widths.
//! - **The instruction set chosen at run time** ([`Isa`], `pvmap_core::cpu`'s one policy):
//!   the engine's transforms run on the best the CPU reports unless a test or benchmark pins
//!   another ([`CpuPixelNet::with_isa`]); faer's GEMMs make their own choice
//!   ([`Isa::faer_gemm`]).
//! - **One plan per input size** ([`pvmap_nn::plan`]): PixelNet's trunk, context stack and
//!   skip stacks are laid out as the engine's steps (the layers shared, not copied, between
//!   sizes) and run by the executor the ONNX models use, padded from the input to the scores;
//!   [`CpuPixelNet::scores_profiled`] times each step.
//! - **Buffers reused** ([`pvmap_nn::workspace`]): every image of a forward comes from its
//!   network's pool and goes back to it when dropped, with only its border cleared.
//!
//! Scores come out channel-major (`classes × h × w`), as burn's `[1, classes, h, w]`. Every
//! trunk compiles: VGG-16 and the small trunk, and the ResNets (the residual sum and ReLU in
//! one pass). The tests compare every network with burn's forward on the same weights.

use burn::module::Param;
use burn::tensor::Tensor;
use pvmap_nn::resize::resize_planes;
pub use pvmap_nn::Isa;

use crate::net::{FusionStage, PvNet, SkipLevel, POINT_STRIDES, WIRING};
use crate::{PvNetError, Result};

mod adapted;
mod conv;
mod fusion;
mod pixelnet;
mod voxelnet;

pub use adapted::CpuAdapted;
use conv::norm_affine;
use fusion::CpuFusion;
pub use pixelnet::{CpuPixelNet, CpuPixelScores};
pub use voxelnet::CpuVoxelNet;

fn values<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| PvNetError::Config(format!("reading {what}: {e:?}")))
}

fn param<const D: usize>(p: &Param<Tensor<D>>, what: &str) -> Result<Vec<f32>> {
    values(p.val(), what)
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

    /// The fusion stack of a stage of [`WIRING`].
    fn stack(&self, stage: &FusionStage) -> &CpuFusion {
        match stage.skip {
            SkipLevel::Pool4 => &self.fuse16,
            SkipLevel::Pool3 => &self.fuse8,
            SkipLevel::Pool2 => &self.fuse4,
        }
    }

    /// The instruction set PixelNet's engine runs on ([`CpuPixelNet::isa`]).
    pub fn isa(&self) -> Isa {
        self.pixel.isa()
    }

    /// The same network on another instruction set ([`CpuPixelNet::with_isa`]); VoxelNet and
    /// the fusion are faer's GEMMs only, which choose their own.
    pub fn with_isa(mut self, isa: Isa) -> Result<Self> {
        self.pixel = self.pixel.with_isa(isa)?;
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
                let (mut coarse, mut coarse_size) = s.context.clone();
                for stage in WIRING {
                    let (skip, at) = s.skip(stage.skip);
                    let cloud = &clouds[stage.cloud];
                    let up = resize_planes(&coarse, c, coarse_size, *at);
                    let v = resize_planes(&voxel(cloud)?, c, cloud.grid, *at);
                    coarse = self
                        .stack(&stage)
                        .forward(&[&up, skip, &v], c, at[0] * at[1])?;
                    coarse_size = *at;
                }
                Ok(resize_planes(&coarse, c, coarse_size, [h, w]))
            }
        }
    }
}
