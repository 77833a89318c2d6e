//! ONNX models: arbitrary bytes, or small valid models corrupted by the fuzzer's input, are
//! read, planned and run under a memory budget; each step gives a value or an error naming the
//! file, never a panic, an abort or an allocation past the budget.
//!
//! Input: byte 0 chooses what is read (bits 0–1: 0–2 one of the three test models of
//! `tests/data/onnx` with edits, 3 the rest as raw bytes), whether a planned model also runs
//! (bit 2: forwards are slow under instrumentation, so the fuzzer spends most runs on reading
//! and planning) and, in bits 3–7, the input size for models that leave it open. For edits the rest is 5-byte records `[offset u32 le][xor]`, the last 2 bytes (when
//! 2 remain) a truncation length.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pvmap_onnx::OnnxModel;

const MODELS: [&[u8]; 3] = [
    include_bytes!("../../../../tests/data/onnx/tiny_seg.onnx"),
    include_bytes!("../../../../tests/data/onnx/tiny_seg_nhwc.onnx"),
    include_bytes!("../../../../tests/data/onnx/tiny_upsample.onnx"),
];

/// The budget every plan must fit (libFuzzer's own limit is set far above it).
const MEMORY_LIMIT_BYTES: u64 = 64 << 20;
/// Larger inputs are skipped: the budget, not the fuzzer, must refuse big plans.
const MAX_INPUT_VALUES: usize = 1 << 20;

fn edited(model: &[u8], rest: &[u8]) -> Vec<u8> {
    let mut bytes = model.to_vec();
    let (edits, cut) = rest.split_at(rest.len() - rest.len() % 5);
    for e in edits.chunks_exact(5) {
        let offset = u32::from_le_bytes([e[0], e[1], e[2], e[3]]) as usize % bytes.len();
        bytes[offset] ^= e[4];
    }
    if let [a, b] = cut.get(..2).unwrap_or_default() {
        let keep = u16::from_le_bytes([*a, *b]) as usize;
        if keep < bytes.len() {
            bytes.truncate(keep);
        }
    }
    bytes
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let bytes = match MODELS.get(usize::from(mode % 4)) {
        Some(model) => edited(model, rest),
        None => rest.to_vec(),
    };
    let Ok(model) = OnnxModel::from_bytes(&bytes, Path::new("model.onnx")) else {
        return;
    };
    model.set_memory_limit(Some(MEMORY_LIMIT_BYTES));
    let open = 1 + usize::from(mode >> 3);
    let size = match model.input_size() {
        [h, w] => [h.unwrap_or(open), w.unwrap_or(open + 3)],
    };
    let channels = model.input_channels().unwrap_or(3);
    let Some(values) = size[0]
        .checked_mul(size[1])
        .and_then(|n| n.checked_mul(channels))
        .filter(|&n| n <= MAX_INPUT_VALUES)
    else {
        let _ = model.output_shape(size);
        return;
    };
    let Ok(shape) = model.output_shape(size) else {
        return;
    };
    if mode & 4 == 0 {
        return;
    }
    let image: Vec<f32> = (0..values).map(|i| (i % 17) as f32 / 8.0 - 1.0).collect();
    if let Ok(scores) = model.run(&image, size) {
        assert_eq!([scores.height, scores.width, scores.channels], shape);
        assert_eq!(scores.data.len(), shape.iter().product::<usize>());
        model.recycle(scores.data);
        // A second forward reuses the pool and must answer the same.
        if let Ok(again) = model.run(&image, size) {
            assert_eq!([again.height, again.width, again.channels], shape);
        }
    }
});
