//! A CPU inference engine for trained networks: [`CpuPixelNet`], [`CpuVoxelNet`] and
//! [`CpuPvNet`], compiled once from the burn modules and run on plain `f32` buffers.
//!
//! burn's CPU backend runs each layer as its own tensor operation (im2col, GEMM, batch norm,
//! ReLU, each through fresh buffers). For inference the layers can be compiled into something
//! leaner, with the same arithmetic up to floating-point rounding:
//!
//! - **Batch norm folded** into the convolution before it (eval-mode statistics):
//!   `w' = w·γ/√(σ²+ε)`, `b' = (b − μ)·γ/√(σ²+ε) + β`, computed in `f64`.
//! - **Images channel-last and padded** (`(h + 2p + 1) × (w + 2p) × c`, zero borders, one spare
//!   row). A `k×k` convolution is then `k` GEMMs on [faer]'s kernels, one per kernel row `dy`:
//!   the `k` taps of a kernel row read `k` consecutive pixels, which in this layout are one
//!   contiguous run of `k·c` values, so the GEMM's left side is the padded image itself viewed
//!   with a row stride of `c` and `k·c` columns — no im2col copy. The output is computed over
//!   the padded width and lands, shifted by `p` rows and `p` columns, exactly in the next
//!   layer's padded layout; the `2p` wrapped columns fall on the border and are zeroed.
//! - **Cache blocking**: the output is cut into blocks of rows, each accumulated over its `k`
//!   GEMMs, given its bias and ReLU while in cache, one block per thread (rayon).
//! - **Winograd convolutions** where the channels come in multiples of 8: `F(4×4, 3×3)` when 4
//!   divides the image's rows and columns, else `F(2×2, k×k)` when 2 does (the 5×5 context
//!   stack), else the direct path above. `F(4×4, 3×3)` needs 36 multiplies per 16 outputs and
//!   input channel against the direct 144 (4× fewer); `F(2×2, 5×5)` 36 per 4 against 100. The
//!   tiles' products over input channels are `n²` GEMMs (`n = m + k − 1`); the transforms run
//!   on one vector of channels at a time (module `winograd`), in bands of tile rows (one per
//!   task) cut into blocks of tiles, or for few tiles in one pass with every step parallel.
//!   The transformed weights of a variant are made on its first use. Winograd
//!   trades exactness for speed only in rounding: on PixelNet-VGG16 at 512×512 the engine and
//!   PyTorch differ by at most 6e-5 on scores up to 20 (burn's forward: 4e-5).
//! - **VoxelNet's global feature factored out**: the first head layer sees `[local; global]`
//!   with `global` the same for every point, so `W·[l; g] + b = W_l·l + (W_g·g + b)`; the
//!   second term is computed once per cloud, which removes about 60 % of VoxelNet's
//!   multiply-adds at the paper's widths.
//!
//! - **Kernels chosen at run time** ([`Kernels`]): the transforms are compiled for AVX-512,
//!   AVX2 + FMA and baseline x86-64, and the best the CPU reports runs (the release build
//!   targets baseline x86-64, whose SSE would otherwise be all they get); faer's GEMMs make
//!   the same choice themselves. After each GEMM the upper vector state is cleared
//!   ([`pvmap_core::cpu::clear_upper_vector_state`]): faer's x86 kernels return without
//!   `vzeroupper`, and on Intel CPUs all later SSE code on that thread then runs many times
//!   slower.
//! - **Buffers reused** (module `workspace`): every image of a forward comes from its
//!   network's pool and goes back to it when dropped, with only its border cleared (the
//!   producers write every interior value), so no layer faults in and zeroes fresh pages.
//!
//! Scores come out channel-major (`classes × h × w`), as burn's `[1, classes, h, w]`. Every
//! trunk compiles: VGG-16 and the small trunk, and the ResNets (their stride-2 convolutions as
//! one GEMM per output row and kernel row over the input viewed with a row stride of `2·c`,
//! the residual sum and ReLU in one pass). The tests compare
//! every network with burn's forward on the same weights.

use burn::module::Param;
use burn::tensor::Tensor;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::net::{FusionStage, PvNet, SkipLevel, POINT_STRIDES, WIRING};
use crate::{PvNetError, Result};

mod conv;
mod fusion;
mod image;
mod kernels;
mod pixelnet;
mod voxelnet;
mod winograd;
mod workspace;

use conv::{norm_affine, Conv};
use fusion::CpuFusion;
pub(crate) use image::bilinear_axis;
use image::{add_into, resize_planes, Image};
pub use kernels::Kernels;
pub use pixelnet::{CpuPixelNet, CpuPixelScores};
pub use voxelnet::CpuVoxelNet;
use winograd::{Winograd, LANES};
use workspace::Workspace;

fn values<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| PvNetError::Config(format!("reading {what}: {e:?}")))
}

fn param<const D: usize>(p: &Param<Tensor<D>>, what: &str) -> Result<Vec<f32>> {
    values(p.val(), what)
}

/// `dst (+)= lhs · rhs` on faer's GEMM, then this thread's (or, for a parallel call, every
/// pool thread's) upper vector state cleared: faer's x86 micro-kernels return without
/// `vzeroupper`, which on Intel CPUs slows all later plain-Rust (SSE) code on the thread by
/// several times ([`pvmap_core::cpu::clear_upper_vector_state`]).
fn gemm(dst: MatMut<'_, f32>, accum: Accum, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>, par: Par) {
    matmul(dst, accum, lhs, rhs, 1.0f32, par);
    if matches!(par, Par::Seq) {
        pvmap_core::cpu::clear_upper_vector_state();
    } else {
        pvmap_core::cpu::clear_upper_vector_state_everywhere();
    }
}

/// The whole Pixel-Voxel network compiled for the CPU engine.
#[derive(Debug, Clone)]
pub struct CpuPvNet {
    /// PixelNet.
    pub pixel: CpuPixelNet,
    /// VoxelNet.
    pub voxel: CpuVoxelNet,
    fuse16: CpuFusion,
    fuse8: CpuFusion,
    fuse4: CpuFusion,
}

/// One point sampling for [`CpuPvNet::forward`]: `6 × n` points, `n` flags, the grid.
#[derive(Debug, Clone, Copy)]
pub struct CpuCloud<'a> {
    /// `6 × n` channel-major (x, y, z, R, G, B).
    pub points: &'a [f32],
    /// `n`: 1 where the grid cell has a point.
    pub valid: &'a [f32],
    /// Rows and columns of the grid (`n` = rows · columns).
    pub grid: [usize; 2],
}

impl CpuPvNet {
    /// Compiles a Pixel-Voxel network.
    pub fn compile(net: &PvNet) -> Result<Self> {
        let pixel = CpuPixelNet::compile(&net.pixel)?;
        let voxel = CpuVoxelNet::compile(&net.voxel)?;
        if pixel.classes() != voxel.classes() {
            return Err(PvNetError::Config(format!(
                "PixelNet scores {} classes and VoxelNet {}",
                pixel.classes(),
                voxel.classes()
            )));
        }
        Ok(Self {
            pixel,
            voxel,
            fuse16: CpuFusion::compile(&net.fuse16)?,
            fuse8: CpuFusion::compile(&net.fuse8)?,
            fuse4: CpuFusion::compile(&net.fuse4)?,
        })
    }

    /// The fusion stack of a stage of [`WIRING`].
    fn stack(&self, stage: &FusionStage) -> &CpuFusion {
        match stage.skip {
            SkipLevel::Pool4 => &self.fuse16,
            SkipLevel::Pool3 => &self.fuse8,
            SkipLevel::Pool2 => &self.fuse4,
        }
    }

    /// The kernels PixelNet's engine runs on ([`CpuPixelNet::kernels`]).
    pub fn kernels(&self) -> Kernels {
        self.pixel.kernels()
    }

    /// The same network on other kernels ([`CpuPixelNet::with_kernels`]); VoxelNet and
    /// the fusion are faer's GEMMs only, which choose their own.
    pub fn with_kernels(mut self, kernels: Kernels) -> Result<Self> {
        self.pixel = self.pixel.with_kernels(kernels)?;
        Ok(self)
    }

    /// [`PvNet::forward`] for one frame: `classes × h × w` scores.
    ///
    /// # Shapes
    /// - `rgb`: `3 × h × w`; `clouds`: the samplings at strides 4, 8 and 16
    pub fn forward(
        &self,
        rgb: &[f32],
        size: [usize; 2],
        clouds: [CpuCloud<'_>; 3],
        branch: crate::Branch,
    ) -> Result<Vec<f32>> {
        let c = self.pixel.classes();
        let [h, w] = size;
        for (cloud, stride) in clouds.iter().zip(POINT_STRIDES) {
            let [gh, gw] = cloud.grid;
            if gh * gw != cloud.valid.len() || gh == 0 || gw == 0 {
                return Err(PvNetError::Input(format!(
                    "a {gh}x{gw} point grid (stride {stride}) with {} flags",
                    cloud.valid.len()
                )));
            }
        }
        let voxel = |cloud: &CpuCloud<'_>| self.voxel.point_scores(cloud.points, cloud.valid);
        match branch {
            crate::Branch::Pixel => self.pixel.forward(rgb, size),
            crate::Branch::Voxel => {
                let v = voxel(&clouds[0])?;
                Ok(resize_planes(&v, c, clouds[0].grid, size))
            }
            crate::Branch::Fused => {
                let s = self.pixel.scores(rgb, size)?;
                let (mut coarse, mut coarse_size) = s.context.clone();
                for stage in WIRING {
                    let (skip, at) = s.skip(stage.skip);
                    let cloud = &clouds[stage.cloud];
                    let up = resize_planes(&coarse, c, coarse_size, *at);
                    let v = resize_planes(&voxel(cloud)?, c, cloud.grid, *at);
                    coarse = self
                        .stack(&stage)
                        .forward(&[&up, skip, &v], c, at[0] * at[1])?;
                    coarse_size = *at;
                }
                Ok(resize_planes(&coarse, c, coarse_size, [h, w]))
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A deterministic pseudo-random value in [-1, 1).
    fn noise(i: usize, seed: usize) -> f32 {
        let x = (i as u64 ^ (seed as u64) << 32).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        ((x >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }

    fn conv(k: usize, cin: usize, cout: usize, relu: bool, seed: usize, stride: usize) -> Conv {
        let folded: Vec<f32> = (0..cout * cin * k * k)
            .map(|i| 0.3 * noise(i, seed))
            .collect();
        let rows = (0..k)
            .map(|dy| {
                let mut m = vec![0.0f32; k * cin * cout];
                for dx in 0..k {
                    for ci in 0..cin {
                        for co in 0..cout {
                            m[(dx * cin + ci) * cout + co] =
                                folded[((co * cin + ci) * k + dy) * k + dx];
                        }
                    }
                }
                m
            })
            .collect();
        Conv {
            kernel: k,
            cin,
            cout,
            rows,
            bias: (0..cout).map(|i| noise(i, seed + 1)).collect(),
            relu,
            stride,
            winograd: Default::default(),
        }
    }

    /// The convolution by its definition, on the unpadded image.
    fn reference(c: &Conv, x: &Image) -> Vec<f32> {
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
        let supported = Kernels::supported();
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
        let ws = Workspace::new(Kernels::detect());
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
}
