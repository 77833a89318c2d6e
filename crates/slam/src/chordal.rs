//! Chordal initialisation of a pose graph: rotations first, then translations.
//!
//! 1. **Rotations.** Each edge says `R_j = R_i · Z_ij^R`. Relaxing `R` to any 3×3 matrix makes
//!    that linear: minimise `Σ ‖R_i Z_ij^R − R_j‖²_F` (the chordal distance) with the fixed
//!    nodes' rotations held, a sparse least-squares problem in 9 unknowns per node, then
//!    project each solution onto SO(3) (nearest rotation by SVD).
//! 2. **Translations.** With rotations known, `t_j − t_i = R_i t_ij` is linear in the
//!    translations: a sparse least-squares problem in 3 unknowns per node.
//!
//! Both normal-equation systems are sparse and positive definite once a node is fixed, and are
//! solved with faer's sparse Cholesky. Edges are weighted equally here; Levenberg–Marquardt refines
//! with the full information afterwards. Local solvers started from this estimate avoid the
//! poor minima odometry chains lead them into (Carlone et al., ICRA 2015).

use faer::prelude::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::Side;
use nalgebra::{Matrix3, Translation3, UnitQuaternion, Vector3};

use crate::error::{Result, SlamError};
use crate::pose_graph::PoseGraph;

/// Replaces the free nodes' poses by the chordal estimate. The graph's fixed nodes (node 0 if
/// none is fixed) anchor it.
pub fn chordal_initialize(graph: &mut PoseGraph) -> Result<()> {
    let n = graph.poses.len();
    let mut fixed = graph.fixed.clone();
    if !fixed.iter().any(|&f| f) {
        if let Some(f) = fixed.first_mut() {
            *f = true;
        }
    }
    let mut var = vec![usize::MAX; n];
    let mut free = 0;
    for i in 0..n {
        if !fixed[i] {
            var[i] = free;
            free += 1;
        }
    }
    if free == 0 {
        return Ok(());
    }
    let between: Vec<(usize, usize)> = graph
        .edges
        .iter()
        .filter(|e| var[e.from] != usize::MAX && var[e.to] != usize::MAX)
        .map(|e| (var[e.from], var[e.to]))
        .collect();

    // Rotations. Row r of R_i, as a column x_i, gives the edge term ‖Zᵀ x_i − x_j‖²; the
    // normal equations are the same 3n × 3n system for the three rows: diagonal blocks
    // degree·I, off-diagonal blocks −Z_ij at (i, j) (and −Z_ijᵀ at (j, i)); edges to fixed
    // nodes move their known rows to the right-hand side.
    let project = |m: &Matrix3<f64>| -> Matrix3<f64> {
        let svd = m.svd(true, true);
        let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
            return Matrix3::identity();
        };
        let mut d = Matrix3::identity();
        if (u * vt).determinant() < 0.0 {
            d[(2, 2)] = -1.0;
        }
        u * d * vt
    };
    let rotation = |i: usize| graph.poses[i].rotation.to_rotation_matrix().into_inner();
    let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::new();
    let mut degree = vec![0.0f64; free];
    let mut rhs = vec![[0.0f64; 9]; free]; // per node: 3 components × 3 rows
    for e in &graph.edges {
        let z = e.measurement.rotation.to_rotation_matrix().into_inner();
        let (a, b) = (var[e.from], var[e.to]);
        match (a == usize::MAX, b == usize::MAX) {
            (false, false) => {
                degree[a] += 1.0;
                degree[b] += 1.0;
                // Block (a, b) = −Z; store the upper triangle of the symmetric matrix.
                for r in 0..3 {
                    for c in 0..3 {
                        let (row, col, v) = (3 * a + r, 3 * b + c, -z[(r, c)]);
                        if row < col {
                            triplets.push(Triplet::new(row, col, v));
                        } else {
                            // (b, a) block −Zᵀ holds the same value at the transposed place.
                            triplets.push(Triplet::new(col, row, v));
                        }
                    }
                }
            }
            (true, false) => {
                // x_b ≈ Zᵀ x_a for each row of the fixed R_a.
                degree[b] += 1.0;
                let known = rotation(e.from) * z;
                for row in 0..3 {
                    for comp in 0..3 {
                        rhs[b][3 * row + comp] += known[(row, comp)];
                    }
                }
            }
            (false, true) => {
                degree[a] += 1.0;
                let known = rotation(e.to) * z.transpose();
                for row in 0..3 {
                    for comp in 0..3 {
                        rhs[a][3 * row + comp] += known[(row, comp)];
                    }
                }
            }
            (true, true) => {}
        }
    }
    for (i, d) in degree.iter().enumerate() {
        for k in 0..3 {
            // A tiny ridge keeps nodes without any edge solvable.
            triplets.push(Triplet::new(3 * i + k, 3 * i + k, d + 1e-9));
        }
    }
    let system = SparseColMat::<usize, f64>::try_new_from_triplets(3 * free, 3 * free, &triplets)
        .map_err(|e| SlamError::Solver(format!("chordal rotation system: {e:?}")))?;
    let llt = cholesky(&system)?;
    // Column `row` of the right-hand side holds, for each node, row `row` of its R (3 entries).
    let mut b = faer::Mat::<f64>::from_fn(3 * free, 3, |i, row| rhs[i / 3][3 * row + i % 3]);
    llt.solve_in_place(b.as_mut());
    // See `pvmap_core::cpu::clear_upper_vector_state`: faer's kernels leave it dirty.
    pvmap_core::cpu::clear_upper_vector_state_everywhere();
    let mut rotations: Vec<Matrix3<f64>> = (0..n).map(rotation).collect();
    for (node, &v) in var.iter().enumerate() {
        if v != usize::MAX {
            let m = Matrix3::from_fn(|row, comp| b[(3 * v + comp, row)]);
            rotations[node] = project(&m);
        }
    }

    // Translations: t_j − t_i = R_i t_ij.
    let mut rhs = vec![vec![0.0; 3]; free];
    let mut extra = vec![0usize; free];
    for e in &graph.edges {
        let d = rotations[e.from] * e.measurement.translation.vector;
        let (a, b) = (var[e.from], var[e.to]);
        if b != usize::MAX {
            for c in 0..3 {
                rhs[b][c] += d[c];
            }
            if a == usize::MAX {
                extra[b] += 1;
                let t = graph.poses[e.from].translation.vector;
                for c in 0..3 {
                    rhs[b][c] += t[c];
                }
            }
        }
        if a != usize::MAX {
            for c in 0..3 {
                rhs[a][c] -= d[c];
            }
            if b == usize::MAX {
                extra[a] += 1;
                let t = graph.poses[e.to].translation.vector;
                for c in 0..3 {
                    rhs[a][c] += t[c];
                }
            }
        }
    }
    let translations = solve_with_anchors(free, &between, &extra, &rhs, 3)?;
    for (node, &v) in var.iter().enumerate() {
        if v != usize::MAX {
            let t = Vector3::new(translations[v][0], translations[v][1], translations[v][2]);
            let q = UnitQuaternion::from_matrix(&rotations[node]);
            graph.poses[node] = nalgebra::Isometry3::from_parts(Translation3::from(t), q);
        }
    }
    Ok(())
}

/// Solves `(L + diag(extra)) X = B` where `L` is the Laplacian of `edges` over `n` nodes.
fn solve_with_anchors(
    n: usize,
    edges: &[(usize, usize)],
    extra: &[usize],
    rhs: &[Vec<f64>],
    k: usize,
) -> Result<Vec<Vec<f64>>> {
    let mut triplets = Vec::new();
    let mut degree: Vec<f64> = extra.iter().map(|&e| e as f64).collect();
    for &(a, b) in edges.iter() {
        degree[a] += 1.0;
        degree[b] += 1.0;
        triplets.push(Triplet::new(a.min(b), a.max(b), -1.0));
    }
    for (i, d) in degree.iter().enumerate() {
        triplets.push(Triplet::new(i, i, d + 1e-9));
    }
    let l = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
        .map_err(|e| SlamError::Solver(format!("chordal system: {e:?}")))?;
    let llt = cholesky(&l)?;
    let mut b = faer::Mat::<f64>::from_fn(n, k, |i, c| rhs[i][c]);
    llt.solve_in_place(b.as_mut());
    // See `pvmap_core::cpu::clear_upper_vector_state`: faer's kernels leave it dirty.
    pvmap_core::cpu::clear_upper_vector_state_everywhere();
    Ok((0..n)
        .map(|i| (0..k).map(|c| b[(i, c)]).collect())
        .collect())
}

/// The sparse Cholesky factorisation of a symmetric matrix given by its upper triangle.
fn cholesky(m: &SparseColMat<usize, f64>) -> Result<Llt<usize, f64>> {
    let symbolic = SymbolicLlt::try_new(m.symbolic(), Side::Upper)
        .map_err(|e| SlamError::Solver(format!("chordal symbolic Cholesky: {e:?}")))?;
    Llt::try_new_with_symbolic(symbolic, m.as_ref(), Side::Upper)
        .map_err(|e| SlamError::Solver(format!("chordal Cholesky: {e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie::{self, Se3};
    use crate::pose_graph::{Edge, RobustKernel, SolverConfig};
    use nalgebra::{Matrix6, Vector6};
    use pvmap_core::rng::Rng;

    /// From wildly wrong initial poses, chordal initialisation of an exact (noise-free) graph
    /// recovers the true poses.
    #[test]
    fn recovers_exact_graph_from_random_start() {
        let mut rng = Rng::new(11);
        let truth: Vec<Se3> = (0..30)
            .map(|_| lie::exp(&Vector6::from_fn(|_, _| rng.range(-2.0, 2.0))))
            .collect();
        let mut graph = PoseGraph::default();
        for (k, t) in truth.iter().enumerate() {
            let start = if k == 0 {
                *t
            } else {
                lie::exp(&Vector6::from_fn(|_, _| rng.range(-3.0, 3.0)))
            };
            graph.add_node(start, k == 0);
        }
        for k in 0..30 {
            for step in [1, 7] {
                let (i, j) = (k, (k + step) % 30);
                graph
                    .add_edge(Edge {
                        from: i,
                        to: j,
                        measurement: truth[i].inverse() * truth[j],
                        information: Matrix6::identity(),
                        kernel: RobustKernel::None,
                    })
                    .unwrap();
            }
        }
        chordal_initialize(&mut graph).unwrap();
        for (p, t) in graph.poses.iter().zip(&truth) {
            assert!((p.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-6);
        }
        let report = graph.optimize(&SolverConfig::default()).unwrap();
        assert!(graph.cost() < 1e-12, "{report:?}");
    }
}
