//! A network as a list of steps over numbered slots, laid out once per input size and run by
//! one executor: what the ONNX planner (`pvmap-onnx`) and the Pixel-Voxel network's compiled
//! PixelNet (`pvmap-pvnet`) both produce.
//!
//! **Slots.** Slot 0 holds the input; each step reads its input slots and writes its own
//! output slot. After step `i` the slots whose last reader it was go back to the pools
//! ([`Plan::frees`]), so a forward holds only the images still to be read. A slot holds a
//! [`Value`]: plain channel-last pixels (`h × w × c`), or a padded image ([`Image`]) where a
//! padded convolution or pool wrote it. A step that reads the other layout gets it converted,
//! once, in the slot: a padded image read by a flat operator is copied out, pixels (or a
//! narrower padding) read by a padded convolution are padded. Chains of padded convolutions
//! (VGG's, ResNet's) therefore never leave the padded layout, and an ONNX model's Winograd
//! convolution pays one copy in and one out.
//!
//! **Activations.** Each step's activation runs inside it. On a padded output it runs over the
//! whole buffer where it maps 0 to 0 (the borders stay zero); otherwise the output is copied
//! out to pixels first.
//!
//! ```
//! use pvmap_nn::plan::{Op, Plan, Step, Value};
//! use pvmap_nn::{Activation, BufferPool, Workspace};
//! // One step: y = relu(x − 1) on a 1×2 image of one channel.
//! let step = Step {
//!     op: Op::BinaryConstant {
//!         op: pvmap_nn::elementwise::Binary::Sub,
//!         constant: vec![1.0],
//!         b_first: false,
//!     },
//!     activation: Activation::Relu,
//!     inputs: vec![0],
//!     output: 1,
//!     input_shapes: vec![[1, 2, 1]],
//!     output_shape: [1, 2, 1],
//!     node: "sub".into(),
//! };
//! let plan = Plan::new([1, 2, 1], vec![step], 2, &[1])?;
//! let pool = BufferPool::new(4);
//! let ws = Workspace::new(pvmap_core::cpu::isa());
//! let out = plan.run(Value::Pixels(vec![0.5, 3.0]), &pool, &ws, None)?;
//! let [y] = <[Value; 1]>::try_from(out).map_err(|_| "one output")?;
//! assert_eq!(y.into_pixels(&pool), vec![0.0, 2.0]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::sync::Arc;
use std::time::Instant;

use crate::conv::dense::{self, DenseWeights};
use crate::conv::depthwise::{self, DepthwiseWeights};
use crate::conv::transposed::{self, TransposedWeights};
use crate::elementwise::{self, Binary};
use crate::pooling::{self, PoolKind};
use crate::workspace::{BufferPool, Sizes};
use crate::{resize, Activation, Image, NnError, PaddedConv, Window, Workspace};

mod executor;
use executor::Executor;

/// One operator on images.
#[derive(Debug)]
pub enum Op {
    /// A dense convolution of unpadded pixels (`im2col` blocks, or int8 arithmetic where the
    /// weights carry codes).
    Dense {
        /// Where it reads.
        window: Window,
        /// Its weights.
        weights: DenseWeights,
    },
    /// A depthwise convolution of unpadded pixels.
    Depthwise {
        /// Where it reads.
        window: Window,
        /// Its taps.
        weights: DepthwiseWeights,
    },
    /// A `k×k` "same" convolution (stride 1 or 2) of a padded image, into a padded image:
    /// Winograd's transforms where the size allows ([`PaddedConv`]), for an `[h, w]` input.
    Padded {
        /// The layer (batch norm folded in, its own ReLU if any); shared, so that a network
        /// planned for several sizes holds its weights once.
        conv: Arc<PaddedConv>,
        /// The input's `[h, w]`.
        size: [usize; 2],
    },
    /// A transposed convolution of unpadded pixels.
    Transposed {
        /// Its weights.
        weights: TransposedWeights,
    },
    /// Softmax over each pixel's channels ([`pvmap_semantics::softmax`]); non-finite scores
    /// are an error.
    Softmax,
    /// `image ∘ constant` (`b_first`: `constant ∘ image`); the constant is as large as the
    /// image, one per channel, or one value.
    BinaryConstant {
        /// The operator.
        op: Binary,
        /// The constant.
        constant: Vec<f32>,
        /// Whether the constant is the left operand.
        b_first: bool,
    },
    /// `a ∘ b` of two images; `b` as large as `a` or one value per channel.
    BinaryImages {
        /// The operator.
        op: Binary,
        /// Whether the second input is the left operand.
        b_first: bool,
    },
    /// The step's activation alone.
    Activation,
    /// The mean of each channel over the image (a `1 × 1 × c` output).
    GlobalAverage,
    /// A max or average pool of unpadded pixels.
    Pool {
        /// Where it reads.
        window: Window,
        /// Max or average.
        kind: PoolKind,
    },
    /// A separable resize by per-axis taps `(low, high, weight of high)`.
    Resize {
        /// Row taps.
        ys: Vec<(usize, usize, f32)>,
        /// Column taps.
        xs: Vec<(usize, usize, f32)>,
    },
    /// The inputs' channels side by side.
    Concat,
    /// A 2×2 max pool with stride 2 of a padded image (even `h` and `w`), into an image
    /// padded by `pad`.
    MaxPool2 {
        /// The output's padding.
        pad: usize,
    },
    /// A 3×3 max pool with stride 2 and padding 1 of a padded image whose values are ≥ 0 (as
    /// after a ReLU), into an image padded by 1.
    MaxPool3,
    /// `relu(a + b)` of two padded images of one shape (a residual block's end).
    AddRelu,
}

impl Op {
    /// Values its weights hold.
    pub fn weight_values(&self) -> usize {
        match self {
            Self::Dense { weights, .. } => {
                weights.matrix.len()
                    + weights.bias.len()
                    + weights.quantised.as_ref().map_or(0, |q| q.values())
            }
            Self::Depthwise { weights, .. } => weights.taps.len() + weights.bias.len(),
            Self::Padded { conv, size } => conv.weight_values(size[0], size[1]),
            Self::Transposed { weights } => weights.matrix.len() + weights.bias.len(),
            Self::BinaryConstant { constant, .. } => constant.len(),
            _ => 0,
        }
    }

    /// Scratch values one thread holds while it runs (a convolution block's `im2col` rows;
    /// a padded convolution's padded images and Winograd tiles).
    pub fn scratch_values(&self) -> usize {
        match self {
            Self::Dense { window, weights } => {
                let depth = window.kernel[0] * window.kernel[1] * weights.cin;
                dense::BLOCK_PIXELS.saturating_mul(depth)
            }
            // The padded input and output, and the Winograd tiles of both (at most (m + k −
            // 1)² / m² = 2.25 times an image for F(4×4, 3×3), 4 for F(2×2, 3×3)); counted once
            // a thread, which over-counts.
            Self::Padded { conv, size } => {
                let p = conv.kernel / 2;
                let padded = (size[0] + 2 * p + 1).saturating_mul(size[1] + 2 * p);
                let channels = conv.cin + conv.cout;
                padded
                    .saturating_mul(channels)
                    .saturating_mul(5)
                    .div_ceil(rayon::current_num_threads().max(1))
            }
            _ => 0,
        }
    }

    /// The operator kind, as profiles name it (`conv 1x1`, `depthwise`, `resize`, …).
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Dense { window, .. } if window.kernel == [1, 1] => "conv 1x1",
            Self::Dense { .. } => "conv",
            Self::Depthwise { .. } => "depthwise",
            Self::Padded { conv, size } if conv.runs_winograd(size[0], size[1]) => "conv winograd",
            Self::Padded { conv, .. } if conv.kernel == 1 => "conv 1x1",
            Self::Padded { .. } => "conv",
            Self::Transposed { .. } => "conv transpose",
            Self::Softmax => "softmax",
            Self::BinaryConstant { .. } | Self::BinaryImages { .. } => "elementwise",
            Self::Activation => "activation",
            Self::GlobalAverage => "global pool",
            Self::Pool { .. } | Self::MaxPool2 { .. } | Self::MaxPool3 => "pool",
            Self::Resize { .. } => "resize",
            Self::Concat => "concat",
            Self::AddRelu => "residual",
        }
    }

    /// Whether the operator reads and writes padded images.
    fn is_padded(&self) -> bool {
        matches!(
            self,
            Self::Padded { .. } | Self::MaxPool2 { .. } | Self::MaxPool3 | Self::AddRelu
        )
    }
}

/// One step: an operator, its activation, and the slots it reads and writes.
#[derive(Debug)]
pub struct Step {
    /// The operator.
    pub op: Op,
    /// The activation run inside it.
    pub activation: Activation,
    /// The slots it reads, in the operator's order.
    pub inputs: Vec<usize>,
    /// The slot it writes.
    pub output: usize,
    /// Input shapes `[h, w, c]`.
    pub input_shapes: Vec<[usize; 3]>,
    /// The output's `[h, w, c]`.
    pub output_shape: [usize; 3],
    /// The node (or layer) it runs, for errors and profiles.
    pub node: String,
}

/// One step of a profiled forward ([`Plan::run`] with times).
#[derive(Debug, Clone, PartialEq)]
pub struct StepTime {
    /// The node (or the first of the nodes folded into the step).
    pub node: String,
    /// The operator kind (`conv 1x1`, `depthwise`, `resize`, …).
    pub kind: &'static str,
    /// The output's `[h, w, c]`.
    pub output_shape: [usize; 3],
    /// Milliseconds.
    pub ms: f64,
}

/// Where a forward holds the most memory ([`Plan::peak_memory`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Peak {
    /// Bytes held at the peak.
    pub bytes: u64,
    /// The step whose output is allocated at the peak (`None`: the input alone).
    pub step: Option<usize>,
}

/// What a slot holds.
#[derive(Debug)]
pub enum Value {
    /// Unpadded channel-last `h × w × c` values.
    Pixels(Vec<f32>),
    /// A padded channel-last image.
    Padded(Image),
}

impl Value {
    /// The channel-last `h × w × c` values (a padded image copied out into a buffer from
    /// `pool`; its own buffer goes back to its workspace).
    pub fn into_pixels(self, pool: &BufferPool) -> Vec<f32> {
        match self {
            Self::Pixels(v) => v,
            Self::Padded(image) => image.to_pixels(pool.take(image.h * image.w * image.c)),
        }
    }

    /// Channel-major `c × h × w` values of an `[h, w, c]` value (burn's layout).
    pub fn to_planes(&self, [h, w, c]: [usize; 3]) -> Vec<f32> {
        match self {
            Self::Padded(image) => image.to_planes(),
            Self::Pixels(v) => {
                let pixels = h * w;
                let mut out = vec![0.0; c * pixels];
                for (p, pixel) in v.chunks_exact(c.max(1)).enumerate().take(pixels) {
                    for (k, &x) in pixel.iter().enumerate() {
                        out[k * pixels + p] = x;
                    }
                }
                out
            }
        }
    }

    fn values(&self) -> usize {
        match self {
            Self::Pixels(v) => v.len(),
            Self::Padded(image) => image.h * image.w * image.c,
        }
    }
}

/// The steps for one input size, with each slot's last reader (module doc).
#[derive(Debug)]
pub struct Plan {
    /// The input's `[h, w, c]` (slot 0).
    pub input_shape: [usize; 3],
    /// The steps, in order.
    pub steps: Vec<Step>,
    /// Slots, the input's included.
    pub slots: usize,
    /// Slots to free after step `i`.
    pub frees: Vec<Vec<usize>>,
    /// The output slots and their `[h, w, c]`, in order.
    pub outputs: Vec<(usize, [usize; 3])>,
}

/// A step's failure as [`NnError::Step`].
fn at(step: &Step, error: impl std::fmt::Display) -> NnError {
    NnError::Step {
        node: step.node.clone(),
        message: error.to_string(),
    }
}

impl Plan {
    /// A plan of `steps` over `slots` slots, whose results are the slots `outputs` (each
    /// written by a step, or the input): each slot's last reader is worked out here, and the
    /// wiring checked (every slot read is the input or written by an earlier step).
    pub fn new(
        input_shape: [usize; 3],
        steps: Vec<Step>,
        slots: usize,
        outputs: &[usize],
    ) -> Result<Self, NnError> {
        let mut shape_of: Vec<Option<[usize; 3]>> = vec![None; slots.max(1)];
        shape_of[0] = Some(input_shape);
        let mut last_use = vec![None; slots.max(1)];
        for (i, s) in steps.iter().enumerate() {
            if s.inputs.len() != s.input_shapes.len() {
                return Err(at(
                    s,
                    "inputs and input shapes of other lengths (plan defect)",
                ));
            }
            for (&slot, shape) in s.inputs.iter().zip(&s.input_shapes) {
                match shape_of.get(slot) {
                    Some(Some(known)) if known == shape => last_use[slot] = Some(i),
                    Some(Some(known)) => {
                        return Err(at(
                            s,
                            format!("reads slot {slot} as {shape:?} but it holds {known:?}"),
                        ))
                    }
                    _ => return Err(at(s, format!("reads slot {slot} before it is written"))),
                }
            }
            match shape_of.get_mut(s.output) {
                Some(out) if s.output != 0 => *out = Some(s.output_shape),
                _ => return Err(at(s, format!("writes slot {} of {slots}", s.output))),
            }
        }
        let mut frees = vec![Vec::new(); steps.len()];
        let mut output_shapes = Vec::with_capacity(outputs.len());
        for &o in outputs {
            let shape = shape_of
                .get(o)
                .copied()
                .flatten()
                .ok_or_else(|| NnError::Shape(format!("output slot {o} is never written")))?;
            output_shapes.push((o, shape));
        }
        for (slot, last) in last_use.iter().enumerate() {
            if let Some(i) = last {
                if !outputs.contains(&slot) {
                    frees[*i].push(slot);
                }
            }
        }
        Ok(Self {
            input_shape,
            steps,
            slots,
            frees,
            outputs: output_shapes,
        })
    }

    /// Replays the allocations of two forwards in a row on a pool of `keep` buffers (the
    /// pool's own rule on sizes alone, [`BufferPool::take_sizes`]; the outputs handed back
    /// between the forwards), so the figure is the steady state's: buffers held by steps and
    /// by the pool, the busiest step's scratch, and the weights. Padded images are counted as
    /// their step's scratch.
    pub fn peak_memory(&self, keep: usize) -> Peak {
        let bytes = |n: usize| (n as u64).saturating_mul(4);
        let threads = rayon::current_num_threads() as u64;
        let weights: u64 = self.steps.iter().map(|s| bytes(s.op.weight_values())).sum();
        let pool = BufferPool::<Sizes>::new(keep);
        let [h, w, c] = self.input_shape;
        let input_values = h.saturating_mul(w).saturating_mul(c);
        let mut peak = Peak::default();
        for _ in 0..2 {
            let mut held_by = vec![Sizes::default(); self.slots];
            held_by[0] = pool.take_sizes(input_values);
            for (i, step) in self.steps.iter().enumerate() {
                let [h, w, c] = step.output_shape;
                let out = pool.take_sizes(h.saturating_mul(w).saturating_mul(c));
                let scratch = bytes(step.op.scratch_values()).saturating_mul(threads);
                let held = held_by
                    .iter()
                    .fold(pool.held_values(), |sum, b| sum.saturating_add(b.capacity));
                let now = bytes(held)
                    .saturating_add(bytes(out.capacity))
                    .saturating_add(scratch)
                    .saturating_add(weights);
                if now > peak.bytes {
                    peak = Peak {
                        bytes: now,
                        step: Some(i),
                    };
                }
                pool.give(std::mem::replace(&mut held_by[step.output], out));
                for &s in &self.frees[i] {
                    pool.give(std::mem::take(&mut held_by[s]));
                }
            }
            // The caller hands the outputs back before the next forward.
            for sizes in held_by {
                pool.give(sizes);
            }
        }
        peak
    }

    /// Runs the plan on `input` (the `[h, w, c]` of [`Plan::input_shape`]): pixel buffers
    /// come from and go back to `pool`, padded images to `ws`'s. With `times`, each step's
    /// time is pushed in order. Returns the outputs in order.
    pub fn run(
        &self,
        input: Value,
        pool: &BufferPool,
        ws: &Arc<Workspace>,
        mut times: Option<&mut Vec<StepTime>>,
    ) -> Result<Vec<Value>, NnError> {
        let [h, w, c] = self.input_shape;
        let shape_ok = match &input {
            Value::Pixels(v) => v.len() == h * w * c,
            Value::Padded(image) => [image.h, image.w, image.c] == self.input_shape,
        };
        if !shape_ok {
            return Err(NnError::Shape(format!(
                "the plan takes a {h}x{w} image of {c} channels ({} values); got {} values",
                h * w * c,
                input.values()
            )));
        }
        let mut slots: Vec<Option<Value>> = (0..self.slots).map(|_| None).collect();
        slots[0] = Some(input);
        for (i, step) in self.steps.iter().enumerate() {
            let started = Instant::now();
            let out = Executor {
                step,
                frees: &self.frees[i],
                pool,
                ws,
            }
            .run(&mut slots)?;
            if let Some(t) = times.as_deref_mut() {
                t.push(StepTime {
                    node: step.node.clone(),
                    kind: step.op.kind(),
                    output_shape: step.output_shape,
                    ms: started.elapsed().as_secs_f64() * 1e3,
                });
            }
            slots[step.output] = Some(out);
            for &s in &self.frees[i] {
                if let Some(Value::Pixels(b)) = slots[s].take() {
                    pool.give(b);
                }
            }
        }
        let mut out = Vec::with_capacity(self.outputs.len());
        for (k, &(slot, _)) in self.outputs.iter().enumerate() {
            // An output read twice (listed twice, or the input itself) is copied.
            let again = self.outputs[k + 1..].iter().any(|o| o.0 == slot);
            let value = if again {
                slots[slot].as_ref().map(|v| copy(v, pool))
            } else {
                slots[slot].take()
            };
            out.push(value.ok_or_else(|| {
                NnError::Shape(format!(
                    "output slot {slot} was never computed (plan defect)"
                ))
            })?);
        }
        Ok(out)
    }
}

fn copy(v: &Value, pool: &BufferPool) -> Value {
    match v {
        Value::Pixels(p) => {
            let mut c = pool.take(p.len());
            c.copy_from_slice(p);
            Value::Pixels(c)
        }
        Value::Padded(image) => Value::Padded(image.clone()),
    }
}

#[cfg(test)]
mod tests;
