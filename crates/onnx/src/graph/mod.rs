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

mod planner;
use planner::Planner;

use crate::error::{OnnxError, Result};
use crate::proto::{AttributeProto, ModelProto, NodeProto};
use crate::tensor::{self, Constant};
pub use pvmap_nn::plan::StepTime;
use pvmap_nn::plan::{Peak, Plan, Value};
use pvmap_nn::workspace::{fit, BufferPool};
use pvmap_nn::{NnError, Workspace};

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

/// What a plan is made for: the input's `[h, w]` and the values asked for besides the output.
/// A plan's input size, the values asked for besides the output, and whether the output itself
/// is left out ([`OnnxModel::run_values`]).
type PlanKey = ([usize; 2], Vec<String>, bool);

/// One input size's plan and the memory a forward of it holds at its peak.
#[derive(Debug)]
struct Compiled {
    plan: Plan,
    peak: Peak,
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
    /// Plans by input size and the values asked for besides the output.
    plans: Mutex<HashMap<PlanKey, Arc<Compiled>>>,
    /// Whether dense convolutions with int8 weights run integer arithmetic (`crate::int8`).
    int8: bool,
    /// The most bytes a forward may hold (`u64::MAX`: no limit); see
    /// [`OnnxModel::set_memory_limit`].
    memory_limit: std::sync::atomic::AtomicU64,
    /// Image buffers kept between forwards (see [`OnnxModel::recycle`]).
    pool: BufferPool,
    /// The padded images of [`PaddedConv`] steps (their own pool and the instruction set).
    workspace: Arc<Workspace>,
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
            int8: false,
            memory_limit: std::sync::atomic::AtomicU64::new(default_memory_limit()),
            pool: BufferPool::new(POOL_BUFFERS),
            workspace: Workspace::new(pvmap_core::cpu::isa()),
        })
    }

    /// The model with dense convolutions whose weights are int8 codes (`DequantizeLinear`
    /// with zero point 0) run in integer arithmetic (`on`), or in `f32` on the dequantised
    /// weights (the default, which gives onnxruntime's results): the activations are quantised
    /// per pixel on the fly, as TFLite's hybrid kernels do, to the widest codes whose sums
    /// cannot overflow `i32` (≥ 13 bits), and summed exactly.
    pub fn with_int8_arithmetic(mut self, on: bool) -> Self {
        if self.int8 != on {
            self.int8 = on;
            if let Ok(mut plans) = self.plans.lock() {
                plans.clear();
            }
        }
        self
    }

    /// Limits the memory a forward may hold (its activations, scratch and weights, known from
    /// the plan before anything is allocated): planning for a size that needs more fails with
    /// [`OnnxError::Memory`]. `None` removes the limit. The default is half this machine's
    /// memory ([`pvmap_core::cpu::total_memory_bytes`]; none where it cannot be read).
    pub fn set_memory_limit(&self, limit_bytes: Option<u64>) {
        self.memory_limit.store(
            limit_bytes.unwrap_or(u64::MAX),
            std::sync::atomic::Ordering::Relaxed,
        );
    }

    /// The memory limit ([`OnnxModel::set_memory_limit`]).
    pub fn memory_limit(&self) -> Option<u64> {
        let limit = self.memory_limit.load(std::sync::atomic::Ordering::Relaxed);
        (limit != u64::MAX).then_some(limit)
    }

    /// The bytes a forward at `size` holds at its peak: activations alive at once, the
    /// convolutions' scratch and the weights (the plan's count; checked against the limit).
    pub fn peak_memory(&self, size: [usize; 2]) -> Result<u64> {
        Ok(self.plan(size)?.peak.bytes)
    }

    /// Whether integer arithmetic is on ([`OnnxModel::with_int8_arithmetic`]).
    pub fn int8_arithmetic(&self) -> bool {
        self.int8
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
        let compiled = self.plan(size)?;
        compiled
            .plan
            .outputs
            .first()
            .map(|o| o.1)
            .ok_or_else(|| self.no_output())
    }

    /// Runs the model on an `h × w × c` channel-last image (`size = [h, w]`).
    pub fn run(&self, image: &[f32], size: [usize; 2]) -> Result<Scores> {
        self.run_timed(image, size, None)
    }

    /// [`OnnxModel::run`], also returning the image values named `names` (node outputs, e.g.
    /// a decoder's features for a head of one's own), each `h × w × c` channel-last, in order.
    /// A value asked for is never fused with its reader, so it is the node's own output. A name
    /// that is no value of the graph, or a constant, is an error naming it.
    pub fn run_with_values(
        &self,
        image: &[f32],
        size: [usize; 2],
        names: &[&str],
    ) -> Result<(Scores, Vec<Scores>)> {
        let names: Vec<String> = names.iter().map(|n| n.to_string()).collect();
        let mut all = self.run_planned(image, size, &names, None)?.into_iter();
        let scores = all.next().ok_or_else(|| self.no_output())?;
        Ok((scores, all.collect()))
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
        times: Option<&mut Vec<StepTime>>,
    ) -> Result<Scores> {
        self.run_planned(image, size, &[], times)?
            .into_iter()
            .next()
            .ok_or_else(|| self.no_output())
    }

    /// The output and then the `extra` values of one forward.
    fn run_planned(
        &self,
        image: &[f32],
        size: [usize; 2],
        extra: &[String],
        times: Option<&mut Vec<StepTime>>,
    ) -> Result<Vec<Scores>> {
        self.run_plan(self.plan_with(size, extra, false)?, image, size, times)
    }

    /// Only the image values named `names` (node outputs, e.g. a decoder's features and
    /// logits for a head of one's own), each `h × w × c` channel-last, in order: the steps that
    /// lead only to the model's output (a final resize to the input size, say) are not run. A
    /// name that is no value of the graph, or a constant, is an error naming it.
    pub fn run_values(
        &self,
        image: &[f32],
        size: [usize; 2],
        names: &[&str],
    ) -> Result<Vec<Scores>> {
        let names: Vec<String> = names.iter().map(|n| n.to_string()).collect();
        self.run_plan(self.plan_with(size, &names, true)?, image, size, None)
    }

    fn run_plan(
        &self,
        plan: Arc<Compiled>,
        image: &[f32],
        size: [usize; 2],
        times: Option<&mut Vec<StepTime>>,
    ) -> Result<Vec<Scores>> {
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
        let mut first = fit(self.take_buffer(image.len()), image.len());
        first.copy_from_slice(image);
        let outputs = plan
            .plan
            .run(Value::Pixels(first), &self.pool, &self.workspace, times)
            .map_err(|e| self.engine_error(e))?;
        if outputs.len() != plan.plan.outputs.len() {
            return Err(self.no_output());
        }
        Ok(outputs
            .into_iter()
            .zip(&plan.plan.outputs)
            .map(|(v, &(_, [height, width, channels]))| Scores {
                height,
                width,
                channels,
                data: v.into_pixels(&self.pool),
            })
            .collect())
    }

    fn no_output(&self) -> OnnxError {
        OnnxError::Graph {
            path: self.path.clone(),
            node: self.output.clone(),
            message: "the output was never computed".into(),
        }
    }

    /// The engine's error as the model's, naming the node.
    fn engine_error(&self, e: NnError) -> OnnxError {
        match e {
            NnError::Step { node, message } => OnnxError::Graph {
                path: self.path.clone(),
                node,
                message,
            },
            other => OnnxError::Input(format!("{}: {other}", self.path.display())),
        }
    }

    /// A buffer for `len` values by the pool's rule ([`pvmap_nn::workspace`]), else a new
    /// one; its contents are unspecified.
    fn take_buffer(&self, len: usize) -> Vec<f32> {
        self.pool.take(len)
    }

    /// Gives a buffer back to the pool for later forwards (at most [`POOL_BUFFERS`], the
    /// largest kept).
    pub fn recycle(&self, buffer: Vec<f32>) {
        self.pool.give(buffer);
    }

    /// Bytes held by the buffer pools between forwards (the images' and the padded images'
    /// of Winograd steps).
    pub fn held_bytes(&self) -> usize {
        self.pool.held_bytes() + self.workspace.pool.held_bytes()
    }

    fn plan(&self, size: [usize; 2]) -> Result<Arc<Compiled>> {
        self.plan_with(size, &[], false)
    }

    fn plan_with(
        &self,
        size: [usize; 2],
        extra: &[String],
        values_only: bool,
    ) -> Result<Arc<Compiled>> {
        let key = (size, extra.to_vec(), values_only);
        if let Ok(plans) = self.plans.lock() {
            if let Some(p) = plans.get(&key) {
                let p = Arc::clone(p);
                drop(plans);
                self.check_memory(&p, size)?;
                return Ok(p);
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
        let plan = Planner::new(self, size, extra).run(values_only)?;
        let peak = plan.peak_memory(POOL_BUFFERS);
        let plan = Arc::new(Compiled { plan, peak });
        self.check_memory(&plan, size)?;
        if let Ok(mut plans) = self.plans.lock() {
            plans.insert(key, Arc::clone(&plan));
        }
        Ok(plan)
    }

    /// Refuses a plan whose peak exceeds the limit, naming the node at the peak.
    fn check_memory(&self, plan: &Compiled, size: [usize; 2]) -> Result<()> {
        let Some(limit) = self.memory_limit() else {
            return Ok(());
        };
        if plan.peak.bytes <= limit {
            return Ok(());
        }
        let step = plan.peak.step.and_then(|i| plan.plan.steps.get(i));
        Err(OnnxError::Memory {
            path: self.path.clone(),
            width: size[1],
            height: size[0],
            node: step.map_or_else(|| self.input.clone(), |s| s.node.clone()),
            shape: step.map_or([size[0], size[1], 0], |s| s.output_shape),
            needed: plan.peak.bytes,
            limit,
        })
    }
}

/// Half this machine's memory, or no limit where it cannot be read.
fn default_memory_limit() -> u64 {
    pvmap_core::cpu::total_memory_bytes().map_or(u64::MAX, |b| b / 2)
}
