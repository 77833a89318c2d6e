//! The planner's operators that lay out no weights: concat, elementwise (with a constant
//! operand folded in), pools, resize. Convolutions are in [`super::convolution`].

use super::super::{attr, attr_i, attr_ints, attr_s, Planned};
use super::Planner;
use crate::error::Result;
use crate::proto::NodeProto;
use crate::tensor::{Constant, Values};
use pvmap_nn::elementwise::Binary;
use pvmap_nn::plan::Op;
use pvmap_nn::pooling::PoolKind;
use pvmap_nn::resize::{self, Coordinates, Interpolation, NearestMode};

impl Planner<'_> {
    pub(super) fn concat(&mut self, node: &NodeProto) -> Result<()> {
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

    pub(super) fn binary(&mut self, node: &NodeProto) -> Result<()> {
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

    pub(super) fn binary_constant(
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

    pub(super) fn pool(&mut self, node: &NodeProto) -> Result<()> {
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

    pub(super) fn resize(&mut self, node: &NodeProto) -> Result<()> {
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
        let ys = resize::axis_taps(h, out[0], scale[0], coords, interpolation);
        let xs = resize::axis_taps(w, out[1], scale[1], coords, interpolation);
        self.push(
            node,
            Op::Resize { ys, xs },
            vec![(slot, [h, w, c])],
            [out[0], out[1], c],
        )
    }
}
