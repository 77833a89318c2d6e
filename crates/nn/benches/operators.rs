//! Criterion benches of the engine's operators at the sizes of DeepLabv3-MobileNetV2 at 513×513
//! (the shipped ADE20K model): a deep 1×1 projection in `f32` and in int8, a depthwise 3×3 with
//! dilation 2, and a dense 3×3 of 128 channels by Winograd (padded) against `im2col`.
//!
//! `cargo bench -p pvmap-nn --bench operators`; the CPU and its vector extensions decide which
//! paths run (AVX-512 VNNI, AVX2, portable: `pvmap_core::cpu`).

use criterion::{criterion_group, criterion_main, Criterion};
use pvmap_nn::conv::dense::{conv_dense, DenseWeights};
use pvmap_nn::conv::depthwise::{conv_depthwise, DepthwiseWeights};
use pvmap_nn::conv::int8::QuantisedDense;
use pvmap_nn::{Activation, Image, PaddedConv, Window, Workspace};

/// Deterministic values in [-1, 1).
fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn window(size: [usize; 2], kernel: usize, dilation: usize) -> Window {
    let pad = kernel / 2 * dilation;
    Window {
        kernel: [kernel; 2],
        stride: [1, 1],
        dilation: [dilation; 2],
        pad_begin: [pad; 2],
        input: size,
        output: size,
    }
}

fn pointwise(c: &mut Criterion) {
    // The 65×65 projection 960 → 160 channels (the model's deepest 1×1 layers).
    let (size, cin, cout) = ([65, 65], 960, 160);
    let input = noise(size[0] * size[1] * cin, 1);
    let codes: Vec<i8> = noise(cin * cout, 2)
        .iter()
        .map(|v| (v * 127.0) as i8)
        .collect();
    let matrix: Vec<f32> = codes.iter().map(|&q| f32::from(q) * 0.01).collect();
    let float = DenseWeights {
        cin,
        cout,
        matrix,
        bias: noise(cout, 3),
        quantised: None,
    };
    let int8 = DenseWeights {
        quantised: QuantisedDense::new(cin, cout, &codes, &[0.01]).map(Box::new),
        ..float.clone()
    };
    let w = window(size, 1, 1);
    let mut out = Vec::new();
    c.bench_function("conv1x1_65x65_960to160_f32", |b| {
        b.iter(|| {
            out = conv_dense(
                &input,
                &w,
                &float,
                Activation::Identity,
                std::mem::take(&mut out),
            )
        })
    });
    c.bench_function("conv1x1_65x65_960to160_int8", |b| {
        b.iter(|| {
            out = conv_dense(
                &input,
                &w,
                &int8,
                Activation::Identity,
                std::mem::take(&mut out),
            )
        })
    });
}

fn depthwise(c: &mut Criterion) {
    // The 65×65 atrous depthwise 3×3 of 960 channels, dilation 2.
    let (size, ch) = ([65, 65], 960);
    let input = noise(size[0] * size[1] * ch, 4);
    let weights = DepthwiseWeights {
        channels: ch,
        taps: noise(9 * ch, 5),
        bias: noise(ch, 6),
    };
    let w = window(size, 3, 2);
    let mut out = Vec::new();
    c.bench_function("depthwise3x3_65x65_960_dilation2", |b| {
        b.iter(|| {
            out = conv_depthwise(
                &input,
                &w,
                &weights,
                Activation::Relu,
                std::mem::take(&mut out),
            )
        })
    });
}

fn winograd(c: &mut Criterion) {
    // A dense 3×3 of 128 → 128 channels at 128×128: Winograd on padded images (with the
    // copies an ONNX step makes) against `im2col`.
    let (size, ch) = ([128, 128], 128);
    let input = noise(size[0] * size[1] * ch, 7);
    let oihw = noise(ch * ch * 9, 8);
    let bias = noise(ch, 9);
    let conv = match PaddedConv::new(3, ch, ch, 1, false, &oihw, &bias, None) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    };
    let mut matrix = vec![0.0; 9 * ch * ch];
    for co in 0..ch {
        for ci in 0..ch {
            for t in 0..9 {
                matrix[(t * ch + ci) * ch + co] = oihw[(co * ch + ci) * 9 + t];
            }
        }
    }
    let dense = DenseWeights {
        cin: ch,
        cout: ch,
        matrix,
        bias,
        quantised: None,
    };
    let ws = Workspace::new(pvmap_core::cpu::isa());
    let w = window(size, 3, 1);
    let mut out = Vec::new();
    c.bench_function("conv3x3_128x128_128_winograd_padded", |b| {
        b.iter(|| {
            let x = match Image::from_pixels(&ws, &input, [size[0], size[1], ch], 1) {
                Ok(x) => x,
                Err(e) => panic!("{e}"),
            };
            match conv.forward(&x) {
                Ok(y) => out = y.to_pixels(std::mem::take(&mut out)),
                Err(e) => panic!("{e}"),
            }
        })
    });
    c.bench_function("conv3x3_128x128_128_im2col", |b| {
        b.iter(|| {
            out = conv_dense(
                &input,
                &w,
                &dense,
                Activation::Identity,
                std::mem::take(&mut out),
            )
        })
    });
}

// criterion_group! generates an undocumented function.
#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group!(benches, pointwise, depthwise, winograd);
}
use group::benches;
criterion_main!(benches);
