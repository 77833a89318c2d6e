//! One step's run over the slots: the layout conversions a step's inputs need, the operator,
//! its activation, and the slots it frees.

use std::sync::Arc;

use super::*;

/// One step's run over the slots.
pub(super) struct Executor<'a> {
    pub(super) step: &'a Step,
    pub(super) frees: &'a [usize],
    pub(super) pool: &'a BufferPool,
    pub(super) ws: &'a Arc<Workspace>,
}

impl Executor<'_> {
    fn missing(&self) -> NnError {
        at(
            self.step,
            "an input was freed before it was read (engine defect)",
        )
    }

    /// Makes slot `s` hold pixels (a padded image is copied out once, in the slot).
    fn make_pixels(&self, slots: &mut [Option<Value>], s: usize) -> Result<(), NnError> {
        match slots[s].take().ok_or_else(|| self.missing())? {
            Value::Padded(image) => {
                let v = image.to_pixels(self.pool.take(image.h * image.w * image.c));
                slots[s] = Some(Value::Pixels(v));
            }
            pixels => slots[s] = Some(pixels),
        }
        Ok(())
    }

    /// Makes slot `s` hold a padded image of padding at least `pad` (of `[h, w, c]` `shape`).
    fn make_padded(
        &self,
        slots: &mut [Option<Value>],
        s: usize,
        shape: [usize; 3],
        pad: usize,
    ) -> Result<(), NnError> {
        let v = slots[s].take().ok_or_else(|| self.missing())?;
        slots[s] = Some(Value::Padded(match v {
            Value::Pixels(p) => {
                let image =
                    Image::from_pixels(self.ws, &p, shape, pad).map_err(|e| at(self.step, e));
                self.pool.give(p);
                image?
            }
            Value::Padded(image) if image.pad >= pad => image,
            Value::Padded(image) => image.repad(pad),
        }));
        Ok(())
    }

    fn pixels<'s>(&self, slots: &'s [Option<Value>], i: usize) -> Result<&'s [f32], NnError> {
        match slots[self.step.inputs[i]].as_ref() {
            Some(Value::Pixels(v)) => Ok(v),
            _ => Err(self.missing()),
        }
    }

    fn padded<'s>(&self, slots: &'s [Option<Value>], i: usize) -> Result<&'s Image, NnError> {
        match slots[self.step.inputs[i]].as_ref() {
            Some(Value::Padded(image)) => Ok(image),
            _ => Err(self.missing()),
        }
    }

    /// Whether the first input may be moved out of its slot (this step is its last reader
    /// and reads it once).
    fn may_take_first(&self) -> bool {
        let s = self.step.inputs[0];
        self.frees.contains(&s) && self.step.inputs.iter().filter(|&&i| i == s).count() == 1
    }

    /// The first input's pixels, owned: moved out of its slot where allowed, else copied.
    fn owned_pixels(&self, slots: &mut [Option<Value>]) -> Result<Vec<f32>, NnError> {
        let s = self.step.inputs[0];
        if self.may_take_first() {
            return match slots[s].take() {
                Some(Value::Pixels(v)) => Ok(v),
                _ => Err(self.missing()),
            };
        }
        let src = self.pixels(slots, 0)?;
        let mut v = self.pool.take(src.len());
        v.copy_from_slice(src);
        Ok(v)
    }

    pub(super) fn run(&self, slots: &mut [Option<Value>]) -> Result<Value, NnError> {
        let step = self.step;
        let act = step.activation;
        if step.op.is_padded() {
            return self.run_padded(slots);
        }
        for &s in &step.inputs {
            self.make_pixels(slots, s)?;
        }
        let [oh, ow, oc] = step.output_shape;
        // Operators that write a fresh output take it here; in-place ones give it back.
        let fresh = || self.pool.take(oh * ow * oc);
        let mut v = match &step.op {
            Op::Dense { window, weights } => {
                return Ok(Value::Pixels(dense::conv_dense(
                    self.pixels(slots, 0)?,
                    window,
                    weights,
                    act,
                    fresh(),
                )))
            }
            Op::Depthwise { window, weights } => {
                return Ok(Value::Pixels(depthwise::conv_depthwise(
                    self.pixels(slots, 0)?,
                    window,
                    weights,
                    act,
                    fresh(),
                )))
            }
            Op::Transposed { weights } => {
                let [h, w, _] = step.input_shapes[0];
                return Ok(Value::Pixels(transposed::conv_transpose(
                    self.pixels(slots, 0)?,
                    [h, w],
                    [oh, ow],
                    weights,
                    act,
                    fresh(),
                )));
            }
            Op::Softmax => {
                let mut a = self.owned_pixels(slots)?;
                if !pvmap_semantics::softmax::softmax_pixels(&mut a, oc) {
                    return Err(at(step, "Softmax of non-finite scores (NaN or infinite)"));
                }
                a
            }
            Op::GlobalAverage => {
                pooling::global_average(self.pixels(slots, 0)?, step.input_shapes[0][2])
            }
            Op::Pool { window, kind } => {
                let c = step.input_shapes[0][2];
                pooling::pool(self.pixels(slots, 0)?, c, window, *kind, fresh())
            }
            Op::Resize { ys, xs } => {
                let [h, w, c] = step.input_shapes[0];
                resize::resize(self.pixels(slots, 0)?, c, [h, w], ys, xs, fresh())
            }
            Op::Concat => {
                let mut parts = Vec::with_capacity(step.inputs.len());
                for (i, shape) in step.input_shapes.iter().enumerate() {
                    parts.push((self.pixels(slots, i)?, shape[2]));
                }
                elementwise::concat_channels(&parts, oh * ow, fresh())
            }
            Op::BinaryConstant {
                op,
                constant,
                b_first,
            } => {
                let mut a = self.owned_pixels(slots)?;
                elementwise::binary(&mut a, constant, *op, *b_first, act);
                return Ok(Value::Pixels(a));
            }
            Op::BinaryImages { op, b_first } => {
                let mut a = self.owned_pixels(slots)?;
                elementwise::binary(&mut a, self.pixels(slots, 1)?, *op, *b_first, act);
                return Ok(Value::Pixels(a));
            }
            Op::Activation => self.owned_pixels(slots)?,
            Op::Padded { .. } | Op::MaxPool2 { .. } | Op::MaxPool3 | Op::AddRelu => {
                return Err(at(step, "a padded operator on pixels (engine defect)"))
            }
        };
        elementwise::activate(&mut v, act);
        Ok(Value::Pixels(v))
    }

    fn run_padded(&self, slots: &mut [Option<Value>]) -> Result<Value, NnError> {
        let step = self.step;
        let first = step.inputs[0];
        let shape = step.input_shapes[0];
        let out = match &step.op {
            Op::Padded { conv, .. } => {
                self.make_padded(slots, first, shape, conv.kernel / 2)?;
                conv.forward(self.padded(slots, 0)?)
                    .map_err(|e| at(step, e))?
            }
            Op::MaxPool2 { pad } => {
                self.make_padded(slots, first, shape, 0)?;
                self.padded(slots, 0)?.max_pool(*pad)
            }
            Op::MaxPool3 => {
                self.make_padded(slots, first, shape, 0)?;
                self.padded(slots, 0)?.max_pool3()
            }
            Op::AddRelu => {
                let second = *step.inputs.get(1).ok_or_else(|| self.missing())?;
                self.make_padded(slots, first, shape, 0)?;
                let pad = self.padded(slots, 0)?.pad;
                self.make_padded(slots, second, step.input_shapes[1], pad)?;
                if self.padded(slots, 1)?.pad != pad {
                    let wider = self.padded(slots, 1)?.pad;
                    self.make_padded(slots, first, shape, wider)?;
                }
                let a = if self.may_take_first() {
                    match slots[first].take() {
                        Some(Value::Padded(image)) => image,
                        _ => return Err(self.missing()),
                    }
                } else {
                    self.padded(slots, 0)?.clone()
                };
                a.add_relu(self.padded(slots, 1)?)
                    .map_err(|e| at(step, e))?
            }
            _ => return Err(at(step, "a flat operator on padded images (engine defect)")),
        };
        let act = step.activation;
        if act == Activation::Identity {
            return Ok(Value::Padded(out));
        }
        if act.apply(0.0) == 0.0 {
            let mut out = out;
            elementwise::activate(&mut out.data, act);
            return Ok(Value::Padded(out));
        }
        let mut v = out.to_pixels(self.pool.take(out.h * out.w * out.c));
        elementwise::activate(&mut v, act);
        Ok(Value::Pixels(v))
    }
}
