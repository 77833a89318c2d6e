//! The planner's operators that lay out weights or windows: convolution (dense by `im2col` or
//! Winograd, depthwise, int8), transposed convolution, batch norm folded into the convolution
//! before it, and the window arithmetic they share.

use super::super::{attr, attr_f, attr_i, attr_ints, attr_s, Planned};
use super::Planner;
use crate::error::Result;
use crate::proto::NodeProto;
use pvmap_nn::conv::dense::DenseWeights;
use pvmap_nn::conv::depthwise::DepthwiseWeights;
use pvmap_nn::conv::int8::{self, QuantisedDense};
use pvmap_nn::conv::transposed::TransposedWeights;
use pvmap_nn::elementwise::Binary;
use pvmap_nn::plan::Op;
use pvmap_nn::{BatchNorm, PaddedConv, Window};

/// The fewest input and output channels for which a dense "same" convolution runs on the
/// engine's padded images by Winograd's transforms instead of by `im2col`: with fewer the
/// transforms and the copies into and out of the padded layout cost more than they save.
/// Measured on a 3×3 + 5×5 pair at 128×128 (AMD Zen 5, 2 threads, Winograd at 128² against
/// `im2col` at 127²): 8–32 channels 1.2–1.4× slower, 64 channels 0.85×, 128 channels 0.72×.
const WINOGRAD_MIN_CHANNELS: usize = 64;

impl Planner<'_> {
    pub(super) fn window(
        &self,
        node: &NodeProto,
        input: [usize; 2],
        kernel: [usize; 2],
    ) -> Result<Window> {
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

    pub(super) fn conv(&mut self, node: &NodeProto) -> Result<()> {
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
            // The int8 codes in the same order, where the weights are int8 and the model runs
            // integer arithmetic.
            let quantised = self
                .model
                .int8_arithmetic()
                .then_some(())
                .filter(|_| int8::pays(taps * cin, cout))
                .and_then(|_| node.input.get(1).and_then(|n| self.quantised.get(n)))
                .and_then(|(codes, scale)| {
                    let mut q = vec![0i8; taps * cin * cout];
                    for co in 0..cout {
                        for ci in 0..cin {
                            for t in 0..taps {
                                q[(t * cin + ci) * cout + co] = codes[(co * cin + ci) * taps + t];
                            }
                        }
                    }
                    QuantisedDense::new(taps * cin, cout, &q, scale).map(Box::new)
                });
            let k = kh;
            let same = kh == kw
                && k % 2 == 1
                && k > 1
                && window.stride == [1, 1]
                && window.dilation == [1, 1]
                && window.pad_begin == [k / 2; 2]
                && window.output == [h, w];
            let padded = (quantised.is_none() && same && cin.min(cout) >= WINOGRAD_MIN_CHANNELS)
                .then(|| PaddedConv::new(k, cin, cout, 1, false, &wv, &bias, None).ok())
                .flatten()
                .filter(|conv| conv.runs_winograd(h, w));
            match padded {
                Some(conv) => Op::Padded {
                    conv: std::sync::Arc::new(conv),
                    size: [h, w],
                },
                None => Op::Dense {
                    window,
                    weights: DenseWeights {
                        cin,
                        cout,
                        matrix,
                        bias,
                        quantised,
                    },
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

    pub(super) fn conv_transpose(&mut self, node: &NodeProto) -> Result<()> {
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

    pub(super) fn batch_norm(&mut self, node: &NodeProto) -> Result<()> {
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
        let norm = BatchNorm::new(&gamma, &beta, &mean, &var, eps)
            .map_err(|e| self.err(node, e.to_string()))?;
        if let Some(s) = self.foldable(node, slot) {
            let folded = match &mut self.steps[s].op {
                Op::Dense { weights, .. } => {
                    if let Some(q) = &mut weights.quantised {
                        q.scale_columns(|k| norm.scale[k]);
                    }
                    Some(norm.fold(&mut weights.matrix, &mut weights.bias))
                }
                Op::Depthwise { weights, .. } => {
                    Some(norm.fold(&mut weights.taps, &mut weights.bias))
                }
                // Columns are (ky, kx, co): the output channel is the column mod c.
                Op::Transposed { weights } => {
                    Some(norm.fold(&mut weights.matrix, &mut weights.bias))
                }
                Op::Padded { conv, .. } => Some(std::sync::Arc::make_mut(conv).fold(&norm)),
                _ => None,
            };
            if let Some(done) = folded {
                done.map_err(|e| self.err(node, e.to_string()))?;
                return self.alias(node, slot, shape);
            }
        }
        let (scale, shift) = (&norm.scale, &norm.shift);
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
}
