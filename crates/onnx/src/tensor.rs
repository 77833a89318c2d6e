//! Constant tensors read from ONNX initializers and `Constant` nodes.

use crate::proto::{data_type, TensorProto};

/// A constant's values: floats (weights, scales) or integers (shapes, indices, int8 weights).
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Values {
    /// `FLOAT`, `FLOAT16` and `DOUBLE` tensors, as `f32`.
    F32(Vec<f32>),
    /// Integer and boolean tensors, as `i64`.
    I64(Vec<i64>),
}

/// A constant tensor: its dimensions (outermost first) and values.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Constant {
    pub dims: Vec<usize>,
    pub values: Values,
}

impl Constant {
    pub fn len(&self) -> usize {
        match &self.values {
            Values::F32(v) => v.len(),
            Values::I64(v) => v.len(),
        }
    }

    /// The values as floats (integers converted).
    pub fn floats(&self) -> Vec<f32> {
        match &self.values {
            Values::F32(v) => v.clone(),
            Values::I64(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }

    /// The values as integers, where they are integers.
    pub fn ints(&self) -> Option<&[i64]> {
        match &self.values {
            Values::I64(v) => Some(v),
            Values::F32(_) => None,
        }
    }

    pub fn scalar_f32(&self) -> Option<f32> {
        (self.len() == 1).then(|| self.floats()[0])
    }
}

fn chunks<const N: usize>(raw: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
    raw.chunks_exact(N).map(|c| {
        let mut a = [0u8; N];
        a.copy_from_slice(c);
        a
    })
}

/// Reads a tensor; `Err` says what is wrong with it.
pub(crate) fn read(t: &TensorProto) -> Result<Constant, String> {
    if t.data_location == 1 {
        return Err("its data is in an external file, which pvmap does not read (save the model with its weights inside)".into());
    }
    let dims: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("dimension {d} is negative")))
        .collect::<Result<_, _>>()?;
    let count: usize = dims.iter().product();
    let raw = &t.raw_data;
    let values = match t.data_type {
        data_type::FLOAT if !raw.is_empty() => {
            Values::F32(chunks::<4>(raw).map(f32::from_le_bytes).collect())
        }
        data_type::FLOAT => Values::F32(t.float_data.clone()),
        data_type::DOUBLE if !raw.is_empty() => {
            Values::F32(chunks::<8>(raw).map(|b| f64::from_le_bytes(b) as f32).collect())
        }
        data_type::DOUBLE => Values::F32(t.double_data.iter().map(|&x| x as f32).collect()),
        data_type::FLOAT16 if !raw.is_empty() => Values::F32(
            chunks::<2>(raw)
                .map(|b| half::f16::from_le_bytes(b).to_f32())
                .collect(),
        ),
        data_type::FLOAT16 => Values::F32(
            t.int32_data
                .iter()
                .map(|&b| half::f16::from_bits(b as u16).to_f32())
                .collect(),
        ),
        data_type::INT64 if !raw.is_empty() => {
            Values::I64(chunks::<8>(raw).map(i64::from_le_bytes).collect())
        }
        data_type::INT64 => Values::I64(t.int64_data.clone()),
        data_type::INT32 if !raw.is_empty() => {
            Values::I64(chunks::<4>(raw).map(|b| i64::from(i32::from_le_bytes(b))).collect())
        }
        data_type::INT8 if !raw.is_empty() => {
            Values::I64(raw.iter().map(|&b| i64::from(b as i8)).collect())
        }
        data_type::UINT8 if !raw.is_empty() => Values::I64(raw.iter().map(|&b| i64::from(b)).collect()),
        data_type::INT32 | data_type::INT8 | data_type::UINT8 => {
            Values::I64(t.int32_data.iter().map(|&x| i64::from(x)).collect())
        }
        other => return Err(format!("element type {other} is not read (float, float16, double, int8, uint8, int32, int64 are)")),
    };
    let c = Constant { dims, values };
    if c.len() != count {
        return Err(format!(
            "dimensions {:?} need {count} values but the tensor holds {}",
            c.dims,
            c.len()
        ));
    }
    Ok(c)
}
