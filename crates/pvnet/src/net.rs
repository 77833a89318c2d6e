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

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::fusion::{Fusion, FusionKind};
use crate::layers::resize;
use crate::pixelnet::{PixelNet, PixelNetConfig};
use crate::voxelnet::{VoxelNet, VoxelNetConfig};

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

/// One point sampling for VoxelNet.
#[derive(Debug, Clone)]
pub struct PointGrid {
    /// `[batch, 6, grid[0]·grid[1]]`: x, y, z (metres), R, G, B (centred on 0).
    pub points: Tensor<3>,
    /// `[batch, 1, n]`: 1 where the cell has a point.
    pub valid: Tensor<3>,
    /// Grid rows and columns.
    pub grid: [usize; 2],
}

/// A batch the network consumes.
#[derive(Debug, Clone)]
pub struct PvInput {
    /// `[batch, 3, h, w]` normalised colour.
    pub rgb: Tensor<4>,
    /// Samplings at strides 4, 8 and 16 (16384, 4096, 1024 points at 512×512).
    pub clouds: [PointGrid; 3],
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
    pub resize: crate::data::ResizeKind,
}

/// Strides of the three VoxelNet samplings.
pub const POINT_STRIDES: [usize; 3] = [4, 8, 16];

impl PvNetConfig {
    /// The paper's network on `backbone` at 512×512.
    pub fn paper(backbone: crate::backbone::BackboneKind, classes: usize) -> Self {
        Self {
            pixel: PixelNetConfig::paper(backbone, classes),
            voxel: VoxelNetConfig::paper(classes),
            fusion: FusionKind::SoftmaxWeighted,
            input_size: [512, 512],
            resize: crate::data::ResizeKind::Bilateral,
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
            resize: crate::data::ResizeKind::Bilinear,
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
                let size = |t: &Tensor<4>| {
                    let [_, _, hh, ww] = t.dims();
                    [hh, ww]
                };
                let v16 = self.voxel.forward(c16.points, c16.valid, c16.grid);
                let v8 = self.voxel.forward(c8.points, c8.valid, c8.grid);
                let v4 = self.voxel.forward(c4.points, c4.valid, c4.grid);
                let at16 = size(&s.pool4);
                let f16 =
                    self.fuse16
                        .forward(vec![resize(s.context, at16), s.pool4, resize(v16, at16)]);
                let at8 = size(&s.pool3);
                let f8 = self
                    .fuse8
                    .forward(vec![resize(f16, at8), s.pool3, resize(v8, at8)]);
                let at4 = size(&s.pool2);
                let f4 = self
                    .fuse4
                    .forward(vec![resize(f8, at4), s.pool2, resize(v4, at4)]);
                resize(f4, [h, w])
            }
        }
    }
}
