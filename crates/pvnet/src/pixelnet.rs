//! PixelNet (paper, Sec. III-B): a truncated CNN, the context stack and the skip architecture.
//!
//! - **Context stack**: six chained `k×k` Conv+BN+ReLU layers (paper: 5×5×512) on the pool5
//!   features, each followed by a 1×1 score layer; the six score maps are fused (equal weights:
//!   the paper sums them "to aggregate multi-scale context information") into the context score.
//! - **Skip architecture**: after pool2, pool3 and pool4, Conv+BN+ReLU then a 1×1 score layer.
//! - **PixelNet alone** combines them FCN-style: the context score upsampled ×2 plus the pool4
//!   score, upsampled ×2 plus the pool3 score, upsampled ×2 plus the pool2 score, upsampled ×4 to
//!   the input size. In the Pixel-Voxel network those sums become fusion stacks that also take
//!   VoxelNet's scores (see [`crate::net`]).

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::backbone::{Backbone, BackboneKind};
use crate::layers::{resize, ConvBnRelu, Score};

/// PixelNet's shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelNetConfig {
    /// The trunk.
    pub backbone: BackboneKind,
    /// Classes scored.
    pub classes: usize,
    /// Width of the context stack (paper: 512).
    pub context_channels: usize,
    /// Kernel of the context stack (paper: 5).
    pub context_kernel: usize,
    /// Layers of the context stack (paper: 6).
    pub context_layers: usize,
    /// Width of each skip stack's Conv+BN+ReLU.
    pub skip_channels: usize,
}

impl PixelNetConfig {
    /// The paper's PixelNet on `backbone`: a 6-layer 5×5×512 context stack, skips 256 wide.
    pub fn paper(backbone: BackboneKind, classes: usize) -> Self {
        Self {
            backbone,
            classes,
            context_channels: 512,
            context_kernel: 5,
            context_layers: 6,
            skip_channels: 256,
        }
    }

    /// The CPU model: the small trunk, a 6-layer 3×3×64 context stack, skips 32 wide.
    pub fn small(classes: usize) -> Self {
        Self {
            backbone: BackboneKind::Small,
            classes,
            context_channels: 64,
            context_kernel: 3,
            context_layers: 6,
            skip_channels: 32,
        }
    }

    /// A randomly initialised PixelNet.
    pub fn init(&self, device: &Device) -> PixelNet {
        let [c2, c3, c4, c5] = self.backbone.channels();
        let mut cin = c5;
        let context = (0..self.context_layers.max(1))
            .map(|_| {
                let layer =
                    ConvBnRelu::new(cin, self.context_channels, self.context_kernel, device);
                cin = self.context_channels;
                layer
            })
            .collect();
        let context_scores = (0..self.context_layers.max(1))
            .map(|_| Score::new(self.context_channels, self.classes, device))
            .collect();
        let skip = |c: usize| SkipStack {
            conv: ConvBnRelu::new(c, self.skip_channels, 3, device),
            score: Score::new(self.skip_channels, self.classes, device),
        };
        PixelNet {
            backbone: Backbone::new(self.backbone, device),
            context,
            context_scores,
            skip2: skip(c2),
            skip3: skip(c3),
            skip4: skip(c4),
        }
    }
}

/// Conv+BN+ReLU then a score layer on one pooled feature map.
#[derive(Module, Debug)]
pub struct SkipStack {
    pub(crate) conv: ConvBnRelu,
    pub(crate) score: Score,
}

impl SkipStack {
    /// # Shapes
    /// - `x`: `[batch, channels, h, w]` → `[batch, classes, h, w]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.score.forward(self.conv.forward(x))
    }
}

/// PixelNet's score maps before they are combined.
#[derive(Debug, Clone)]
pub struct PixelScores {
    /// The fused context score at stride 32.
    pub context: Tensor<4>,
    /// The pool4 skip score at stride 16.
    pub pool4: Tensor<4>,
    /// The pool3 skip score at stride 8.
    pub pool3: Tensor<4>,
    /// The pool2 skip score at stride 4.
    pub pool2: Tensor<4>,
}

impl PixelScores {
    /// A skip score by level.
    pub fn skip(&self, level: crate::net::SkipLevel) -> &Tensor<4> {
        match level {
            crate::net::SkipLevel::Pool4 => &self.pool4,
            crate::net::SkipLevel::Pool3 => &self.pool3,
            crate::net::SkipLevel::Pool2 => &self.pool2,
        }
    }
}

/// The PixelNet module.
#[derive(Module, Debug)]
pub struct PixelNet {
    pub(crate) backbone: Backbone,
    pub(crate) context: Vec<ConvBnRelu>,
    pub(crate) context_scores: Vec<Score>,
    pub(crate) skip2: SkipStack,
    pub(crate) skip3: SkipStack,
    pub(crate) skip4: SkipStack,
}

impl PixelNet {
    /// The four score maps.
    ///
    /// # Shapes
    /// - `rgb`: `[batch, 3, h, w]`, `h` and `w` multiples of 32
    /// - output: `[batch, classes, h/s, w/s]` for s = 32, 16, 8, 4
    pub fn scores(&self, rgb: Tensor<4>) -> PixelScores {
        let features = self.backbone.forward(rgb);
        let mut y = features.pool5;
        let mut context: Option<Tensor<4>> = None;
        for (layer, score) in self.context.iter().zip(&self.context_scores) {
            y = layer.forward(y);
            let s = score.forward(y.clone());
            context = Some(match context {
                Some(c) => c + s,
                None => s,
            });
        }
        let layers = self.context.len().max(1) as f32;
        PixelScores {
            context: context.unwrap_or(y) / layers,
            pool4: self.skip4.forward(features.pool4),
            pool3: self.skip3.forward(features.pool3),
            pool2: self.skip2.forward(features.pool2),
        }
    }

    /// PixelNet alone: scores at the input resolution (FCN-style sums up the skips).
    ///
    /// # Shapes
    /// - `rgb`: `[batch, 3, h, w]`, `h` and `w` multiples of 32 → `[batch, classes, h, w]`
    pub fn forward(&self, rgb: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = rgb.dims();
        let s = self.scores(rgb);
        let up = |x: Tensor<4>, like: &Tensor<4>| {
            let [_, _, hh, ww] = like.dims();
            resize(x, [hh, ww])
        };
        let x = up(s.context, &s.pool4) + s.pool4.clone();
        let x = up(x, &s.pool3) + s.pool3.clone();
        let x = up(x, &s.pool2) + s.pool2;
        resize(x, [h, w])
    }
}
