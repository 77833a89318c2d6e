//! The Pixel-Voxel network: PixelNet and VoxelNet joined by three fusion stacks.
//!
//! **Wiring** (the paper says three softmax weighted fusion stacks each fuse three score maps
//! from PixelNet and VoxelNet, and that VoxelNet sees 16384, 4096 and 1024 points; our reading):
//! the FCN-style sums of PixelNet's skip architecture become fusion stacks, one per skip level,
//! each also taking VoxelNet's scores at that level's resolution:
//!
//! ```text
//! F₁₆ = fuse₁( up(context) , skip(pool4) , VoxelNet(1024 points, stride 16) )
//! F₈  = fuse₂( up(F₁₆)     , skip(pool3) , VoxelNet(4096 points, stride 8)  )
//! F₄  = fuse₃( up(F₈)      , skip(pool2) , VoxelNet(16384 points, stride 4) )
//! scores = up×4(F₄)
//! ```
//!
//! One VoxelNet (shared weights: a PointNet is indifferent to the number of points) scores the
//! three samplings. The three stacks are fine-tuned one after another in training stage 3,
//! matching the paper's "3 times fine-tuning".
//!
//! [`WIRING`] states this table once; both forwards (burn's and the CPU engine's) walk it.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

pub use crate::backbone::{Backbone, BackboneKind};
pub use crate::fusion::{Fusion, FusionKind};
pub use crate::input::{PointGrid, PvInput, ResizeKind, POINT_STRIDES};
use crate::layers::resize;
pub use crate::pixelnet::{PixelNet, PixelNetConfig, PixelScores};
pub use crate::voxelnet::{VoxelNet, VoxelNetConfig};

/// A PixelNet skip score map a fusion stack takes (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SkipLevel {
    /// pool4's skip score, stride 16.
    Pool4,
    /// pool3's skip score, stride 8.
    Pool3,
    /// pool2's skip score, stride 4.
    Pool2,
}

/// One fusion stack of the wiring.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FusionStage {
    /// The stride of its maps (16, 8 or 4); also which stack of [`PvNet`] it is.
    pub stride: usize,
    /// PixelNet's skip score it fuses, at whose resolution it works.
    pub skip: SkipLevel,
    /// The index into [`PvInput::clouds`] of the sampling VoxelNet scores for it.
    pub cloud: usize,
}

/// The wiring of the module documentation, in order: each stage fuses the previous stage's
/// output (the first: PixelNet's context score) upsampled to its skip map, the skip map, and
/// VoxelNet's scores on its sampling resized there; the last stage's output, upsampled to the
/// input, is the network's. Both forwards, burn's ([`PvNet::forward`]) and the CPU engine's
/// ([`crate::infer::CpuPvNet::forward`]), walk this table.
pub const WIRING: [FusionStage; 3] = [
    FusionStage {
        stride: 16,
        skip: SkipLevel::Pool4,
        cloud: 2,
    },
    FusionStage {
        stride: 8,
        skip: SkipLevel::Pool3,
        cloud: 1,
    },
    FusionStage {
        stride: 4,
        skip: SkipLevel::Pool2,
        cloud: 0,
    },
];

/// Which part of the network produces the scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branch {
    /// PixelNet alone (its FCN-style skip sums).
    Pixel,
    /// VoxelNet alone (its 16384-point scores, resized).
    Voxel,
    /// The whole Pixel-Voxel network.
    Fused,
}

/// The whole network's shape.
#[derive(Debug, Clone, PartialEq)]
pub struct PvNetConfig {
    /// PixelNet.
    pub pixel: PixelNetConfig,
    /// VoxelNet.
    pub voxel: VoxelNetConfig,
    /// The fusion stacks' kind.
    pub fusion: FusionKind,
    /// Network input size (rows, columns), multiples of 32 (paper: 512×512).
    pub input_size: [usize; 2],
    /// How colour images are resized to the input size (the paper: bilateral).
    pub resize: ResizeKind,
}

impl PvNetConfig {
    /// The paper's network on `backbone` at 512×512.
    pub fn paper(backbone: crate::backbone::BackboneKind, classes: usize) -> Self {
        Self {
            pixel: PixelNetConfig::paper(backbone, classes),
            voxel: VoxelNetConfig::paper(classes),
            fusion: FusionKind::SoftmaxWeighted,
            input_size: [512, 512],
            resize: ResizeKind::Bilateral,
        }
    }

    /// The CPU model (small trunk, narrow context and VoxelNet) at 224×288 (rows × columns,
    /// the 4:3-ish frames of RGB-D sensors at about a third of their pixels).
    pub fn small(classes: usize) -> Self {
        Self {
            pixel: PixelNetConfig::small(classes),
            voxel: VoxelNetConfig::small(classes),
            fusion: FusionKind::SoftmaxWeighted,
            input_size: [224, 288],
            resize: ResizeKind::Bilinear,
        }
    }

    /// Classes scored.
    pub fn classes(&self) -> usize {
        self.pixel.classes
    }

    /// Checks the sizes; names what is wrong.
    pub fn validate(&self) -> crate::Result<()> {
        let [h, w] = self.input_size;
        if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
            return Err(crate::PvNetError::Config(format!(
                "input_size {h}x{w} must be positive multiples of 32"
            )));
        }
        if self.pixel.classes != self.voxel.classes || self.pixel.classes < 2 {
            return Err(crate::PvNetError::Config(format!(
                "PixelNet scores {} classes and VoxelNet {}: both must agree and be at least 2",
                self.pixel.classes, self.voxel.classes
            )));
        }
        Ok(())
    }

    /// A randomly initialised network.
    pub fn init(&self, device: &Device) -> crate::Result<PvNet> {
        self.validate()?;
        let c = self.classes();
        Ok(PvNet {
            pixel: self.pixel.init(device),
            voxel: self.voxel.init(device),
            fuse16: Fusion::new(self.fusion, 3, c, device),
            fuse8: Fusion::new(self.fusion, 3, c, device),
            fuse4: Fusion::new(self.fusion, 3, c, device),
        })
    }
}

/// The Pixel-Voxel network.
#[derive(Module, Debug)]
pub struct PvNet {
    /// PixelNet.
    pub pixel: PixelNet,
    /// VoxelNet.
    pub voxel: VoxelNet,
    /// The fusion stack at stride 16.
    pub fuse16: Fusion,
    /// The fusion stack at stride 8.
    pub fuse8: Fusion,
    /// The fusion stack at stride 4.
    pub fuse4: Fusion,
}

impl PvNet {
    /// The fusion stack of a stage of [`WIRING`].
    pub fn stack(&self, stage: &FusionStage) -> &Fusion {
        match stage.skip {
            SkipLevel::Pool4 => &self.fuse16,
            SkipLevel::Pool3 => &self.fuse8,
            SkipLevel::Pool2 => &self.fuse4,
        }
    }

    /// Class scores (logits) at the input resolution from `branch`.
    ///
    /// # Shapes
    /// - `input.rgb`: `[batch, 3, h, w]`; clouds as [`PvInput`] says
    /// - output: `[batch, classes, h, w]`
    pub fn forward(&self, input: PvInput, branch: Branch) -> Tensor<4> {
        let [_, _, h, w] = input.rgb.dims();
        let [c4, c8, c16] = input.clouds;
        match branch {
            Branch::Pixel => self.pixel.forward(input.rgb),
            Branch::Voxel => resize(self.voxel.forward(c4.points, c4.valid, c4.grid), [h, w]),
            Branch::Fused => {
                let s = self.pixel.scores(input.rgb);
                let clouds = [c4, c8, c16];
                let mut coarse = s.context.clone();
                for stage in WIRING {
                    let skip = s.skip(stage.skip).clone();
                    let [_, _, hh, ww] = skip.dims();
                    let cloud = &clouds[stage.cloud];
                    let v =
                        self.voxel
                            .forward(cloud.points.clone(), cloud.valid.clone(), cloud.grid);
                    coarse = self.stack(&stage).forward(vec![
                        resize(coarse, [hh, ww]),
                        skip,
                        resize(v, [hh, ww]),
                    ]);
                }
                resize(coarse, [h, w])
            }
        }
    }
}
