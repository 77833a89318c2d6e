//! The planner: one input size's plan worked out node by node (shapes, constant folding,
//! step layout; see the module documentation of [`crate::graph`]).

use std::collections::HashMap;

use super::{attr_f, attr_i, attr_ints, node_name, OnnxModel, Planned, SUPPORTED_OPERATORS};
use crate::error::{OnnxError, Result};
use crate::proto::NodeProto;
use crate::tensor::{self, Constant, Values};
use pvmap_nn::plan::{Op, Plan, Step};
use pvmap_nn::Activation;

mod convolution;
mod ops;

/// Works out one input size's plan.
pub(super) struct Planner<'a> {
    model: &'a OnnxModel,
    values: HashMap<String, Planned>,
    steps: Vec<Step>,
    slots: usize,
    /// Readers of each value name left to plan (graph output counts as one).
    readers: HashMap<String, usize>,
    /// The step producing each slot.
    producer: HashMap<usize, usize>,
    /// Values that `DequantizeLinear` made from int8 codes with zero point 0: the codes and
    /// their scale (one, or one per index of the first axis), for integer arithmetic.
    quantised: HashMap<String, (Vec<i8>, Vec<f32>)>,
    /// The input's `[h, w]`.
    size: [usize; 2],
    /// Values asked for besides the graph's output ([`OnnxModel::run_with_values`]).
    extra: &'a [String],
}

impl<'a> Planner<'a> {
    pub(super) fn new(model: &'a OnnxModel, size: [usize; 2], extra: &'a [String]) -> Self {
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
        // The graph's output and each value asked for count as a reader, so nothing is folded
        // into them (a folded activation would overwrite the value asked for).
        for name in std::iter::once(&model.output).chain(extra) {
            *readers.entry(name.clone()).or_default() += 1;
        }
        Self {
            model,
            values,
            steps: Vec::new(),
            slots: 1,
            readers,
            producer: HashMap::new(),
            quantised: HashMap::new(),
            size,
            extra,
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

    /// The plan of the whole graph: its output, then the values asked for; with `values_only`
    /// the values alone, and only the steps they need.
    pub(super) fn run(mut self, values_only: bool) -> Result<Plan> {
        let model = self.model;
        for node in &model.nodes {
            self.node(node)?;
        }
        let mut outputs = Vec::with_capacity(1 + self.extra.len());
        let wanted = std::iter::once(&model.output)
            .filter(|_| !values_only)
            .chain(self.extra);
        for name in wanted {
            match self.values.get(name) {
                Some(Planned::Image { slot, .. }) => outputs.push(*slot),
                found => {
                    return Err(OnnxError::Graph {
                        path: model.path.clone(),
                        node: name.clone(),
                        message: match found {
                            Some(_) => "a constant, not an image computed from the input".into(),
                            None => "no value of the graph has this name".into(),
                        },
                    })
                }
            }
        }
        if values_only {
            // Backwards from the values: a step stays if it writes a slot something kept
            // reads (every writer of such a slot, to be safe), and then its inputs are needed.
            let mut needed: std::collections::HashSet<usize> = outputs.iter().copied().collect();
            let mut keep = vec![false; self.steps.len()];
            for (i, step) in self.steps.iter().enumerate().rev() {
                if needed.contains(&step.output) {
                    keep[i] = true;
                    needed.extend(step.inputs.iter().copied());
                }
            }
            let mut kept = keep.iter();
            self.steps.retain(|_| kept.next().copied().unwrap_or(true));
        }
        let channels = model.input_channels.unwrap_or(3);
        let [h, w] = self.size;
        Plan::new([h, w, channels], self.steps, self.slots, &outputs).map_err(|e| {
            OnnxError::Graph {
                path: model.path.clone(),
                node: model.output.clone(),
                message: e.to_string(),
            }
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
                // int8 codes with zero point 0 and a scale for all or per first axis: kept
                // for integer arithmetic (`crate::int8`).
                if let Values::I64(codes) = &x.values {
                    let first_axis = matches!(axis, 0) || x.dims.len() == 1;
                    let per =
                        scale.len() == 1 || (first_axis && x.dims.first() == Some(&scale.len()));
                    let codes: Option<Vec<i8>> =
                        codes.iter().map(|&v| i8::try_from(v).ok()).collect();
                    if let (Some(codes), true, true) = (codes, per, zero.iter().all(|&z| z == 0.0))
                    {
                        if let Some(name) = node.output.first() {
                            self.quantised.insert(name.clone(), (codes, scale.clone()));
                        }
                    }
                }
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
}
