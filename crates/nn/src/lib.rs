//! pvmap-nn: pvmap's one CPU inference engine. The ONNX planner (`pvmap-onnx`) and the
//! Pixel-Voxel network's compiled form (`pvmap-pvnet`'s `infer`) both lay their layers out
//! for these operators, so a kernel written or sped up here serves every network.
//!
//! | module | what |
//! |---|---|
//! | [`gemm`](fn@gemm) | the one GEMM (faer's), the upper vector state cleared after it |
//! | [`workspace`] | the buffer pool and its one rule; a network's [`Workspace`] (pool + instruction set) |
//! | [`padded`] | padded channel-last images ([`Image`]), pools and residual sums on them |
//! | [`conv`] | convolutions: dense (`im2col`), int8, depthwise, transposed, padded row-GEMM, Winograd |
//! | [`batch_norm`] | eval-mode batch norm and its fold into the layer before it (the one fold) |
//! | [`activation`] | activations fused into operators |
//! | [`pooling`], [`resize`], [`elementwise`] | pools, resizes (ONNX's modes, half-pixel bilinear of score maps), concat and binary operators |
//! | [`window`] | where a convolution or pool reads |
//! | [`plan`] | a network as steps over slots, planned once per input size, and the one executor (`run`, profiled or not) |
//!
//! **Conventions.** Images are one batch, channel-last: `h × w × c` values, the channels of a
//! pixel together (ONNX's NCHW is converted at planning); score maps handed between stages of
//! the Pixel-Voxel network are channel-major planes `c × h × w`, as burn's. Sizes are
//! `[h, w]` (rows first). Every operator writes every value of its output, so output buffers
//! come from the pool with stale contents. Vector code follows `pvmap_core::cpu`'s one policy:
//! an instruction set is detected once, and a copy compiled for one runs only where it is.
//! Float results agree across instruction sets to rounding (FMA where the CPU has it); the
//! int8 path's are exact and bit-identical on every path.
//!
//! ```
//! use pvmap_nn::{conv::dense, Activation, Window};
//! // A 1×1 convolution of a 2×2 image of 2 channels to 1 channel: out = x0 + 2·x1 + 0.5.
//! let window = Window { kernel: [1, 1], stride: [1, 1], dilation: [1, 1], pad_begin: [0, 0],
//!                       input: [2, 2], output: [2, 2] };
//! let weights = dense::DenseWeights { cin: 2, cout: 1, matrix: vec![1.0, 2.0], bias: vec![0.5],
//!                                     quantised: None };
//! let image = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0];
//! let out = dense::conv_dense(&image, &window, &weights, Activation::Identity, Vec::new());
//! assert_eq!(out, vec![1.5, 2.5, 3.5, 6.5]);
//! ```

#![deny(missing_docs)]

pub mod activation;
pub mod batch_norm;
pub mod conv;
pub mod elementwise;
mod error;
mod gemm;
pub mod padded;
pub mod plan;
pub mod pooling;
pub mod resize;
pub mod window;
pub mod workspace;

pub use activation::Activation;
pub use batch_norm::BatchNorm;
pub use conv::padded::PaddedConv;
pub use error::NnError;
pub use gemm::gemm;
pub use padded::Image;
pub use pvmap_core::cpu::Isa;
pub use window::Window;
pub use workspace::{BufferPool, Workspace};
