//! Every convolution path against the textbook definition, on every instruction set this
//! CPU has; pools, residual sums and resizes by hand.

#![allow(clippy::unwrap_used)]

use crate::conv::padded::PaddedConv;
use crate::resize::resize_planes;
use crate::{Image, Isa, Workspace};

/// A deterministic pseudo-random value in [-1, 1).
fn noise(i: usize, seed: usize) -> f32 {
    let x = (i as u64 ^ (seed as u64) << 32).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    ((x >> 40) as f32 / (1u64 << 23) as f32) - 1.0
}

fn conv(k: usize, cin: usize, cout: usize, relu: bool, seed: usize, stride: usize) -> PaddedConv {
    let weights: Vec<f32> = (0..cout * cin * k * k)
        .map(|i| 0.3 * noise(i, seed))
        .collect();
    let bias: Vec<f32> = (0..cout).map(|i| noise(i, seed + 1)).collect();
    PaddedConv::new(k, cin, cout, stride, relu, &weights, &bias, None).unwrap()
}

/// The convolution by its definition, on the unpadded image.
fn reference(c: &PaddedConv, x: &Image) -> Vec<f32> {
    let (h, w, k, half) = (
        x.h as isize,
        x.w as isize,
        c.kernel,
        (c.kernel / 2) as isize,
    );
    let s = c.stride as isize;
    let (oh, ow) = (x.h / c.stride, x.w / c.stride);
    let mut out = vec![0.0f32; c.cout * oh * ow];
    for co in 0..c.cout {
        for y in 0..oh as isize {
            for xx in 0..ow as isize {
                let mut acc = f64::from(c.bias[co]);
                for ci in 0..c.cin {
                    for dy in 0..k {
                        for dx in 0..k {
                            let sy = s * y + dy as isize - half;
                            let sx = s * xx + dx as isize - half;
                            if sy < 0 || sx < 0 || sy >= h || sx >= w {
                                continue;
                            }
                            let v = x.data[x.at(sy as usize, sx as usize) + ci];
                            let wt = c.rows[dy][(dx * c.cin + ci) * c.cout + co];
                            acc += f64::from(v) * f64::from(wt);
                        }
                    }
                }
                let v = acc as f32;
                out[(co * oh + y as usize) * ow + xx as usize] =
                    if c.relu { v.max(0.0) } else { v };
            }
        }
    }
    out
}

fn has_non_zero_border(y: &Image) -> bool {
    let wp = y.padded_width();
    y.data.chunks_exact(y.c).enumerate().any(|(p, v)| {
        let (row, col) = (p / wp, p % wp);
        let inside = (y.pad..y.pad + y.h).contains(&row) && (y.pad..y.pad + y.w).contains(&col);
        !inside && v.iter().any(|&v| v != 0.0)
    })
}

#[test]
fn every_convolution_path_equals_the_definition() {
    // Expect: direct, F(4x4,3x3), F(2x2,3x3), F(2x2,5x5) and stride-2 convolutions, on
    // images padded more than they need, in both execution modes and on every kernel
    // choice this CPU supports, equal the textbook sum to 1e-4; borders stay zero.
    let cases = [
        // (k, cin, cout, h, w, pad, stride): 12x20 takes F(4,3), 6x10 F(2,3), 5x7 the
        // direct path.
        (3, 8, 16, 12, 20, 1, 1),
        (3, 16, 8, 6, 10, 2, 1),
        (3, 8, 8, 5, 7, 1, 1),
        (5, 8, 16, 6, 8, 2, 1),
        (5, 8, 8, 5, 5, 3, 1),
        (1, 8, 5, 6, 10, 1, 1),
        (3, 3, 8, 8, 8, 1, 1),
        // Channels in 16s: the 16-lane AVX-512 transforms.
        (3, 16, 32, 12, 20, 1, 1),
        (5, 16, 16, 6, 8, 2, 1),
        // Many tile rows: the band mode of the Winograd path and the blocked direct path.
        (3, 8, 8, 200, 96, 1, 1),
        (3, 16, 16, 200, 96, 1, 1),
        // Stride 2: a ResNet stem, a down-sampling 3x3 and a 1x1 shortcut.
        (7, 3, 8, 16, 12, 3, 2),
        (3, 8, 16, 12, 20, 1, 2),
        (1, 8, 16, 10, 6, 1, 2),
    ];
    let supported = Isa::supported();
    println!("kernels tested here: {supported:?}");
    for kernels in supported {
        // One workspace for all cases: buffers are reused from case to case.
        let ws = Workspace::new(kernels);
        for (i, &(k, cin, cout, h, w, pad, stride)) in cases.iter().enumerate() {
            let c = conv(k, cin, cout, i % 2 == 0, i, stride);
            let planes: Vec<f32> = (0..cin * h * w).map(|j| noise(j, 100 + i)).collect();
            let x = Image::from_planes(&ws, &planes, cin, h, w, pad);
            let y = c.forward(&x).unwrap();
            assert_eq!([y.h, y.w], [h / stride, w / stride], "case {i}");
            let expected = reference(&c, &x);
            let diff = max_diff(&y.to_planes(), &expected);
            assert!(diff < 1e-4, "{kernels} case {i}: max diff {diff}");
            assert!(
                !has_non_zero_border(&y),
                "{kernels} case {i}: a non-zero border"
            );
            if stride == 1 {
                let diff = max_diff(&c.forward_direct(&x).to_planes(), &expected);
                assert!(diff < 1e-4, "{kernels} case {i} (direct): max diff {diff}");
            }
        }
    }
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

#[test]
fn strided_max_pool_and_residual_sum_by_hand() {
    // Expect: the 3x3 stride-2 pool (padding 1) of a 4x4 ramp takes each window's largest
    // value; relu(a + b) of two images keeps zero borders.
    let planes: Vec<f32> = (0..16).map(|v| v as f32).collect();
    let ws = Workspace::new(Isa::detect());
    let x = Image::from_planes(&ws, &planes, 1, 4, 4, 1);
    let pooled = x.max_pool3();
    // Windows centred on (0,0), (0,2), (2,0), (2,2): rows/cols -1..1 and 1..3.
    assert_eq!(pooled.to_planes(), vec![5.0, 7.0, 13.0, 15.0]);
    assert!(!has_non_zero_border(&pooled));
    let neg = Image::from_planes(
        &ws,
        &planes.iter().map(|v| -2.0 * v).collect::<Vec<_>>(),
        1,
        4,
        4,
        1,
    );
    let sum = x.clone().add_relu(&neg).unwrap();
    assert!(sum.to_planes().iter().all(|&v| v == 0.0));
    let sum = x.clone().add_relu(&x).unwrap().to_planes();
    assert_eq!(sum, planes.iter().map(|v| 2.0 * v).collect::<Vec<_>>());
    assert!(x.add_relu(&pooled).is_err());
}

#[test]
fn resize_matches_half_pixel_bilinear_by_hand() {
    // Expect: 2 -> 4 columns gives PyTorch's align_corners=false values [a, .75a+.25b,
    // .25a+.75b, b]; 2x2 -> 4x4 is that along both axes (the outer product of the axis
    // weights); the same size is a copy.
    let out = resize_planes(&[1.0, 5.0], 1, [1, 2], [1, 4]);
    assert_eq!(out, vec![1.0, 2.0, 4.0, 5.0]);
    let grid = [1.0, 5.0, 9.0, 17.0];
    let out = resize_planes(&grid, 1, [2, 2], [4, 4]);
    let axis = [[1.0, 0.0], [0.75, 0.25], [0.25, 0.75], [0.0, 1.0]];
    for (y, wy) in axis.iter().enumerate() {
        for (x, wx) in axis.iter().enumerate() {
            let expected: f32 = (0..2)
                .flat_map(|i| (0..2).map(move |j| wy[i] * wx[j] * grid[i * 2 + j]))
                .sum();
            assert!((out[y * 4 + x] - expected).abs() < 1e-6, "({y}, {x})");
        }
    }
    assert_eq!(
        resize_planes(&[1.0, 5.0], 1, [1, 2], [1, 2]),
        vec![1.0, 5.0]
    );
}

/// A depthwise convolution with a kernel taller than 16 rows sums every row: a 17×1 kernel
/// of ones over a column ramp gives the sum of 17 consecutive rows.
#[test]
fn tall_depthwise_kernels_use_every_row() {
    use crate::conv::depthwise::{conv_depthwise, DepthwiseWeights};
    use crate::{Activation, Window};
    let (h, w) = (20, 3);
    let input: Vec<f32> = (0..h * w).map(|i| (i / w) as f32).collect();
    let window = Window {
        kernel: [17, 1],
        stride: [1, 1],
        dilation: [1, 1],
        pad_begin: [0, 0],
        input: [h, w],
        output: [h - 16, w],
    };
    let weights = DepthwiseWeights {
        channels: 1,
        taps: vec![1.0; 17],
        bias: vec![0.5],
    };
    let out = conv_depthwise(&input, &window, &weights, Activation::Identity, Vec::new());
    for (i, &v) in out.iter().enumerate() {
        let top = (i / w) as f32;
        let expected: f32 = (0..17).map(|k| top + k as f32).sum::<f32>() + 0.5;
        assert_eq!(v, expected, "output {i}");
    }
}

/// Depthwise convolutions equal their definition to the bit (the bias, then the taps inside
/// the image by rows and columns, in `f32`), on the register-blocked interior and the
/// per-pixel border alike: strides, dilations, asymmetric padding, channels with and without
/// a partial block, rows narrower than a block.
#[test]
fn depthwise_convolutions_equal_the_definition_bit_for_bit() {
    use crate::conv::depthwise::{conv_depthwise, DepthwiseWeights};
    use crate::{Activation, Window};
    // (h, w, c, kernel, stride, dilation, pad_begin, output)
    let cases = [
        (13, 17, 16, [3, 3], [1, 1], [1, 1], [1, 1], [13, 17]),
        (13, 17, 40, [3, 3], [2, 2], [1, 1], [1, 1], [7, 9]),
        (20, 23, 32, [3, 3], [1, 1], [2, 2], [2, 2], [20, 23]),
        (9, 30, 48, [5, 5], [1, 1], [1, 1], [2, 2], [9, 30]),
        (6, 3, 16, [3, 3], [1, 1], [1, 1], [1, 1], [6, 3]),
        (8, 11, 24, [3, 1], [1, 1], [4, 1], [4, 0], [8, 11]),
        (10, 12, 7, [3, 3], [1, 1], [1, 1], [0, 0], [8, 10]),
    ];
    for (i, &(h, w, c, kernel, stride, dilation, pad_begin, output)) in cases.iter().enumerate() {
        let window = Window {
            kernel,
            stride,
            dilation,
            pad_begin,
            input: [h, w],
            output,
        };
        let taps: Vec<f32> = (0..kernel[0] * kernel[1] * c)
            .map(|j| noise(j, 300 + i))
            .collect();
        let bias: Vec<f32> = (0..c).map(|j| noise(j, 400 + i)).collect();
        let input: Vec<f32> = (0..h * w * c).map(|j| noise(j, 500 + i)).collect();
        let weights = DepthwiseWeights {
            channels: c,
            taps: taps.clone(),
            bias: bias.clone(),
        };
        let act = if i % 2 == 0 {
            Activation::Relu
        } else {
            Activation::Clip(-0.5, 0.5)
        };
        let got = conv_depthwise(&input, &window, &weights, act, vec![7.0; 3]);
        let mut expected = vec![0.0f32; output[0] * output[1] * c];
        for oy in 0..output[0] {
            for ox in 0..output[1] {
                for k in 0..c {
                    let mut v = bias[k];
                    for dy in 0..kernel[0] {
                        let iy =
                            (oy * stride[0] + dy * dilation[0]) as isize - pad_begin[0] as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        for dx in 0..kernel[1] {
                            let ix = (ox * stride[1] + dx * dilation[1]) as isize
                                - pad_begin[1] as isize;
                            if ix < 0 || ix >= w as isize {
                                continue;
                            }
                            let s = input[((iy as usize) * w + ix as usize) * c + k];
                            v += s * taps[(dy * kernel[1] + dx) * c + k];
                        }
                    }
                    expected[(oy * output[1] + ox) * c + k] = act.apply(v);
                }
            }
        }
        assert_eq!(got, expected, "case {i}");
    }
}
