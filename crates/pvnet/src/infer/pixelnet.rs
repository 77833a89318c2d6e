//! PixelNet compiled: the trunk, the context stack, the skip stacks.

use std::sync::Arc;

use pvmap_nn::elementwise::add_into;
use pvmap_nn::resize::resize_planes;
use pvmap_nn::{Image, Isa, PaddedConv, Workspace};

use super::conv::conv_from_burn;
use crate::backbone::Backbone;
use crate::pixelnet::{PixelNet, SkipStack};
use crate::{PvNetError, Result};

/// A skip stack: Conv+BN+ReLU and a 1×1 score layer.
#[derive(Debug, Clone)]
pub(super) struct Skip {
    pub(super) conv: PaddedConv,
    pub(super) score: PaddedConv,
}

impl Skip {
    pub(super) fn from_burn(s: &SkipStack) -> Result<Self> {
        Ok(Self {
            conv: conv_from_burn(&s.conv.conv, Some(&s.conv.norm), true)?,
            score: conv_from_burn(&s.score.conv, None, false)?,
        })
    }

    pub(super) fn forward(&self, x: &Image) -> Result<Vec<f32>> {
        Ok(self.score.forward(&self.conv.forward(x)?)?.to_planes())
    }
}

/// PixelNet's four score maps, channel-major, at strides 32, 16, 8 and 4.
#[derive(Debug, Clone)]
pub struct CpuPixelScores {
    /// Classes.
    pub classes: usize,
    /// The fused context score (stride 32), and its rows and columns.
    pub context: (Vec<f32>, [usize; 2]),
    /// The pool4 skip score (stride 16).
    pub pool4: (Vec<f32>, [usize; 2]),
    /// The pool3 skip score (stride 8).
    pub pool3: (Vec<f32>, [usize; 2]),
    /// The pool2 skip score (stride 4).
    pub pool2: (Vec<f32>, [usize; 2]),
}

impl CpuPixelScores {
    /// A skip score and its size, by level.
    pub fn skip(&self, level: crate::net::SkipLevel) -> &(Vec<f32>, [usize; 2]) {
        match level {
            crate::net::SkipLevel::Pool4 => &self.pool4,
            crate::net::SkipLevel::Pool3 => &self.pool3,
            crate::net::SkipLevel::Pool2 => &self.pool2,
        }
    }
}

/// A residual block: its convolutions (ReLU after all but the last) and the shortcut.
#[derive(Debug, Clone)]
pub(super) struct CpuBlock {
    pub(super) convs: Vec<PaddedConv>,
    pub(super) downsample: Option<PaddedConv>,
}

impl CpuBlock {
    pub(super) fn forward(&self, x: &Image) -> Result<Image> {
        let mut y: Option<Image> = None;
        for c in &self.convs {
            y = Some(c.forward(y.as_ref().unwrap_or(x))?);
        }
        let y = y.ok_or_else(|| PvNetError::Config("a residual block without layers".into()))?;
        Ok(match &self.downsample {
            Some(d) => y.add_relu(&d.forward(x)?)?,
            None => y.add_relu(x)?,
        })
    }
}

/// A compiled trunk.
#[derive(Debug, Clone)]
pub(super) enum Trunk {
    /// Five stages of 3×3 convolutions, each ending in a 2×2 max pool.
    Vgg(Vec<Vec<PaddedConv>>),
    /// The 7×7 stride-2 stem, a 3×3 stride-2 max pool, four layers of residual blocks.
    ResNet {
        stem: Box<PaddedConv>,
        layers: Vec<Vec<CpuBlock>>,
    },
}

/// PixelNet compiled for the CPU engine.
#[derive(Debug, Clone)]
pub struct CpuPixelNet {
    pub(super) trunk: Trunk,
    pub(super) context: Vec<PaddedConv>,
    pub(super) context_scores: Vec<PaddedConv>,
    pub(super) skip2: Skip,
    pub(super) skip3: Skip,
    pub(super) skip4: Skip,
    pub(super) classes: usize,
    pub(super) ws: Arc<Workspace>,
}

impl CpuPixelNet {
    /// Compiles a PixelNet (any trunk).
    pub fn compile(net: &PixelNet) -> Result<Self> {
        let trunk = match &net.backbone {
            Backbone::Vgg(vgg) => {
                if vgg.stages.len() != 5 {
                    return Err(PvNetError::Config(format!(
                        "a VGG trunk of {} stages (5 expected)",
                        vgg.stages.len()
                    )));
                }
                Trunk::Vgg(
                    vgg.stages
                        .iter()
                        .map(|s| {
                            s.iter()
                                .map(|c| conv_from_burn(&c.conv, c.norm.as_ref(), true))
                                .collect::<Result<Vec<_>>>()
                        })
                        .collect::<Result<Vec<_>>>()?,
                )
            }
            Backbone::ResNet(r) => {
                if r.layers.len() != 4 {
                    return Err(PvNetError::Config(format!(
                        "a ResNet trunk of {} layers (4 expected)",
                        r.layers.len()
                    )));
                }
                let block = |b: &crate::backbone::Block| -> Result<CpuBlock> {
                    let last = b.convs.len().saturating_sub(1);
                    Ok(CpuBlock {
                        convs: b
                            .convs
                            .iter()
                            .enumerate()
                            .map(|(i, c)| conv_from_burn(&c.conv, Some(&c.norm), i < last))
                            .collect::<Result<Vec<_>>>()?,
                        downsample: b
                            .downsample
                            .as_ref()
                            .map(|d| conv_from_burn(&d.conv, Some(&d.norm), false))
                            .transpose()?,
                    })
                };
                Trunk::ResNet {
                    stem: Box::new(conv_from_burn(&r.stem.conv, Some(&r.stem.norm), true)?),
                    layers: r
                        .layers
                        .iter()
                        .map(|l| l.iter().map(block).collect::<Result<Vec<_>>>())
                        .collect::<Result<Vec<_>>>()?,
                }
            }
        };
        let context = net
            .context
            .iter()
            .map(|l| conv_from_burn(&l.conv, Some(&l.norm), true))
            .collect::<Result<Vec<_>>>()?;
        let context_scores = net
            .context_scores
            .iter()
            .map(|s| conv_from_burn(&s.conv, None, false))
            .collect::<Result<Vec<_>>>()?;
        let classes = context_scores.first().map(|s| s.cout).unwrap_or(0);
        Ok(Self {
            trunk,
            context,
            context_scores,
            skip2: Skip::from_burn(&net.skip2)?,
            skip3: Skip::from_burn(&net.skip3)?,
            skip4: Skip::from_burn(&net.skip4)?,
            classes,
            ws: Workspace::new(Isa::detect()),
        })
    }

    /// Classes scored.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The instruction set the engine's own loops run on ([`Isa::detect`] unless chosen with
    /// [`CpuPixelNet::with_isa`]).
    pub fn isa(&self) -> Isa {
        self.ws.isa
    }

    /// The same network on another instruction set (to compare them, or to pin a choice); an
    /// error where this CPU lacks it.
    pub fn with_isa(mut self, isa: Isa) -> Result<Self> {
        if !isa.is_supported() {
            return Err(PvNetError::Config(format!(
                "the CPU engine's {isa} kernels need CPU features this machine lacks \
                 (supported here: {})",
                Isa::supported()
                    .iter()
                    .map(|k| k.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        self.ws = Workspace::new(isa);
        Ok(self)
    }

    /// Bytes of buffers the engine keeps between forwards for reuse (at most
    /// eight, the largest of its last forward: about that forward's own peak).
    pub fn held_bytes(&self) -> usize {
        self.ws.pool.held_bytes()
    }

    /// Frees the buffers kept for reuse (the next forward allocates afresh).
    pub fn release_buffers(&self) {
        self.ws.pool.clear();
    }

    /// The four score maps ([`PixelNet::scores`]).
    ///
    /// # Shapes
    /// - `rgb`: `3 × h × w` channel-major, `h` and `w` multiples of 32
    pub fn scores(&self, rgb: &[f32], size: [usize; 2]) -> Result<CpuPixelScores> {
        let [h, w] = size;
        if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 || rgb.len() != 3 * h * w {
            return Err(PvNetError::Input(format!(
                "PixelNet takes 3 x h x w colour with h, w positive multiples of 32; got {} \
                 values for {h}x{w}",
                rgb.len()
            )));
        }
        // Padded once for the widest context kernel; the convolutions keep the padding.
        let context_pad = self
            .context
            .iter()
            .map(|c| c.kernel / 2)
            .max()
            .unwrap_or(0)
            .max(1);
        let pools = self.pyramid(rgb, size)?;
        let [pool2, pool3, pool4, pool5] = &pools;
        let pool5 = pool5.repad(context_pad);
        let size_of = |i: &Image| [i.h, i.w];
        let mut y = pool5;
        let mut context: Option<Vec<f32>> = None;
        for (layer, score) in self.context.iter().zip(&self.context_scores) {
            y = layer.forward(&y)?;
            let s = score.forward(&y)?.to_planes();
            match context.as_mut() {
                Some(c) => add_into(c, &s),
                None => context = Some(s),
            }
        }
        let layers = self.context.len().max(1) as f32;
        let mut context = context.unwrap_or_else(|| y.to_planes());
        for v in &mut context {
            *v /= layers;
        }
        Ok(CpuPixelScores {
            classes: self.classes,
            context: (context, size_of(&y)),
            pool4: (self.skip4.forward(pool4)?, size_of(pool4)),
            pool3: (self.skip3.forward(pool3)?, size_of(pool3)),
            pool2: (self.skip2.forward(pool2)?, size_of(pool2)),
        })
    }

    /// The trunk's features after pool2 … pool5, padded by 1.
    pub(super) fn pyramid(&self, rgb: &[f32], [h, w]: [usize; 2]) -> Result<[Image; 4]> {
        let mut pools = Vec::with_capacity(4);
        match &self.trunk {
            Trunk::Vgg(stages) => {
                let mut x = Image::from_planes(&self.ws, rgb, 3, h, w, 1);
                for (i, stage) in stages.iter().enumerate() {
                    for conv in stage {
                        x = conv.forward(&x)?;
                    }
                    x = x.max_pool(1);
                    if i > 0 {
                        pools.push(x.clone());
                    }
                }
            }
            Trunk::ResNet { stem, layers } => {
                let x = Image::from_planes(&self.ws, rgb, 3, h, w, stem.kernel / 2);
                let mut x = stem.forward(&x)?.max_pool3();
                for layer in layers {
                    for block in layer {
                        x = block.forward(&x)?;
                    }
                    pools.push(x.clone());
                }
            }
        }
        pools.try_into().map_err(|p: Vec<Image>| {
            PvNetError::Config(format!(
                "a trunk of {} feature levels (4 expected)",
                p.len()
            ))
        })
    }

    /// PixelNet alone ([`PixelNet::forward`]): `classes × h × w` scores.
    pub fn forward(&self, rgb: &[f32], size: [usize; 2]) -> Result<Vec<f32>> {
        let s = self.scores(rgb, size)?;
        let c = s.classes;
        let mut x = resize_planes(&s.context.0, c, s.context.1, s.pool4.1);
        add_into(&mut x, &s.pool4.0);
        let mut x = resize_planes(&x, c, s.pool4.1, s.pool3.1);
        add_into(&mut x, &s.pool3.0);
        let mut x = resize_planes(&x, c, s.pool3.1, s.pool2.1);
        add_into(&mut x, &s.pool2.0);
        Ok(resize_planes(&x, c, s.pool2.1, size))
    }
}
