//! An ONNX graph compiled for pvmap's engine: read once, planned once per input size.
//!
//! **Planning.** For an input of `h × w` every value's shape is worked out node by node.
//! Everything computable from constants alone is computed then and kept as a constant: the
//! weights behind `DequantizeLinear`, and the shape arithmetic exporters write around resizes
//! (`Shape`, `Slice`, `Gather`, `Concat`, `Unsqueeze`, `Cast`, …: PyTorch's
//! `F.interpolate(size=x.shape[-2:])`). What is left runs on images: each becomes a step with its
//! weights laid out for its kernel. A batch norm after a convolution is folded into it; an
//! activation after a convolution, an addition or a multiplication that is its only reader
//! runs inside it.
//!
//! **Layout.** Images are one batch, channel-last (`h × w × c`), although ONNX's are NCHW: the
//! engine converts axes where an operator names one (`Concat`'s `axis = 1` is the channel axis).
//! Values of other ranks are refused, naming the node, unless they are constants.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use prost::Message;

use crate::error::{OnnxError, Result};
use crate::kernels::{
    self, Activation, Binary, Coordinates, DenseWeights, DepthwiseWeights, Interpolation,
    NearestMode, PoolKind, TransposedWeights, Window,
};
use crate::proto::{AttributeProto, ModelProto, NodeProto};
use crate::tensor::{self, Constant, Values};

/// The operators the engine runs on images (others only on constants at planning).
pub const SUPPORTED_OPERATORS: &str =
    "Conv (dense or depthwise, any stride, dilation and padding), \
BatchNormalization, Relu, Clip, LeakyRelu, Sigmoid, HardSigmoid, HardSwish, Add, Sub, Mul, Div, \
ConvTranspose (no groups, explicit pads), Softmax over channels, \
GlobalAveragePool, AveragePool, MaxPool, Resize and Upsample (linear, nearest), Concat, Identity, \
Dropout, Transpose of an NHWC input or to an NHWC output; on constants also Shape, Slice, Gather, Unsqueeze, Squeeze, Cast, Constant, \
DequantizeLinear, Floor, Ceil";

/// A value during planning: a constant, or an image of known size.
#[derive(Debug, Clone)]
enum Planned {
    Constant(Constant),
    /// An image `[h, w, c]` in slot `slot`.
    Image {
        slot: usize,
        shape: [usize; 3],
    },
}

/// One operator on images.
#[derive(Debug)]
enum Op {
    Dense {
        window: Window,
        weights: DenseWeights,
    },
    Depthwise {
        window: Window,
        weights: DepthwiseWeights,
    },
    Transposed {
        weights: TransposedWeights,
    },
    /// Softmax over each pixel's channels.
    Softmax,
    /// `image ∘ constant` (`b_first`: `constant ∘ image`); the constant is as large as the
    /// image, one per channel, or one value.
    BinaryConstant {
        op: Binary,
        constant: Vec<f32>,
        b_first: bool,
    },
    /// `a ∘ b` of two images; `b` as large as `a` or one value per channel.
    BinaryImages {
        op: Binary,
        b_first: bool,
    },
    Activation,
    GlobalAverage,
    Pool {
        window: Window,
        kind: PoolKind,
    },
    Resize {
        ys: Vec<(usize, usize, f32)>,
        xs: Vec<(usize, usize, f32)>,
    },
    Concat,
}

impl Op {
    fn kind(&self) -> &'static str {
        match self {
            Self::Dense { window, .. } if window.kernel == [1, 1] => "conv 1x1",
            Self::Dense { .. } => "conv",
            Self::Depthwise { .. } => "depthwise",
            Self::Transposed { .. } => "conv transpose",
            Self::Softmax => "softmax",
            Self::BinaryConstant { .. } | Self::BinaryImages { .. } => "elementwise",
            Self::Activation => "activation",
            Self::GlobalAverage => "global pool",
            Self::Pool { .. } => "pool",
            Self::Resize { .. } => "resize",
            Self::Concat => "concat",
        }
    }
}

#[derive(Debug)]
struct Step {
    op: Op,
    activation: Activation,
    inputs: Vec<usize>,
    output: usize,
    /// Input shapes `[h, w, c]`.
    input_shapes: Vec<[usize; 3]>,
    output_shape: [usize; 3],
    /// The node, for errors.
    node: String,
}

/// The steps for one input size, with each slot's last reader.
#[derive(Debug)]
struct Plan {
    steps: Vec<Step>,
    slots: usize,
    /// Slots to free after step `i`.
    frees: Vec<Vec<usize>>,
    output_slot: usize,
    output_shape: [usize; 3],
}

/// One step of a profiled forward ([`OnnxModel::run_profiled`]).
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

/// A model's output for one image: `h × w × c`, channel-last.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Channels (classes).
    pub channels: usize,
    /// `height · width · channels` values, the channels of a pixel together.
    pub data: Vec<f32>,
}

/// An ONNX model compiled for pvmap's CPU engine.
///
/// ```no_run
/// let model = pvmap_onnx::OnnxModel::read("model.onnx")?;
/// let image = vec![0.0f32; 64 * 64 * 3]; // h × w × c, normalised as the model expects
/// let scores = model.run(&image, [64, 64])?;
/// println!("{} classes at {}x{}", scores.channels, scores.width, scores.height);
/// # Ok::<(), pvmap_onnx::OnnxError>(())
/// ```
#[derive(Debug)]
pub struct OnnxModel {
    path: PathBuf,
    nodes: Vec<NodeProto>,
    initializers: HashMap<String, Constant>,
    input: String,
    input_channels: Option<usize>,
    input_size: [Option<usize>; 2],
    output: String,
    producer: String,
    /// Whether the input is NHWC (the graph opens with a Transpose to NCHW).
    nhwc: bool,
    /// The default domain's operator-set version.
    opset: i64,
    plans: Mutex<HashMap<[usize; 2], Arc<Plan>>>,
    /// Image buffers kept between forwards (see [`OnnxModel::recycle`]).
    pool: Mutex<Vec<Vec<f32>>>,
}

/// Buffers the pool keeps between forwards.
pub const POOL_BUFFERS: usize = 12;

fn attr<'a>(node: &'a NodeProto, name: &str) -> Option<&'a AttributeProto> {
    node.attribute.iter().find(|a| a.name == name)
}

fn attr_i(node: &NodeProto, name: &str, default: i64) -> i64 {
    attr(node, name).map_or(default, |a| a.i)
}

fn attr_f(node: &NodeProto, name: &str, default: f32) -> f32 {
    attr(node, name).map_or(default, |a| a.f)
}

fn attr_ints(node: &NodeProto, name: &str) -> Option<Vec<i64>> {
    attr(node, name).map(|a| a.ints.clone())
}

fn attr_s(node: &NodeProto, name: &str) -> Option<String> {
    attr(node, name).map(|a| String::from_utf8_lossy(&a.s).into_owned())
}

fn node_name(node: &NodeProto) -> String {
    if node.name.is_empty() {
        node.output.first().cloned().unwrap_or_default()
    } else {
        node.name.clone()
    }
}

impl OnnxModel {
    /// Reads an ONNX file.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| pvmap_core::Error::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Reads an ONNX model from bytes; `path` names it in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        let decode = |message: String| OnnxError::Decode {
            path: path.to_path_buf(),
            message,
        };
        let model = ModelProto::decode(bytes).map_err(|e| decode(e.to_string()))?;
        let graph = model
            .graph
            .ok_or_else(|| decode("the file holds no graph".into()))?;
        if let Some(set) = model
            .opset_import
            .iter()
            .find(|s| !s.domain.is_empty() && s.domain != "ai.onnx")
        {
            if graph.node.iter().any(|n| n.domain == set.domain) {
                return Err(decode(format!(
                    "operators of domain {:?} are used; only the default ONNX operators run",
                    set.domain
                )));
            }
        }
        let mut initializers = HashMap::new();
        for t in &graph.initializer {
            let c =
                tensor::read(t).map_err(|m| decode(format!("initializer {:?}: {m}", t.name)))?;
            initializers.insert(t.name.clone(), c);
        }
        let inputs: Vec<_> = graph
            .input
            .iter()
            .filter(|i| !initializers.contains_key(&i.name))
            .collect();
        let [input] = inputs.as_slice() else {
            return Err(decode(format!(
                "the graph has {} inputs besides its weights; pvmap runs models of one image input",
                inputs.len()
            )));
        };
        let [output] = graph.output.as_slice() else {
            return Err(decode(format!(
                "the graph has {} outputs; pvmap runs models of one output (the class scores)",
                graph.output.len()
            )));
        };
        let dims: Vec<Option<usize>> = input
            .r#type
            .as_ref()
            .and_then(|t| t.tensor_type.as_ref())
            .and_then(|t| t.shape.as_ref())
            .map(|s| {
                s.dim
                    .iter()
                    .map(|d| usize::try_from(d.dim_value).ok().filter(|&v| v > 0))
                    .collect()
            })
            .unwrap_or_default();
        if !dims.is_empty() && dims.len() != 4 {
            return Err(decode(format!(
                "input {:?} has {} dimensions; pvmap runs image models of input [1, C, H, W]",
                input.name,
                dims.len()
            )));
        }
        let dim = |i: usize| dims.get(i).copied().flatten();
        // TensorFlow exports (tf2onnx) take NHWC and open with a Transpose to NCHW: the
        // engine's images are channel-last already, so that Transpose is a no-op.
        let nhwc = graph.node.iter().any(|n| {
            n.op_type == "Transpose"
                && n.input.first() == Some(&input.name)
                && attr_ints(n, "perm").as_deref() == Some(&[0, 3, 1, 2][..])
        });
        let (c_axis, h_axis) = if nhwc { (3, 1) } else { (1, 2) };
        Ok(Self {
            path: path.to_path_buf(),
            nodes: graph.node,
            initializers,
            input: input.name.clone(),
            input_channels: dim(c_axis),
            input_size: [dim(h_axis), dim(h_axis + 1)],
            nhwc,
            opset: model
                .opset_import
                .iter()
                .filter(|s| s.domain.is_empty() || s.domain == "ai.onnx")
                .map(|s| s.version)
                .max()
                .unwrap_or(1),
            output: output.name.clone(),
            producer: if model.producer_version.is_empty() {
                model.producer_name
            } else {
                format!("{} {}", model.producer_name, model.producer_version)
            },
            plans: Mutex::new(HashMap::new()),
            pool: Mutex::new(Vec::new()),
        })
    }

    /// The file the model was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The input's name.
    pub fn input_name(&self) -> &str {
        &self.input
    }

    /// The output's name.
    pub fn output_name(&self) -> &str {
        &self.output
    }

    /// The input's channels, where the file fixes them.
    pub fn input_channels(&self) -> Option<usize> {
        self.input_channels
    }

    /// The input's `[height, width]`, each where the file fixes it.
    pub fn input_size(&self) -> [Option<usize>; 2] {
        self.input_size
    }

    /// Whether the model takes NHWC input (TensorFlow's layout, opened by a Transpose to
    /// NCHW); else NCHW.
    pub fn input_is_nhwc(&self) -> bool {
        self.nhwc
    }

    /// The tool that wrote the file.
    pub fn producer(&self) -> &str {
        &self.producer
    }

    /// Checks that the model runs at `size` (plans it) and returns its output's
    /// `[height, width, channels]` there.
    pub fn output_shape(&self, size: [usize; 2]) -> Result<[usize; 3]> {
        Ok(self.plan(size)?.output_shape)
    }

    /// Runs the model on an `h × w × c` channel-last image (`size = [h, w]`).
    pub fn run(&self, image: &[f32], size: [usize; 2]) -> Result<Scores> {
        self.run_timed(image, size, None)
    }

    /// [`OnnxModel::run`], with the time of each step in order.
    pub fn run_profiled(&self, image: &[f32], size: [usize; 2]) -> Result<(Scores, Vec<StepTime>)> {
        let mut times = Vec::new();
        let scores = self.run_timed(image, size, Some(&mut times))?;
        Ok((scores, times))
    }

    fn run_timed(
        &self,
        image: &[f32],
        size: [usize; 2],
        mut times: Option<&mut Vec<StepTime>>,
    ) -> Result<Scores> {
        let plan = self.plan(size)?;
        let channels = self.input_channels.unwrap_or(3);
        if image.len() != size[0] * size[1] * channels {
            return Err(OnnxError::Input(format!(
                "{}: an image of {}x{} pixels and {channels} channels needs {} values, got {}",
                self.path.display(),
                size[1],
                size[0],
                size[0] * size[1] * channels,
                image.len()
            )));
        }
        let mut slots: Vec<Option<Vec<f32>>> = vec![None; plan.slots];
        let mut first = kernels::fit(self.take_buffer(image.len()), image.len());
        first.copy_from_slice(image);
        slots[0] = Some(first);
        for (i, step) in plan.steps.iter().enumerate() {
            let started = std::time::Instant::now();
            let out = self.execute(step, &mut slots, &plan.frees[i])?;
            if let Some(t) = times.as_deref_mut() {
                t.push(StepTime {
                    node: step.node.clone(),
                    kind: step.op.kind(),
                    output_shape: step.output_shape,
                    ms: started.elapsed().as_secs_f64() * 1e3,
                });
            }
            slots[step.output] = Some(out);
            for &s in &plan.frees[i] {
                if let Some(b) = slots[s].take() {
                    self.recycle(b);
                }
            }
        }
        let data = slots[plan.output_slot]
            .take()
            .ok_or_else(|| OnnxError::Graph {
                path: self.path.clone(),
                node: self.output.clone(),
                message: "the output was never computed".into(),
            })?;
        let [height, width, channels] = plan.output_shape;
        Ok(Scores {
            height,
            width,
            channels,
            data,
        })
    }

    /// A buffer for `len` values: the pool's smallest that holds them, else a new one (the
    /// kernels size it).
    fn take_buffer(&self, len: usize) -> Vec<f32> {
        if let Ok(mut pool) = self.pool.lock() {
            let best = pool
                .iter()
                .enumerate()
                .filter(|(_, b)| b.capacity() >= len)
                .min_by_key(|(_, b)| b.capacity())
                .map(|(i, _)| i);
            if let Some(i) = best {
                return pool.swap_remove(i);
            }
        }
        Vec::with_capacity(len)
    }

    /// Gives a buffer back to the pool for later forwards (at most [`POOL_BUFFERS`], the
    /// largest kept).
    pub fn recycle(&self, buffer: Vec<f32>) {
        if let Ok(mut pool) = self.pool.lock() {
            pool.push(buffer);
            if pool.len() > POOL_BUFFERS {
                pool.sort_by_key(|b| std::cmp::Reverse(b.capacity()));
                pool.truncate(POOL_BUFFERS);
            }
        }
    }

    /// Bytes held by the buffer pool between forwards.
    pub fn held_bytes(&self) -> usize {
        self.pool.lock().map_or(0, |p| {
            p.iter()
                .map(|b| b.capacity() * std::mem::size_of::<f32>())
                .sum()
        })
    }

    fn execute(
        &self,
        step: &Step,
        slots: &mut [Option<Vec<f32>>],
        frees: &[usize],
    ) -> Result<Vec<f32>> {
        let missing = || OnnxError::Graph {
            path: self.path.clone(),
            node: step.node.clone(),
            message: "an input was freed before it was read (engine defect)".into(),
        };
        // The first input, owned: moved out of its slot where this step is its last reader
        // (and reads it once), else copied into a pooled buffer.
        let owned = |slots: &mut [Option<Vec<f32>>]| -> Result<Vec<f32>> {
            let s = step.inputs[0];
            if frees.contains(&s) && step.inputs.iter().filter(|&&i| i == s).count() == 1 {
                return slots[s].take().ok_or_else(missing);
            }
            let src = slots[s].as_deref().ok_or_else(missing)?;
            let mut v = kernels::fit(self.take_buffer(src.len()), src.len());
            v.copy_from_slice(src);
            Ok(v)
        };
        let [oh, ow, oc] = step.output_shape;
        let out = self.take_buffer(oh * ow * oc);
        let borrow = |i: usize| slots[step.inputs[i]].as_deref().ok_or_else(missing);
        Ok(match &step.op {
            Op::Dense { window, weights } => {
                kernels::conv_dense(borrow(0)?, window, weights, step.activation, out)
            }
            Op::Depthwise { window, weights } => {
                kernels::conv_depthwise(borrow(0)?, window, weights, step.activation, out)
            }
            Op::Transposed { weights } => {
                let [h, w, _] = step.input_shapes[0];
                let [oh, ow, _] = step.output_shape;
                kernels::conv_transpose(borrow(0)?, [h, w], [oh, ow], weights, step.activation, out)
            }
            Op::Softmax => {
                self.recycle(out);
                let mut a = owned(slots)?;
                let c = step.output_shape[2];
                if !kernels::softmax_pixels(&mut a, c) {
                    return Err(OnnxError::Graph {
                        path: self.path.clone(),
                        node: step.node.clone(),
                        message: "Softmax of non-finite scores (NaN or infinite)".into(),
                    });
                }
                step.activation.apply_slice(&mut a);
                a
            }
            Op::GlobalAverage => {
                let mut v = kernels::global_average(borrow(0)?, step.input_shapes[0][2]);
                step.activation.apply_slice(&mut v);
                self.recycle(out);
                v
            }
            Op::Pool { window, kind } => {
                let c = step.input_shapes[0][2];
                let mut v = kernels::pool(borrow(0)?, c, window, *kind, out);
                step.activation.apply_slice(&mut v);
                v
            }
            Op::Resize { ys, xs } => {
                let [h, w, c] = step.input_shapes[0];
                let mut v = kernels::resize(borrow(0)?, c, [h, w], ys, xs, out);
                step.activation.apply_slice(&mut v);
                v
            }
            Op::Concat => {
                let mut parts = Vec::with_capacity(step.inputs.len());
                for (i, shape) in step.input_shapes.iter().enumerate() {
                    parts.push((borrow(i)?, shape[2]));
                }
                let [h, w, _] = step.output_shape;
                let mut v = kernels::concat_channels(&parts, h * w, out);
                step.activation.apply_slice(&mut v);
                v
            }
            Op::BinaryConstant {
                op,
                constant,
                b_first,
            } => {
                self.recycle(out);
                let mut a = owned(slots)?;
                kernels::binary(&mut a, constant, *op, *b_first, step.activation);
                a
            }
            Op::BinaryImages { op, b_first } => {
                self.recycle(out);
                let mut a = owned(slots)?;
                let b = slots[step.inputs[1]].as_deref().ok_or_else(missing)?;
                kernels::binary(&mut a, b, *op, *b_first, step.activation);
                a
            }
            Op::Activation => {
                self.recycle(out);
                let mut a = owned(slots)?;
                let act = step.activation;
                use rayon::prelude::*;
                a.par_chunks_mut(4096).for_each(|c| act.apply_slice(c));
                a
            }
        })
    }

    fn plan(&self, size: [usize; 2]) -> Result<Arc<Plan>> {
        if let Ok(plans) = self.plans.lock() {
            if let Some(p) = plans.get(&size) {
                return Ok(Arc::clone(p));
            }
        }
        for (axis, (&fixed, &asked)) in self.input_size.iter().zip(&size).enumerate() {
            if let Some(f) = fixed {
                if f != asked {
                    return Err(OnnxError::Input(format!(
                        "{}: the model's input is fixed to {} {} but {asked} was asked for",
                        self.path.display(),
                        f,
                        ["rows", "columns"][axis]
                    )));
                }
            }
        }
        if size.contains(&0) {
            return Err(OnnxError::Input("an image of zero size".into()));
        }
        let plan = Arc::new(Planner::new(self, size).run()?);
        if let Ok(mut plans) = self.plans.lock() {
            plans.insert(size, Arc::clone(&plan));
        }
        Ok(plan)
    }
}

/// Works out one input size's plan.
struct Planner<'a> {
    model: &'a OnnxModel,
    values: HashMap<String, Planned>,
    steps: Vec<Step>,
    slots: usize,
    /// Readers of each value name left to plan (graph output counts as one).
    readers: HashMap<String, usize>,
    /// The step producing each slot.
    producer: HashMap<usize, usize>,
}

impl<'a> Planner<'a> {
    fn new(model: &'a OnnxModel, size: [usize; 2]) -> Self {
        let mut values: HashMap<String, Planned> = model
            .initializers
            .iter()
            .map(|(k, v)| (k.clone(), Planned::Constant(v.clone())))
            .collect();
        let channels = model.input_channels.unwrap_or(3);
        values.insert(
            model.input.clone(),
            Planned::Image {
                slot: 0,
                shape: [size[0], size[1], channels],
            },
        );
        let mut readers: HashMap<String, usize> = HashMap::new();
        for n in &model.nodes {
            for i in n.input.iter().filter(|i| !i.is_empty()) {
                *readers.entry(i.clone()).or_default() += 1;
            }
        }
        *readers.entry(model.output.clone()).or_default() += 1;
        Self {
            model,
            values,
            steps: Vec::new(),
            slots: 1,
            readers,
            producer: HashMap::new(),
        }
    }

    fn err(&self, node: &NodeProto, message: impl Into<String>) -> OnnxError {
        OnnxError::Graph {
            path: self.model.path.clone(),
            node: node_name(node),
            message: message.into(),
        }
    }

    fn unsupported(&self, node: &NodeProto, message: impl Into<String>) -> OnnxError {
        OnnxError::Unsupported {
            path: self.model.path.clone(),
            node: node_name(node),
            op: node.op_type.clone(),
            message: message.into(),
            supported: SUPPORTED_OPERATORS,
        }
    }

    fn get(&self, node: &NodeProto, i: usize) -> Result<&Planned> {
        let name = node
            .input
            .get(i)
            .filter(|n| !n.is_empty())
            .ok_or_else(|| self.err(node, format!("input {i} is missing")))?;
        self.values
            .get(name)
            .ok_or_else(|| self.err(node, format!("input {name:?} is never produced")))
    }

    fn optional(&self, node: &NodeProto, i: usize) -> Option<&Planned> {
        node.input
            .get(i)
            .filter(|n| !n.is_empty())
            .and_then(|n| self.values.get(n))
    }

    fn constant(&self, node: &NodeProto, i: usize, what: &str) -> Result<Constant> {
        match self.get(node, i)? {
            Planned::Constant(c) => Ok(c.clone()),
            Planned::Image { .. } => Err(self.unsupported(
                node,
                format!("its {what} (input {i}) is computed from the image; it must be a constant"),
            )),
        }
    }

    fn image(&self, node: &NodeProto, i: usize) -> Result<(usize, [usize; 3])> {
        match self.get(node, i)? {
            Planned::Image { slot, shape } => Ok((*slot, *shape)),
            Planned::Constant(_) => Err(self.err(
                node,
                format!("input {i} is a constant where an image was expected"),
            )),
        }
    }

    fn output(&self, node: &NodeProto) -> Result<String> {
        node.output
            .first()
            .cloned()
            .ok_or_else(|| self.err(node, "the node has no output"))
    }

    fn set_constant(&mut self, node: &NodeProto, c: Constant) -> Result<()> {
        let out = self.output(node)?;
        self.values.insert(out, Planned::Constant(c));
        Ok(())
    }

    fn push(
        &mut self,
        node: &NodeProto,
        op: Op,
        inputs: Vec<(usize, [usize; 3])>,
        output_shape: [usize; 3],
    ) -> Result<()> {
        let out = self.output(node)?;
        let slot = self.slots;
        self.slots += 1;
        self.producer.insert(slot, self.steps.len());
        self.steps.push(Step {
            op,
            activation: Activation::Identity,
            input_shapes: inputs.iter().map(|i| i.1).collect(),
            inputs: inputs.iter().map(|i| i.0).collect(),
            output: slot,
            output_shape,
            node: node_name(node),
        });
        self.values.insert(
            out,
            Planned::Image {
                slot,
                shape: output_shape,
            },
        );
        Ok(())
    }

    /// The step producing `slot`, if its only reader is the node being planned and it has no
    /// activation yet: an activation or batch norm can be folded into it.
    fn foldable(&self, node: &NodeProto, slot: usize) -> Option<usize> {
        let name = node.input.first()?;
        if self.readers.get(name).copied() != Some(1) || slot == 0 {
            return None;
        }
        let s = *self.producer.get(&slot)?;
        (self.steps[s].activation == Activation::Identity).then_some(s)
    }

    fn run(mut self) -> Result<Plan> {
        let model = self.model;
        for node in &model.nodes {
            self.node(node)?;
        }
        let (output_slot, output_shape) = match self.values.get(&model.output) {
            Some(Planned::Image { slot, shape }) => (*slot, *shape),
            _ => {
                return Err(OnnxError::Graph {
                    path: model.path.clone(),
                    node: model.output.clone(),
                    message: "the output is not an image computed from the input".into(),
                })
            }
        };
        // Drop steps whose results nobody reads (folded activations left their producers
        // writing straight to the reader's slot, see `alias`).
        let mut last_use: HashMap<usize, usize> = HashMap::new();
        for (i, s) in self.steps.iter().enumerate() {
            for &slot in &s.inputs {
                last_use.insert(slot, i);
            }
        }
        let mut frees = vec![Vec::new(); self.steps.len()];
        for (slot, i) in last_use {
            if slot != output_slot {
                frees[i].push(slot);
            }
        }
        Ok(Plan {
            steps: self.steps,
            slots: self.slots,
            frees,
            output_slot,
            output_shape,
        })
    }

    /// Makes `node`'s output name the image in `slot` (an operator folded into its producer).
    fn alias(&mut self, node: &NodeProto, slot: usize, shape: [usize; 3]) -> Result<()> {
        let out = self.output(node)?;
        self.values.insert(out, Planned::Image { slot, shape });
        Ok(())
    }

    fn activation_of(&self, node: &NodeProto) -> Result<Option<Activation>> {
        Ok(Some(match node.op_type.as_str() {
            "Relu" => Activation::Relu,
            "Sigmoid" => Activation::Sigmoid,
            "HardSwish" => Activation::HardSwish,
            "HardSigmoid" => {
                Activation::HardSigmoid(attr_f(node, "alpha", 0.2), attr_f(node, "beta", 0.5))
            }
            "LeakyRelu" => Activation::LeakyRelu(attr_f(node, "alpha", 0.01)),
            "Clip" => {
                let bound = |i: usize, attr_name: &str, default: f32| -> Result<f32> {
                    match self.optional(node, i) {
                        Some(Planned::Constant(c)) => c
                            .scalar_f32()
                            .ok_or_else(|| self.err(node, "a Clip bound is not one value")),
                        Some(Planned::Image { .. }) => {
                            Err(self.unsupported(node, "a Clip bound computed from the image"))
                        }
                        None => Ok(attr_f(node, attr_name, default)),
                    }
                };
                Activation::Clip(
                    bound(1, "min", f32::NEG_INFINITY)?,
                    bound(2, "max", f32::INFINITY)?,
                )
            }
            _ => return Ok(None),
        }))
    }

    fn node(&mut self, node: &NodeProto) -> Result<()> {
        let op = node.op_type.as_str();
        if !node.domain.is_empty() && node.domain != "ai.onnx" {
            return Err(self.unsupported(node, format!("domain {:?}", node.domain)));
        }
        if let Some(act) = self.activation_of(node)? {
            return match self.get(node, 0)?.clone() {
                Planned::Constant(c) => {
                    let values = c.floats().into_iter().map(|x| act.apply(x)).collect();
                    self.set_constant(
                        node,
                        Constant {
                            dims: c.dims,
                            values: Values::F32(values),
                        },
                    )
                }
                Planned::Image { slot, shape } => {
                    if let Some(s) = self.foldable(node, slot) {
                        self.steps[s].activation = act;
                        return self.alias(node, slot, shape);
                    }
                    self.push(node, Op::Activation, vec![(slot, shape)], shape)?;
                    if let Some(last) = self.steps.last_mut() {
                        last.activation = act;
                    }
                    Ok(())
                }
            };
        }
        match op {
            "Transpose" => {
                let perm = attr_ints(node, "perm").unwrap_or_default();
                let v = self.get(node, 0)?.clone();
                let is_input = node.input.first() == Some(&self.model.input);
                let is_output = node.output.first() == Some(&self.model.output);
                match (&v, perm.as_slice()) {
                    // NHWC input to NCHW, and NCHW to NHWC as the graph's output: the engine's
                    // channel-last images are both.
                    (Planned::Image { .. }, [0, 3, 1, 2]) if is_input => {}
                    (Planned::Image { .. }, [0, 2, 3, 1]) if is_output => {}
                    (Planned::Image { .. }, _) => {
                        return Err(self.unsupported(
                            node,
                            format!("Transpose {perm:?} of an image (only NHWC input to NCHW, and NCHW to an NHWC graph output)"),
                        ))
                    }
                    (Planned::Constant(c), _) if c.dims.len() <= 1 => {}
                    (Planned::Constant(_), _) => {
                        return Err(self.unsupported(node, "Transpose of a constant of more than one dimension"))
                    }
                }
                let out = self.output(node)?;
                self.values.insert(out, v);
                Ok(())
            }
            "Identity" | "Dropout" => {
                let v = self.get(node, 0)?.clone();
                let out = self.output(node)?;
                self.values.insert(out, v);
                Ok(())
            }
            "Constant" => {
                let a = node
                    .attribute
                    .first()
                    .ok_or_else(|| self.err(node, "a Constant without a value"))?;
                let c = match a.name.as_str() {
                    "value" => {
                        let t =
                            a.t.as_ref()
                                .ok_or_else(|| self.err(node, "value is not a tensor"))?;
                        tensor::read(t).map_err(|m| self.err(node, m))?
                    }
                    "value_float" => Constant {
                        dims: vec![],
                        values: Values::F32(vec![a.f]),
                    },
                    "value_floats" => Constant {
                        dims: vec![a.floats.len()],
                        values: Values::F32(a.floats.clone()),
                    },
                    "value_int" => Constant {
                        dims: vec![],
                        values: Values::I64(vec![a.i]),
                    },
                    "value_ints" => Constant {
                        dims: vec![a.ints.len()],
                        values: Values::I64(a.ints.clone()),
                    },
                    other => return Err(self.unsupported(node, format!("attribute {other}"))),
                };
                self.set_constant(node, c)
            }
            "Shape" => {
                let dims: Vec<i64> = match self.get(node, 0)? {
                    Planned::Image {
                        shape: [h, w, c], ..
                    } => vec![1, *c as i64, *h as i64, *w as i64],
                    Planned::Constant(c) => c.dims.iter().map(|&d| d as i64).collect(),
                };
                let n = dims.len() as i64;
                let clamp = |v: i64| (if v < 0 { v + n } else { v }).clamp(0, n) as usize;
                let start = clamp(attr_i(node, "start", 0));
                let end = clamp(attr_i(node, "end", n));
                let dims = dims[start..end.max(start)].to_vec();
                self.set_constant(
                    node,
                    Constant {
                        dims: vec![dims.len()],
                        values: Values::I64(dims),
                    },
                )
            }
            "Cast" => {
                let c = self.constant(node, 0, "value")?;
                let to = attr_i(node, "to", 1) as i32;
                let values = match to {
                    1 | 10 | 11 => Values::F32(c.floats()),
                    _ => Values::I64(match &c.values {
                        Values::I64(v) => v.clone(),
                        Values::F32(v) => v.iter().map(|&x| x as i64).collect(),
                    }),
                };
                self.set_constant(
                    node,
                    Constant {
                        dims: c.dims,
                        values,
                    },
                )
            }
            "Floor" | "Ceil" => {
                let c = self.constant(node, 0, "value")?;
                let f = |x: f32| if op == "Floor" { x.floor() } else { x.ceil() };
                let values = Values::F32(c.floats().into_iter().map(f).collect());
                self.set_constant(
                    node,
                    Constant {
                        dims: c.dims,
                        values,
                    },
                )
            }
            "Unsqueeze" | "Squeeze" => {
                let c = self.constant(node, 0, "value")?;
                let axes = match self.optional(node, 1) {
                    Some(Planned::Constant(a)) => a.ints().map(<[i64]>::to_vec),
                    _ => attr_ints(node, "axes"),
                };
                let mut dims = c.dims.clone();
                if op == "Unsqueeze" {
                    let axes = axes.ok_or_else(|| self.err(node, "Unsqueeze without axes"))?;
                    let rank = (dims.len() + axes.len()) as i64;
                    let mut axes: Vec<usize> = axes
                        .iter()
                        .map(|&a| (if a < 0 { a + rank } else { a }) as usize)
                        .collect();
                    axes.sort_unstable();
                    for a in axes {
                        dims.insert(a.min(dims.len()), 1);
                    }
                } else {
                    dims.retain(|&d| d != 1);
                }
                self.set_constant(
                    node,
                    Constant {
                        dims,
                        values: c.values,
                    },
                )
            }
            "Gather" => {
                let data = self.constant(node, 0, "data")?;
                let idx = self.constant(node, 1, "indices")?;
                let axis = attr_i(node, "axis", 0);
                if data.dims.len() != 1 || axis != 0 {
                    return Err(self.unsupported(
                        node,
                        "Gather on constants other than a 1-D one along axis 0",
                    ));
                }
                let n = data.len() as i64;
                let ids = idx
                    .ints()
                    .ok_or_else(|| self.err(node, "indices are not integers"))?;
                let pick: Vec<usize> = ids
                    .iter()
                    .map(|&i| (if i < 0 { i + n } else { i }).clamp(0, n - 1) as usize)
                    .collect();
                let values = match &data.values {
                    Values::I64(v) => Values::I64(pick.iter().map(|&i| v[i]).collect()),
                    Values::F32(v) => Values::F32(pick.iter().map(|&i| v[i]).collect()),
                };
                self.set_constant(
                    node,
                    Constant {
                        dims: idx.dims.clone(),
                        values,
                    },
                )
            }
            "Slice" => {
                let data = self.constant(node, 0, "data")?;
                if data.dims.len() != 1 {
                    return Err(
                        self.unsupported(node, "Slice of a constant of more than one dimension")
                    );
                }
                let (starts, ends, steps) = if node.input.len() >= 3 {
                    let get = |i: usize| -> Result<Option<Vec<i64>>> {
                        match self.optional(node, i) {
                            Some(Planned::Constant(c)) => Ok(c.ints().map(<[i64]>::to_vec)),
                            Some(Planned::Image { .. }) => {
                                Err(self.unsupported(node, "slice bounds computed from the image"))
                            }
                            None => Ok(None),
                        }
                    };
                    (
                        get(1)?.unwrap_or_default(),
                        get(2)?.unwrap_or_default(),
                        get(4)?.unwrap_or_else(|| vec![1]),
                    )
                } else {
                    (
                        attr_ints(node, "starts").unwrap_or_default(),
                        attr_ints(node, "ends").unwrap_or_default(),
                        vec![1],
                    )
                };
                let n = data.len() as i64;
                let (Some(&s), Some(&e)) = (starts.first(), ends.first()) else {
                    return Err(self.err(node, "Slice without starts and ends"));
                };
                if steps.first().copied().unwrap_or(1) != 1 {
                    return Err(self.unsupported(node, "Slice with a step other than 1"));
                }
                let clamp = |v: i64| (if v < 0 { v + n } else { v }).clamp(0, n) as usize;
                let (s, e) = (clamp(s), clamp(e).max(clamp(s)));
                let values = match &data.values {
                    Values::I64(v) => Values::I64(v[s..e].to_vec()),
                    Values::F32(v) => Values::F32(v[s..e].to_vec()),
                };
                self.set_constant(
                    node,
                    Constant {
                        dims: vec![e - s],
                        values,
                    },
                )
            }
            "DequantizeLinear" => {
                let x = self.constant(node, 0, "quantised weights")?;
                let scale = self.constant(node, 1, "scale")?.floats();
                let zero = match self.optional(node, 2) {
                    Some(Planned::Constant(z)) => z.floats(),
                    _ => vec![0.0],
                };
                let axis = attr_i(node, "axis", 1);
                let q = x.floats();
                let values = if scale.len() == 1 {
                    q.iter().map(|&v| (v - zero[0]) * scale[0]).collect()
                } else {
                    let rank = x.dims.len() as i64;
                    let axis = (if axis < 0 { axis + rank } else { axis }) as usize;
                    if axis >= x.dims.len()
                        || x.dims[axis] != scale.len()
                        || (zero.len() != 1 && zero.len() != scale.len())
                    {
                        return Err(self.err(
                            node,
                            format!(
                                "{} scales for axis {axis} of a tensor {:?}",
                                scale.len(),
                                x.dims
                            ),
                        ));
                    }
                    let inner: usize = x.dims[axis + 1..].iter().product();
                    q.iter()
                        .enumerate()
                        .map(|(i, &v)| {
                            let c = (i / inner) % scale.len();
                            let z = if zero.len() == 1 { zero[0] } else { zero[c] };
                            (v - z) * scale[c]
                        })
                        .collect()
                };
                self.set_constant(
                    node,
                    Constant {
                        dims: x.dims,
                        values: Values::F32(values),
                    },
                )
            }
            "Concat" => self.concat(node),
            "Add" | "Sub" | "Mul" | "Div" => self.binary(node),
            "Conv" => self.conv(node),
            "ConvTranspose" => self.conv_transpose(node),
            "Softmax" => {
                let (slot, shape) = self.image(node, 0)?;
                let opset_13 = self.model.opset >= 13;
                let axis = attr_i(node, "axis", if opset_13 { -1 } else { 1 });
                // On an NCHW image, axis 1 (or -3) is the channels; before opset 13 axis 1
                // flattened C·H·W, which only equals a per-pixel softmax for 1×1 images.
                let channels = matches!(axis, 1 | -3) && (opset_13 || shape[0] * shape[1] == 1);
                if !channels {
                    return Err(self.unsupported(
                        node,
                        format!("Softmax along axis {axis}; only over channels (axis 1)"),
                    ));
                }
                self.push(node, Op::Softmax, vec![(slot, shape)], shape)
            }
            "BatchNormalization" => self.batch_norm(node),
            "GlobalAveragePool" => {
                let (slot, shape) = self.image(node, 0)?;
                self.push(
                    node,
                    Op::GlobalAverage,
                    vec![(slot, shape)],
                    [1, 1, shape[2]],
                )
            }
            "AveragePool" | "MaxPool" => self.pool(node),
            "Resize" | "Upsample" => self.resize(node),
            _ => Err(self.unsupported(node, "this operator is not supported")),
        }
    }

    fn concat(&mut self, node: &NodeProto) -> Result<()> {
        let parts: Vec<Planned> = (0..node.input.len())
            .map(|i| self.get(node, i).cloned())
            .collect::<Result<_>>()?;
        let axis = attr_i(node, "axis", 0);
        if parts.iter().all(|p| matches!(p, Planned::Constant(_))) {
            let mut ints = Vec::new();
            let mut floats = Vec::new();
            let mut any_float = false;
            for p in &parts {
                if let Planned::Constant(c) = p {
                    if c.dims.len() > 1 {
                        return Err(self
                            .unsupported(node, "Concat of constants of more than one dimension"));
                    }
                    match &c.values {
                        Values::I64(v) => {
                            ints.extend_from_slice(v);
                            floats.extend(v.iter().map(|&x| x as f32));
                        }
                        Values::F32(v) => {
                            any_float = true;
                            floats.extend_from_slice(v);
                        }
                    }
                }
            }
            let c = if any_float {
                Constant {
                    dims: vec![floats.len()],
                    values: Values::F32(floats),
                }
            } else {
                Constant {
                    dims: vec![ints.len()],
                    values: Values::I64(ints),
                }
            };
            return self.set_constant(node, c);
        }
        if axis != 1 && axis != -3 {
            return Err(self.unsupported(
                node,
                format!("Concat of images along axis {axis}; only channels (axis 1) are"),
            ));
        }
        let mut inputs = Vec::new();
        for i in 0..parts.len() {
            inputs.push(self.image(node, i)?);
        }
        let [h, w, _] = inputs[0].1;
        if inputs.iter().any(|(_, s)| s[0] != h || s[1] != w) {
            let sizes: Vec<_> = inputs
                .iter()
                .map(|(_, s)| format!("{}x{}", s[1], s[0]))
                .collect();
            return Err(self.err(
                node,
                format!("Concat of images of different sizes: {}", sizes.join(", ")),
            ));
        }
        let c = inputs.iter().map(|(_, s)| s[2]).sum();
        self.push(node, Op::Concat, inputs, [h, w, c])
    }

    fn binary(&mut self, node: &NodeProto) -> Result<()> {
        let op = match node.op_type.as_str() {
            "Add" => Binary::Add,
            "Sub" => Binary::Sub,
            "Mul" => Binary::Mul,
            _ => Binary::Div,
        };
        let a = self.get(node, 0)?.clone();
        let b = self.get(node, 1)?.clone();
        match (a, b) {
            (Planned::Constant(x), Planned::Constant(y)) => {
                let (xv, yv) = (x.floats(), y.floats());
                let ints = matches!((&x.values, &y.values), (Values::I64(_), Values::I64(_)));
                let (long, dims) = if xv.len() >= yv.len() {
                    (xv.len(), x.dims.clone())
                } else {
                    (yv.len(), y.dims.clone())
                };
                if xv.len() != yv.len() && xv.len() != 1 && yv.len() != 1 {
                    return Err(self.unsupported(
                        node,
                        "broadcasting between constants other than with one value",
                    ));
                }
                let values: Vec<f32> = (0..long)
                    .map(|i| op.apply(xv[i % xv.len()], yv[i % yv.len()]))
                    .collect();
                let values = if ints {
                    let xi = x.ints().unwrap_or_default();
                    let yi = y.ints().unwrap_or_default();
                    Values::I64(
                        (0..long)
                            .map(|i| {
                                let (p, q) = (xi[i % xi.len()], yi[i % yi.len()]);
                                match op {
                                    Binary::Add => p + q,
                                    Binary::Sub => p - q,
                                    Binary::Mul => p * q,
                                    Binary::Div => {
                                        if q == 0 {
                                            0
                                        } else {
                                            p / q
                                        }
                                    }
                                }
                            })
                            .collect(),
                    )
                } else {
                    Values::F32(values)
                };
                self.set_constant(node, Constant { dims, values })
            }
            (Planned::Image { slot, shape }, Planned::Constant(c)) => {
                self.binary_constant(node, op, slot, shape, &c, false)
            }
            (Planned::Constant(c), Planned::Image { slot, shape }) => {
                self.binary_constant(node, op, slot, shape, &c, true)
            }
            (Planned::Image { slot: sa, shape: a }, Planned::Image { slot: sb, shape: b }) => {
                let per_channel =
                    |s: [usize; 3], other: [usize; 3]| s[0] == 1 && s[1] == 1 && s[2] == other[2];
                if a == b || per_channel(b, a) {
                    self.push(
                        node,
                        Op::BinaryImages { op, b_first: false },
                        vec![(sa, a), (sb, b)],
                        a,
                    )
                } else if per_channel(a, b) {
                    self.push(
                        node,
                        Op::BinaryImages { op, b_first: true },
                        vec![(sb, b), (sa, a)],
                        b,
                    )
                } else {
                    Err(self.err(
                        node,
                        format!(
                            "{} of images of shapes {:?} and {:?} (h, w, c)",
                            node.op_type, a, b
                        ),
                    ))
                }
            }
        }
    }

    fn binary_constant(
        &mut self,
        node: &NodeProto,
        op: Binary,
        slot: usize,
        shape: [usize; 3],
        c: &Constant,
        b_first: bool,
    ) -> Result<()> {
        let v = c.floats();
        let [h, w, ch] = shape;
        // A constant as large as the image is NCHW in the file: reorder it channel-last.
        let constant = if v.len() == 1
            || (v.len() == ch
                && c.dims.iter().filter(|&&d| d != 1).count() <= 1
                && (c.dims.len() < 3 || c.dims[c.dims.len() - 3] == ch || ch == 1))
        {
            v
        } else if v.len() == h * w * ch {
            let mut out = vec![0.0; v.len()];
            for k in 0..ch {
                for p in 0..h * w {
                    out[p * ch + k] = v[k * h * w + p];
                }
            }
            out
        } else {
            return Err(self.err(
                node,
                format!(
                    "{} of an image {:?} (h, w, c) and a constant {:?}",
                    node.op_type, shape, c.dims
                ),
            ));
        };
        self.push(
            node,
            Op::BinaryConstant {
                op,
                constant,
                b_first,
            },
            vec![(slot, shape)],
            shape,
        )
    }

    fn window(&self, node: &NodeProto, input: [usize; 2], kernel: [usize; 2]) -> Result<Window> {
        let two = |name: &str, default: usize| -> Result<[usize; 2]> {
            match attr_ints(node, name) {
                None => Ok([default; 2]),
                Some(v) if v.len() == 2 && v.iter().all(|&x| x >= 1) => {
                    Ok([v[0] as usize, v[1] as usize])
                }
                Some(v) => Err(self.unsupported(
                    node,
                    format!("{name} {v:?} (2-D windows of positive sizes only)"),
                )),
            }
        };
        let stride = two("strides", 1)?;
        let dilation = two("dilations", 1)?;
        let span = |a: usize| (kernel[a] - 1) * dilation[a] + 1;
        let auto = attr_s(node, "auto_pad").unwrap_or_else(|| "NOTSET".into());
        let (begin, end) = match auto.as_str() {
            "NOTSET" => {
                let p = attr_ints(node, "pads").unwrap_or_else(|| vec![0; 4]);
                if p.len() != 4 || p.iter().any(|&x| x < 0) {
                    return Err(self.unsupported(node, format!("pads {p:?}")));
                }
                (
                    [p[0] as usize, p[1] as usize],
                    [p[2] as usize, p[3] as usize],
                )
            }
            "VALID" => ([0, 0], [0, 0]),
            "SAME_UPPER" | "SAME_LOWER" => {
                let mut b = [0; 2];
                let mut e = [0; 2];
                for a in 0..2 {
                    let out = input[a].div_ceil(stride[a]);
                    let total = ((out - 1) * stride[a] + span(a)).saturating_sub(input[a]);
                    let small = total / 2;
                    (b[a], e[a]) = if auto == "SAME_UPPER" {
                        (small, total - small)
                    } else {
                        (total - small, small)
                    };
                }
                (b, e)
            }
            other => return Err(self.unsupported(node, format!("auto_pad {other}"))),
        };
        let mut output = [0; 2];
        for a in 0..2 {
            let padded = input[a] + begin[a] + end[a];
            if padded < span(a) {
                return Err(self.err(
                    node,
                    format!(
                        "a window of {} does not fit an input of {} (padded {padded})",
                        span(a),
                        input[a]
                    ),
                ));
            }
            output[a] = (padded - span(a)) / stride[a] + 1;
        }
        if attr_i(node, "ceil_mode", 0) != 0 {
            return Err(self.unsupported(node, "ceil_mode"));
        }
        Ok(Window {
            kernel,
            stride,
            dilation,
            pad_begin: begin,
            input,
            output,
        })
    }

    fn conv(&mut self, node: &NodeProto) -> Result<()> {
        let (slot, [h, w, cin]) = self.image(node, 0)?;
        let weight = self.constant(node, 1, "weight")?;
        let bias = match self.optional(node, 2) {
            Some(Planned::Constant(b)) => Some(b.floats()),
            Some(Planned::Image { .. }) => {
                return Err(self.unsupported(node, "a bias computed from the image"))
            }
            None => None,
        };
        let &[cout, cin_g, kh, kw] = weight.dims.as_slice() else {
            return Err(self.unsupported(
                node,
                format!(
                    "weights of shape {:?}; 2-D convolutions ([out, in, kh, kw]) only",
                    weight.dims
                ),
            ));
        };
        let group = attr_i(node, "group", 1).max(1) as usize;
        if cin_g * group != cin {
            return Err(self.err(
                node,
                format!(
                    "weights for {} input channels in {group} groups, but the image has {cin}",
                    cin_g * group
                ),
            ));
        }
        let bias = bias.unwrap_or_else(|| vec![0.0; cout]);
        if bias.len() != cout {
            return Err(self.err(
                node,
                format!("a bias of {} values for {cout} output channels", bias.len()),
            ));
        }
        let window = self.window(node, [h, w], [kh, kw])?;
        let wv = weight.floats();
        let taps = kh * kw;
        let op = if group == 1 {
            // [cout, cin, kh, kw] → rows (dy, dx, ci), columns co.
            let mut matrix = vec![0.0; taps * cin * cout];
            for co in 0..cout {
                for ci in 0..cin {
                    for t in 0..taps {
                        matrix[(t * cin + ci) * cout + co] = wv[(co * cin + ci) * taps + t];
                    }
                }
            }
            Op::Dense {
                window,
                weights: DenseWeights {
                    cin,
                    cout,
                    matrix,
                    bias,
                },
            }
        } else if group == cin && cout == cin {
            let mut t = vec![0.0; taps * cin];
            for c in 0..cin {
                for k in 0..taps {
                    t[k * cin + c] = wv[c * taps + k];
                }
            }
            Op::Depthwise {
                window,
                weights: DepthwiseWeights {
                    channels: cin,
                    taps: t,
                    bias,
                },
            }
        } else {
            return Err(self.unsupported(node, format!("a grouped convolution of {group} groups ({cin} → {cout} channels); dense and depthwise ones run")));
        };
        let [oh, ow] = window.output;
        self.push(node, op, vec![(slot, [h, w, cin])], [oh, ow, cout])
    }

    fn conv_transpose(&mut self, node: &NodeProto) -> Result<()> {
        let (slot, [h, w, cin]) = self.image(node, 0)?;
        let weight = self.constant(node, 1, "weight")?;
        let &[wcin, cout, kh, kw] = weight.dims.as_slice() else {
            return Err(self.unsupported(
                node,
                format!(
                    "weights of shape {:?}; 2-D ones ([in, out, kh, kw]) only",
                    weight.dims
                ),
            ));
        };
        if attr_i(node, "group", 1) != 1 {
            return Err(self.unsupported(node, "grouped transposed convolutions"));
        }
        if wcin != cin {
            return Err(self.err(
                node,
                format!("weights for {wcin} input channels on an image of {cin}"),
            ));
        }
        let bias = match self.optional(node, 2) {
            Some(Planned::Constant(b)) => b.floats(),
            Some(Planned::Image { .. }) => {
                return Err(self.unsupported(node, "a bias computed from the image"))
            }
            None => vec![0.0; cout],
        };
        if bias.len() != cout {
            return Err(self.err(
                node,
                format!("a bias of {} values for {cout} output channels", bias.len()),
            ));
        }
        let two = |name: &str, default: usize| -> Result<[usize; 2]> {
            match attr_ints(node, name) {
                None => Ok([default; 2]),
                Some(v) if v.len() == 2 && v.iter().all(|&x| x >= 0) => {
                    Ok([v[0] as usize, v[1] as usize])
                }
                Some(v) => Err(self.unsupported(node, format!("{name} {v:?}"))),
            }
        };
        let stride = two("strides", 1)?;
        let dilation = two("dilations", 1)?;
        let extra = two("output_padding", 0)?;
        if stride.contains(&0) || dilation.contains(&0) {
            return Err(self.unsupported(node, "zero strides or dilations"));
        }
        match attr_s(node, "auto_pad").as_deref() {
            None | Some("NOTSET") | Some("VALID") => {}
            Some(other) => {
                return Err(self.unsupported(node, format!("auto_pad {other} (explicit pads only)")))
            }
        }
        if attr(node, "output_shape").is_some() {
            return Err(self.unsupported(node, "output_shape (give pads and output_padding)"));
        }
        let p = attr_ints(node, "pads").unwrap_or_else(|| vec![0; 4]);
        if p.len() != 4 || p.iter().any(|&x| x < 0) {
            return Err(self.unsupported(node, format!("pads {p:?}")));
        }
        let mut output = [0usize; 2];
        for (a, (&n, &k)) in [h, w].iter().zip(&[kh, kw]).enumerate() {
            let full = stride[a] * (n - 1) + extra[a] + (k - 1) * dilation[a] + 1;
            let cut = p[a] as usize + p[a + 2] as usize;
            if full <= cut {
                return Err(self.err(node, format!("pads {p:?} remove the whole output")));
            }
            output[a] = full - cut;
        }
        let wv = weight.floats();
        let taps = kh * kw;
        // [cin, cout, kh, kw] → rows ci, columns (ky, kx, co).
        let mut matrix = vec![0.0; cin * taps * cout];
        for ci in 0..cin {
            for co in 0..cout {
                for t in 0..taps {
                    matrix[ci * taps * cout + t * cout + co] = wv[(ci * cout + co) * taps + t];
                }
            }
        }
        let weights = TransposedWeights {
            cin,
            cout,
            kernel: [kh, kw],
            stride,
            dilation,
            pad_begin: [p[0] as usize, p[1] as usize],
            matrix,
            bias,
        };
        self.push(
            node,
            Op::Transposed { weights },
            vec![(slot, [h, w, cin])],
            [output[0], output[1], cout],
        )
    }

    fn batch_norm(&mut self, node: &NodeProto) -> Result<()> {
        let (slot, shape) = self.image(node, 0)?;
        let get = |i: usize, what: &str| -> Result<Vec<f32>> {
            Ok(self.constant(node, i, what)?.floats())
        };
        let (gamma, beta, mean, var) = (
            get(1, "scale")?,
            get(2, "bias")?,
            get(3, "mean")?,
            get(4, "variance")?,
        );
        let c = shape[2];
        if [gamma.len(), beta.len(), mean.len(), var.len()] != [c; 4] {
            return Err(self.err(
                node,
                format!(
                    "batch norm parameters for {} channels on an image of {c}",
                    gamma.len()
                ),
            ));
        }
        let eps = f64::from(attr_f(node, "epsilon", 1e-5));
        let scale: Vec<f64> = gamma
            .iter()
            .zip(&var)
            .map(|(&g, &v)| f64::from(g) / (f64::from(v) + eps).sqrt())
            .collect();
        let shift: Vec<f64> = (0..c)
            .map(|k| f64::from(beta[k]) - f64::from(mean[k]) * scale[k])
            .collect();
        if let Some(s) = self.foldable(node, slot) {
            let folded = match &mut self.steps[s].op {
                Op::Dense { weights, .. } => {
                    for (i, v) in weights.matrix.iter_mut().enumerate() {
                        *v = (f64::from(*v) * scale[i % c]) as f32;
                    }
                    Some(&mut weights.bias)
                }
                Op::Depthwise { weights, .. } => {
                    for (i, v) in weights.taps.iter_mut().enumerate() {
                        *v = (f64::from(*v) * scale[i % c]) as f32;
                    }
                    Some(&mut weights.bias)
                }
                Op::Transposed { weights } => {
                    // Columns are (ky, kx, co): the output channel is the column mod c.
                    for (i, v) in weights.matrix.iter_mut().enumerate() {
                        *v = (f64::from(*v) * scale[i % c]) as f32;
                    }
                    Some(&mut weights.bias)
                }
                _ => None,
            };
            if let Some(bias) = folded {
                for (k, b) in bias.iter_mut().enumerate() {
                    *b = (f64::from(*b) * scale[k] + shift[k]) as f32;
                }
                return self.alias(node, slot, shape);
            }
        }
        // Not after a convolution: a per-channel multiply-add, as two steps.
        let scale32: Vec<f32> = scale.iter().map(|&v| v as f32).collect();
        let shift32: Vec<f32> = shift.iter().map(|&v| v as f32).collect();
        self.push(
            node,
            Op::BinaryConstant {
                op: Binary::Mul,
                constant: scale32,
                b_first: false,
            },
            vec![(slot, shape)],
            shape,
        )?;
        let mid = self.slots - 1;
        self.push(
            node,
            Op::BinaryConstant {
                op: Binary::Add,
                constant: shift32,
                b_first: false,
            },
            vec![(mid, shape)],
            shape,
        )
    }

    fn pool(&mut self, node: &NodeProto) -> Result<()> {
        let (slot, [h, w, c]) = self.image(node, 0)?;
        let k = attr_ints(node, "kernel_shape")
            .ok_or_else(|| self.err(node, "a pool without kernel_shape"))?;
        let [kh, kw] = k.as_slice() else {
            return Err(self.unsupported(node, "pools of other than 2-D windows"));
        };
        let window = self.window(node, [h, w], [*kh as usize, *kw as usize])?;
        if window.dilation != [1, 1] {
            return Err(self.unsupported(node, "dilated pools"));
        }
        let kind = if node.op_type == "MaxPool" {
            PoolKind::Max
        } else {
            PoolKind::Average(attr_i(node, "count_include_pad", 0) != 0)
        };
        let [oh, ow] = window.output;
        self.push(
            node,
            Op::Pool { window, kind },
            vec![(slot, [h, w, c])],
            [oh, ow, c],
        )
    }

    fn resize(&mut self, node: &NodeProto) -> Result<()> {
        let (slot, [h, w, c]) = self.image(node, 0)?;
        let read = |i: usize| -> Result<Option<Vec<f32>>> {
            match self.optional(node, i) {
                Some(Planned::Constant(k)) if k.len() > 0 => Ok(Some(k.floats())),
                Some(Planned::Image { .. }) => {
                    Err(self.unsupported(node, format!("input {i} computed from the image")))
                }
                _ => Ok(None),
            }
        };
        let (scales, sizes) = if node.op_type == "Upsample" {
            (
                read(1)?.or_else(|| attr(node, "scales").map(|a| a.floats.clone())),
                None,
            )
        } else if node.input.len() == 2 {
            (read(1)?, None) // opset 10: X, scales
        } else {
            (read(2)?, read(3)?)
        };
        let (out, scale) = match (sizes, scales) {
            (Some(s), _) if s.len() == 4 => {
                if s[0] as usize != 1 || s[1] as usize != c {
                    return Err(self.unsupported(node, "resizing the batch or channel axes"));
                }
                let out = [s[2] as usize, s[3] as usize];
                (out, [out[0] as f32 / h as f32, out[1] as f32 / w as f32])
            }
            (None, Some(s)) if s.len() == 4 => {
                if s[0] != 1.0 || s[1] != 1.0 {
                    return Err(self.unsupported(node, "resizing the batch or channel axes"));
                }
                (
                    [
                        (h as f32 * s[2]).floor() as usize,
                        (w as f32 * s[3]).floor() as usize,
                    ],
                    [s[2], s[3]],
                )
            }
            _ => return Err(self.err(node, "a resize needs 4 scales or 4 sizes")),
        };
        if out.contains(&0) {
            return Err(self.err(node, "a resize to zero size"));
        }
        let mode = attr_s(node, "mode").unwrap_or_else(|| "nearest".into());
        let default_coords = if node.op_type == "Upsample" {
            "asymmetric"
        } else {
            "half_pixel"
        };
        let coords = match attr_s(node, "coordinate_transformation_mode")
            .as_deref()
            .unwrap_or(default_coords)
        {
            "half_pixel" => Coordinates::HalfPixel,
            "pytorch_half_pixel" => Coordinates::PytorchHalfPixel,
            "align_corners" => Coordinates::AlignCorners,
            "asymmetric" => Coordinates::Asymmetric,
            "tf_half_pixel_for_nn" => Coordinates::TfHalfPixelForNn,
            other => {
                return Err(
                    self.unsupported(node, format!("coordinate_transformation_mode {other}"))
                )
            }
        };
        let interpolation = match mode.as_str() {
            "linear" | "bilinear" => Interpolation::Linear,
            "nearest" => Interpolation::Nearest(
                match attr_s(node, "nearest_mode")
                    .as_deref()
                    .unwrap_or("round_prefer_floor")
                {
                    "round_prefer_floor" => NearestMode::RoundPreferFloor,
                    "round_prefer_ceil" => NearestMode::RoundPreferCeil,
                    "floor" => NearestMode::Floor,
                    "ceil" => NearestMode::Ceil,
                    other => return Err(self.unsupported(node, format!("nearest_mode {other}"))),
                },
            ),
            other => return Err(self.unsupported(node, format!("mode {other}"))),
        };
        let ys = kernels::axis_taps(h, out[0], scale[0], coords, interpolation);
        let xs = kernels::axis_taps(w, out[1], scale[1], coords, interpolation);
        self.push(
            node,
            Op::Resize { ys, xs },
            vec![(slot, [h, w, c])],
            [out[0], out[1], c],
        )
    }
}
