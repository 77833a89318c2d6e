//! The Hessian's block pattern of a pose graph, in a fill-reducing elimination order.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::amd;
use faer::sparse::{SymbolicSparseColMat, SymbolicSparseColMatRef};
use nalgebra::Matrix6;

use crate::error::{Result, SlamError};

use super::Edge;

/// The Hessian's block pattern, in elimination order: an upper-triangular CSC pattern with one
/// dense 6×6 block per joined pair of variables (21 stored entries per diagonal block).
///
/// The fill-reducing ordering is faer's approximate minimum degree on the *block* graph (one
/// node per variable), expanded to the six columns of each; the scalar matrix is built directly
/// in that order, so each numeric factorisation reads it as it is (no permutation, no
/// argsort), and the symbolic analysis works on a 36× smaller graph.
pub(super) struct BlockPattern {
    /// The scalar pattern, columns and rows in elimination order.
    pub(super) symbolic: SymbolicSparseColMat<usize>,
    /// Elimination position of each variable.
    pub(super) position: Vec<usize>,
    /// For the variable at position `p`: its joined variables at earlier positions,
    /// ascending, are `lower[lower_start[p]..lower_start[p + 1]]`.
    pub(super) lower_start: Vec<usize>,
    pub(super) lower: Vec<usize>,
    /// Value indices of the diagonal entries (for the damping).
    pub(super) diagonal: Vec<usize>,
}

impl BlockPattern {
    /// The pattern of the free variables joined by `edges` (`var[node]`: the node's variable,
    /// `usize::MAX` when fixed), `n_vars` of them.
    pub(super) fn new(edges: &[Edge], var: &[usize], n_vars: usize) -> Result<Self> {
        // Block adjacency, both directions, no diagonal.
        let mut pairs: Vec<(usize, usize)> = Vec::with_capacity(2 * edges.len());
        for e in edges {
            let (a, b) = (var[e.from], var[e.to]);
            if a != usize::MAX && b != usize::MAX && a != b {
                pairs.push((a, b));
                pairs.push((b, a));
            }
        }
        pairs.sort_unstable();
        pairs.dedup();
        // Sorted by (a, b), both directions: column a's rows b arrive in ascending order.
        let mut col_ptr = vec![0usize; n_vars + 1];
        for &(a, _) in &pairs {
            col_ptr[a + 1] += 1;
        }
        for v in 0..n_vars {
            col_ptr[v + 1] += col_ptr[v];
        }
        let row_idx: Vec<usize> = pairs.iter().map(|&(_, b)| b).collect();
        let graph = SymbolicSparseColMatRef::new_checked(n_vars, n_vars, &col_ptr, None, &row_idx);
        let mut order = vec![0usize; n_vars];
        let mut order_inv = vec![0usize; n_vars];
        let mut mem = MemBuffer::new(amd::order_scratch::<usize>(n_vars, row_idx.len()));
        amd::order(
            &mut order,
            &mut order_inv,
            graph,
            amd::Control::default(),
            MemStack::new(&mut mem),
        )
        .map_err(|e| SlamError::Solver(format!("ordering: {e:?}")))?;
        // order[k]: the variable eliminated k-th.
        let mut position = vec![0usize; n_vars];
        for (k, &v) in order.iter().enumerate() {
            position[v] = k;
        }
        // Earlier-positioned neighbours of each position.
        let mut lower_start = vec![0usize; n_vars + 1];
        let mut lower = Vec::with_capacity(pairs.len() / 2);
        for (p, &v) in order.iter().enumerate() {
            let start = lower.len();
            for &a in &row_idx[col_ptr[v]..col_ptr[v + 1]] {
                if position[a] < p {
                    lower.push(position[a]);
                }
            }
            lower[start..].sort_unstable();
            lower_start[p + 1] = lower.len();
        }
        // The scalar upper pattern: column 6p + c holds the six rows of each earlier joined
        // block, then rows 6p..=6p + c of the diagonal block.
        let dim = 6 * n_vars;
        let mut s_col_ptr = Vec::with_capacity(dim + 1);
        let mut s_row_idx = Vec::with_capacity(36 * lower.len() + 21 * n_vars);
        let mut diagonal = Vec::with_capacity(dim);
        s_col_ptr.push(0usize);
        for p in 0..n_vars {
            for c in 0..6 {
                for &q in &lower[lower_start[p]..lower_start[p + 1]] {
                    s_row_idx.extend((0..6).map(|r| 6 * q + r));
                }
                s_row_idx.extend((0..=c).map(|r| 6 * p + r));
                diagonal.push(s_row_idx.len() - 1);
                s_col_ptr.push(s_row_idx.len());
            }
        }
        let symbolic = SymbolicSparseColMat::new_checked(dim, dim, s_col_ptr, None, s_row_idx);
        Ok(Self {
            symbolic,
            position,
            lower_start,
            lower,
            diagonal,
        })
    }

    /// `−gradient` (variable order) in elimination order: the right-hand side whose solution
    /// is the step.
    pub(super) fn descent_rhs(&self, gradient: &[f64]) -> faer::Mat<f64> {
        let mut rhs = faer::Mat::<f64>::zeros(gradient.len(), 1);
        for (v, &p) in self.position.iter().enumerate() {
            for k in 0..6 {
                rhs[(6 * p + k, 0)] = -gradient[6 * v + k];
            }
        }
        rhs
    }

    /// `gradientᵀ step`, the gradient in variable order, the step in elimination order.
    pub(super) fn dot_in_order(&self, gradient: &[f64], step: &faer::Mat<f64>) -> f64 {
        let mut dot = 0.0;
        for (v, &p) in self.position.iter().enumerate() {
            for k in 0..6 {
                dot += gradient[6 * v + k] * step[(6 * p + k, 0)];
            }
        }
        dot
    }

    /// Stored entries.
    pub(super) fn len(&self) -> usize {
        self.symbolic.row_idx().len()
    }

    /// Adds the Hessian block `H_ab` (rows of variable `a`, columns of `b`) into `values`.
    pub(super) fn add(&self, values: &mut [f64], a: usize, b: usize, block: &Matrix6<f64>) {
        let (pa, pb) = (self.position[a], self.position[b]);
        let col_ptr = self.symbolic.col_ptr();
        if pa == pb {
            for c in 0..6 {
                let base = col_ptr[6 * pa + c + 1] - (c + 1);
                for r in 0..=c {
                    values[base + r] += block[(r, c)];
                }
            }
            return;
        }
        // Stored as (earlier, later): the block itself when a comes first, else its transpose.
        let (q, p, transpose) = if pa < pb {
            (pa, pb, false)
        } else {
            (pb, pa, true)
        };
        let lower = &self.lower[self.lower_start[p]..self.lower_start[p + 1]];
        let Ok(j) = lower.binary_search(&q) else {
            return;
        };
        for c in 0..6 {
            let base = col_ptr[6 * p + c] + 6 * j;
            for r in 0..6 {
                values[base + r] += if transpose {
                    block[(c, r)]
                } else {
                    block[(r, c)]
                };
            }
        }
    }
}
