//! PixelNet compiled: its layers read from burn once, and for each input size a plan on the
//! engine's one executor ([`pvmap_nn::plan`]) of the trunk, the context stack and the skip
//! stacks, which keeps the padded layout from the first convolution to the score layers.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use pvmap_nn::elementwise::{add_into, Binary};
use pvmap_nn::plan::{Op, Plan, Step, StepTime, Value};
use pvmap_nn::resize::resize_planes;
use pvmap_nn::{Activation, Image, Isa, PaddedConv, Workspace};

use super::conv::conv_from_burn;
use crate::backbone::Backbone;
use crate::pixelnet::{PixelNet, SkipStack};
use crate::{PvNetError, Result};

/// A skip stack: Conv+BN+ReLU and a 1×1 score layer.
#[derive(Debug, Clone)]
pub(super) struct Skip {
    pub(super) conv: Arc<PaddedConv>,
    pub(super) score: Arc<PaddedConv>,
}

impl Skip {
    pub(super) fn from_burn(s: &SkipStack) -> Result<Self> {
        Ok(Self {
            conv: Arc::new(conv_from_burn(&s.conv.conv, Some(&s.conv.norm), true)?),
            score: Arc::new(conv_from_burn(&s.score.conv, None, false)?),
        })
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
    pub(super) convs: Vec<Arc<PaddedConv>>,
    pub(super) downsample: Option<Arc<PaddedConv>>,
}

/// A compiled trunk.
#[derive(Debug, Clone)]
pub(super) enum Trunk {
    /// Five stages of 3×3 convolutions, each ending in a 2×2 max pool.
    Vgg(Vec<Vec<Arc<PaddedConv>>>),
    /// The 7×7 stride-2 stem, a 3×3 stride-2 max pool, four layers of residual blocks.
    ResNet {
        stem: Arc<PaddedConv>,
        layers: Vec<Vec<CpuBlock>>,
    },
}

/// PixelNet compiled for the CPU engine.
#[derive(Debug, Clone)]
pub struct CpuPixelNet {
    pub(super) trunk: Trunk,
    pub(super) context: Vec<Arc<PaddedConv>>,
    pub(super) context_scores: Vec<Arc<PaddedConv>>,
    pub(super) skip2: Skip,
    pub(super) skip3: Skip,
    pub(super) skip4: Skip,
    pub(super) classes: usize,
    pub(super) ws: Arc<Workspace>,
    /// The plan of each input size run so far.
    plans: Arc<Mutex<HashMap<[usize; 2], Arc<Plan>>>>,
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
                                .map(|c| {
                                    conv_from_burn(&c.conv, c.norm.as_ref(), true).map(Arc::new)
                                })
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
                            .map(|(i, c)| {
                                conv_from_burn(&c.conv, Some(&c.norm), i < last).map(Arc::new)
                            })
                            .collect::<Result<Vec<_>>>()?,
                        downsample: b
                            .downsample
                            .as_ref()
                            .map(|d| conv_from_burn(&d.conv, Some(&d.norm), false).map(Arc::new))
                            .transpose()?,
                    })
                };
                Trunk::ResNet {
                    stem: Arc::new(conv_from_burn(&r.stem.conv, Some(&r.stem.norm), true)?),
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
            .map(|l| conv_from_burn(&l.conv, Some(&l.norm), true).map(Arc::new))
            .collect::<Result<Vec<_>>>()?;
        let context_scores = net
            .context_scores
            .iter()
            .map(|s| conv_from_burn(&s.conv, None, false).map(Arc::new))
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
            plans: Arc::default(),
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
        self.scores_timed(rgb, size, None)
    }

    /// [`CpuPixelNet::scores`] with the time of each step of the plan, in order.
    pub fn scores_profiled(
        &self,
        rgb: &[f32],
        size: [usize; 2],
    ) -> Result<(CpuPixelScores, Vec<StepTime>)> {
        let mut times = Vec::new();
        let scores = self.scores_timed(rgb, size, Some(&mut times))?;
        Ok((scores, times))
    }

    fn scores_timed(
        &self,
        rgb: &[f32],
        size: [usize; 2],
        times: Option<&mut Vec<StepTime>>,
    ) -> Result<CpuPixelScores> {
        let [h, w] = size;
        if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 || rgb.len() != 3 * h * w {
            return Err(PvNetError::Input(format!(
                "PixelNet takes 3 x h x w colour with h, w positive multiples of 32; got {} \
                 values for {h}x{w}",
                rgb.len()
            )));
        }
        let plan = self.plan(size)?;
        let input = Image::from_planes(&self.ws, rgb, 3, h, w, self.input_pad());
        let outputs = plan.run(Value::Padded(input), &self.ws.pool, &self.ws, times)?;
        let mut maps = outputs
            .iter()
            .zip(&plan.outputs)
            .map(|(v, &(_, shape))| (v.to_planes(shape), [shape[0], shape[1]]));
        let mut next = || {
            maps.next()
                .ok_or_else(|| PvNetError::Config("a plan of fewer than four outputs".into()))
        };
        Ok(CpuPixelScores {
            classes: self.classes,
            context: next()?,
            pool4: next()?,
            pool3: next()?,
            pool2: next()?,
        })
    }

    /// The padding of the input image: the first convolution's.
    fn input_pad(&self) -> usize {
        match &self.trunk {
            Trunk::Vgg(stages) => stages.iter().flatten().next().map_or(1, |c| c.kernel / 2),
            Trunk::ResNet { stem, .. } => stem.kernel / 2,
        }
    }

    /// The plan for `size` (laid out on first use, then kept).
    fn plan(&self, size: [usize; 2]) -> Result<Arc<Plan>> {
        if let Some(p) = self.plans.lock().ok().and_then(|p| p.get(&size).cloned()) {
            return Ok(p);
        }
        let plan = Arc::new(self.lay_out(size)?);
        if let Ok(mut plans) = self.plans.lock() {
            plans.insert(size, Arc::clone(&plan));
        }
        Ok(plan)
    }

    /// The steps for an input of `[h, w]`: the trunk to pool2 … pool5, the context stack on
    /// pool5 (its score maps averaged), a skip stack on each of pool4, pool3 and pool2. The
    /// outputs, in order: the context score, the pool4, pool3 and pool2 skip scores.
    fn lay_out(&self, [h, w]: [usize; 2]) -> Result<Plan> {
        let mut b = Builder::default();
        let mut x: Slot = (0, [h, w, 3]);
        let mut pools = Vec::with_capacity(4);
        match &self.trunk {
            Trunk::Vgg(stages) => {
                for (i, stage) in stages.iter().enumerate() {
                    for (j, conv) in stage.iter().enumerate() {
                        x = b.conv(conv, x, format!("trunk.stage{}.conv{}", i + 1, j + 1));
                    }
                    let [sh, sw, c] = x.1;
                    x = b.push(
                        Op::MaxPool2 { pad: 1 },
                        &[x],
                        [sh / 2, sw / 2, c],
                        format!("trunk.pool{}", i + 1),
                    );
                    if i > 0 {
                        pools.push(x);
                    }
                }
            }
            Trunk::ResNet { stem, layers } => {
                x = b.conv(stem, x, "trunk.stem".into());
                let [sh, sw, c] = x.1;
                x = b.push(
                    Op::MaxPool3,
                    &[x],
                    [sh / 2, sw / 2, c],
                    "trunk.stem.pool".into(),
                );
                for (i, layer) in layers.iter().enumerate() {
                    for (j, block) in layer.iter().enumerate() {
                        let name = format!("trunk.layer{}.block{}", i + 1, j + 1);
                        let input = x;
                        let mut y = input;
                        for (k, conv) in block.convs.iter().enumerate() {
                            y = b.conv(conv, y, format!("{name}.conv{}", k + 1));
                        }
                        let shortcut = match &block.downsample {
                            Some(d) => b.conv(d, input, format!("{name}.downsample")),
                            None => input,
                        };
                        x = b.push(Op::AddRelu, &[y, shortcut], y.1, format!("{name}.sum"));
                    }
                    pools.push(x);
                }
            }
        }
        let [pool2, pool3, pool4, pool5]: [Slot; 4] =
            pools.try_into().map_err(|p: Vec<Slot>| {
                PvNetError::Config(format!(
                    "a trunk of {} feature levels (4 expected)",
                    p.len()
                ))
            })?;
        let mut y = pool5;
        let mut context: Option<Slot> = None;
        for (i, (layer, score)) in self.context.iter().zip(&self.context_scores).enumerate() {
            y = b.conv(layer, y, format!("context.{i}"));
            let s = b.conv(score, y, format!("context.{i}.score"));
            context = Some(match context {
                Some(sum) => b.push(
                    Op::BinaryImages {
                        op: Binary::Add,
                        b_first: false,
                    },
                    &[sum, s],
                    sum.1,
                    format!("context.{i}.sum"),
                ),
                None => s,
            });
        }
        let layers = self.context.len().max(1) as f32;
        let context = match context {
            Some(sum) => b.push(
                Op::BinaryConstant {
                    op: Binary::Div,
                    constant: vec![layers],
                    b_first: false,
                },
                &[sum],
                sum.1,
                "context.mean".into(),
            ),
            None => y,
        };
        let mut skip = |stack: &Skip, at: Slot, name: &str| {
            let y = b.conv(&stack.conv, at, format!("{name}.conv"));
            b.conv(&stack.score, y, format!("{name}.score"))
        };
        let s4 = skip(&self.skip4, pool4, "skip4");
        let s3 = skip(&self.skip3, pool3, "skip3");
        let s2 = skip(&self.skip2, pool2, "skip2");
        let outputs = [context.0, s4.0, s3.0, s2.0];
        Ok(Plan::new([h, w, 3], b.steps, b.slots, &outputs)?)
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

/// A slot of a plan being laid out and its `[h, w, c]`.
type Slot = (usize, [usize; 3]);

/// Steps appended one by one, each writing a new slot (slot 0 is the input).
struct Builder {
    steps: Vec<Step>,
    slots: usize,
}

impl Default for Builder {
    fn default() -> Self {
        Self {
            steps: Vec::new(),
            slots: 1,
        }
    }
}

impl Builder {
    fn push(&mut self, op: Op, inputs: &[Slot], output_shape: [usize; 3], node: String) -> Slot {
        let output = self.slots;
        self.slots += 1;
        self.steps.push(Step {
            op,
            activation: Activation::Identity,
            inputs: inputs.iter().map(|s| s.0).collect(),
            output,
            input_shapes: inputs.iter().map(|s| s.1).collect(),
            output_shape,
            node,
        });
        (output, output_shape)
    }

    /// A padded convolution of `x` (its ReLU, if any, inside the layer).
    fn conv(&mut self, conv: &Arc<PaddedConv>, x: Slot, node: String) -> Slot {
        let [h, w, _] = x.1;
        let [oh, ow] = if conv.stride == 2 {
            [h / 2, w / 2]
        } else {
            [h, w]
        };
        self.push(
            Op::Padded {
                conv: Arc::clone(conv),
                size: [h, w],
            },
            &[x],
            [oh, ow, conv.cout],
            node,
        )
    }
}
