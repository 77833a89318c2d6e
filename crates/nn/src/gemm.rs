//! The one GEMM every operator runs: faer's, with the upper vector state cleared after it.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// `dst = lhs · rhs` ([`Accum::Replace`]) or `dst += lhs · rhs` ([`Accum::Add`]) on faer's
/// GEMM, then this thread's (or, for a parallel call, every pool thread's) upper vector state
/// cleared: faer's x86 micro-kernels return without `vzeroupper`, which on Intel CPUs slows all
/// later plain-Rust (SSE) code on the thread by several times
/// ([`pvmap_core::cpu::clear_upper_vector_state`]).
///
/// ```
/// use faer::{Accum, MatMut, MatRef, Par};
/// let (a, b) = ([1.0f32, 2.0, 3.0, 4.0], [1.0f32, 0.0, 0.0, 1.0]);
/// let mut c = [0.0f32; 4];
/// pvmap_nn::gemm(
///     MatMut::from_row_major_slice_mut(&mut c, 2, 2),
///     Accum::Replace,
///     MatRef::from_row_major_slice(&a, 2, 2),
///     MatRef::from_row_major_slice(&b, 2, 2),
///     Par::Seq,
/// );
/// assert_eq!(c, a);
/// ```
pub fn gemm(
    dst: MatMut<'_, f32>,
    accum: Accum,
    lhs: MatRef<'_, f32>,
    rhs: MatRef<'_, f32>,
    par: Par,
) {
    matmul(dst, accum, lhs, rhs, 1.0f32, par);
    if matches!(par, Par::Seq) {
        pvmap_core::cpu::clear_upper_vector_state();
    } else {
        pvmap_core::cpu::clear_upper_vector_state_everywhere();
    }
}
