//! Convolutions, one file a kind:
//!
//! | file | what |
//! |---|---|
//! | `dense.rs` | dense (`group = 1`) convolutions of unpadded images: `im2col` blocks and one GEMM each, any kernel, stride, dilation and padding |
//! | `int8.rs` | the same on int8 weights in integer arithmetic (activations quantised per pixel on the fly) |
//! | `depthwise.rs` | depthwise convolutions, per output row, tap by tap |
//! | `transposed.rs` | transposed convolutions: one GEMM, then a gather per output pixel |
//! | `padded.rs` | `k×k` "same" convolutions of padded images as `k` GEMMs over the image itself, stride 1 or 2 |
//! | `winograd.rs` | the padded convolutions by Winograd's `F(4×4, 3×3)` and `F(2×2, k×k)` |

pub mod dense;
pub mod depthwise;
pub mod int8;
pub mod padded;
pub mod transposed;
mod winograd;

#[cfg(test)]
mod tests;
