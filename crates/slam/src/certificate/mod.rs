//! Whether a pose graph's solution is the global optimum: SE-Sync's dual certificate (Rosen,
//! Carlone, Bandeira, Leonard, IJRR 2019), checked without eliminating the translations.
//!
//! **The problem certified** is SE-Sync's: isotropic precisions per edge, `κ` on rotation and
//! `τ` on translation ([`isotropic_precisions`]: `τ = 3 / tr(Ω_t⁻¹)`, `κ = 3 / (2 tr(Ω_R⁻¹))` of
//! the edge's information `Ω` in `[ρ; ω]` order, as SE-Sync reads g2o files), and the chordal
//! cost
//!
//! ```text
//! f(t, R) = Σ_ij κ_ij ‖R_j − R_i R̃_ij‖²_F + τ_ij ‖t_j − t_i − R_i t̃_ij‖²,
//! ```
//!
//! which is pvmap's geodesic cost ([`crate::PoseGraph::cost`]) to second order near a good
//! solution but not the same function: an optimum of one is refined onto the other first
//! ([`refine_chordal`], Levenberg–Marquardt on `f` with right perturbations
//! `R ⊕ ω = R · Exp(ω)`, `t ⊕ δ = t + δ`, tangent order `[δ; ω]`). An edge with a robust kernel
//! enters [`certify`] with its information scaled by the kernel's weight at the given poses:
//! the certificate then speaks of the weighted least-squares problem whose fixed point
//! iteratively reweighted least squares reached.
//!
//! **The certificate.** With `X = [t_1 … t_n | R_1 … R_n]` (3 × 4n), `f = tr(X M Xᵀ)` for a
//! sparse symmetric `M`. At a critical point the Lagrange multipliers of `R_iᵀ R_i = I` are
//! `Λ_i = sym(R_iᵀ (X M)_{R_i})`; with `Λ = diag(0, …, 0, Λ_1, …, Λ_n)` the certificate matrix
//! `S = M − Λ` has the rows of `X` in its null space, and for every feasible `X'`,
//! `f(X') = tr(X' S X'ᵀ) + Σ tr Λ_i` (the constraints make `tr(X' Λ X'ᵀ) = Σ tr Λ_i`). So **if
//! `S ⪰ 0`, `Σ tr Λ_i` is a lower bound on every feasible cost**, and at a critical point it
//! equals `f(X)`: `X` is a global minimiser (Lagrangian duality). The test is numerical, as in
//! SE-Sync's implementation, on `S` with the anchor node's translation row and column removed
//! (the gauge; `f` is the same under a common translation) and a shift `η` on the rotation
//! coordinates only: `S + η·diag(0, I)` has a Cholesky factorisation for `η` =
//! [`CertifyConfig::tolerance`] times `S`'s largest diagonal entry. Then
//! `f(X') ≥ Σ tr Λ_i − 3nη` for every feasible `X'` (`‖R_i‖²_F = 3`): a bound that holds whether
//! or not `X` is exactly critical, so `f(X) −` it bounds the refined point's distance from the
//! optimum. Where there is none, growing `η` tenfold until there is brackets the least
//! rotation shift that makes `S` positive semidefinite (large where the point is a local
//! minimum only).
//!
//! Eliminating the translations (SE-Sync's reduced problem) gives the Schur complement of `S`
//! over its translation block, which is positive semidefinite exactly when `S` is; `S` itself
//! stays sparse.

use faer::prelude::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::Side;
use nalgebra::{Matrix3, Matrix6, Vector3};

use crate::error::{Result, SlamError};
use crate::lie::{self, Se3};
use crate::pose_graph::PoseGraph;

/// The least shift tried, relative to `S`'s scale.
const SMALLEST_SHIFT: f64 = 1e-14;
/// The largest shift tried, relative to `S`'s scale.
const LARGEST_SHIFT: f64 = 1e3;

/// Settings of [`certify`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CertifyConfig {
    /// Levenberg–Marquardt iterations at most on the chordal cost before the check.
    pub refine_iterations: usize,
    /// The largest shift `η` on the rotation coordinates the test allows, relative to `S`'s
    /// largest diagonal entry (default 1e-9); the least shift that factorises, from 1e-14 up,
    /// gives the bound (it costs `3nη`).
    pub tolerance: f64,
}

impl Default for CertifyConfig {
    fn default() -> Self {
        Self {
            refine_iterations: 50,
            tolerance: 1e-9,
        }
    }
}

/// The outcome of [`certify`].
#[derive(Debug, Clone, PartialEq)]
pub struct Certificate {
    /// The chordal cost `f` of the graph's poses as given.
    pub cost_given: f64,
    /// `f` after [`refine_chordal`] (the point certified).
    pub cost_refined: f64,
    /// Refinement iterations run.
    pub refine_iterations: usize,
    /// `‖X S‖_F / ‖X M‖_F` at the refined point: how far it is from a critical point (the
    /// multipliers are exact only at one).
    pub stationarity: f64,
    /// The dual value `Σ tr Λ_i` (equal to `cost_refined` at a critical point).
    pub dual: f64,
    /// Where certified: a lower bound on every feasible cost, `Σ tr Λ_i − 3nη` (module doc), so
    /// `cost_refined − lower_bound` bounds how far the refined point is from the optimum.
    pub lower_bound: Option<f64>,
    /// `η` of the least rotation shift that factorised (`S + η·diag(0, I) ⪰ 0`; the last
    /// tried, `1e3` of the scale, where none did).
    pub shift: f64,
    /// Where not certified, `η` of the largest shift that did not factorise: the least shift
    /// that would lies between it and [`Certificate::shift`].
    pub failed_shift: Option<f64>,
    /// `S`'s largest diagonal entry, the scale of the tolerances.
    pub scale: f64,
    /// Whether `S + η·diag(0, I) ⪰ 0` at the tolerance: the refined point is within
    /// `cost_refined − lower_bound` of the global minimum of `f`.
    pub certified: bool,
}

/// SE-Sync's isotropic precisions `(κ, τ)` of an information matrix in `[ρ; ω]` order.
pub fn isotropic_precisions(information: &Matrix6<f64>) -> Result<(f64, f64)> {
    let block = |r: usize| -> Result<f64> {
        let b: Matrix3<f64> = information.fixed_view::<3, 3>(r, r).into_owned();
        let inv = b
            .try_inverse()
            .ok_or_else(|| SlamError::Graph("an information block is singular".into()))?;
        let trace = inv.trace();
        if trace.is_finite() && trace > 0.0 {
            Ok(trace)
        } else {
            Err(SlamError::Graph(format!(
                "an information block's inverse has trace {trace}"
            )))
        }
    };
    let tau = 3.0 / block(0)?;
    let kappa = 3.0 / (2.0 * block(3)?);
    Ok((kappa, tau))
}

fn rotation(t: &Se3) -> Matrix3<f64> {
    t.rotation.to_rotation_matrix().into_inner()
}

/// The chordal cost `f` of the graph's poses (module doc).
pub fn chordal_cost(graph: &PoseGraph) -> Result<f64> {
    let mut total = 0.0;
    for e in &graph.edges {
        let (kappa, tau) = isotropic_precisions(&e.information)?;
        let (ti, tj) = (&graph.poses[e.from], &graph.poses[e.to]);
        let (ri, rj) = (rotation(ti), rotation(tj));
        let z = rotation(&e.measurement);
        let dt =
            tj.translation.vector - ti.translation.vector - ri * e.measurement.translation.vector;
        total += kappa * (rj - ri * z).norm_squared() + tau * dt.norm_squared();
    }
    Ok(total)
}

fn check(graph: &PoseGraph) -> Result<()> {
    let n = graph.poses.len();
    if n == 0 {
        return Err(SlamError::Graph(
            "an empty graph has nothing to certify".into(),
        ));
    }
    if let Some(e) = graph.edges.iter().find(|e| e.from >= n || e.to >= n) {
        return Err(SlamError::Graph(format!(
            "edge {} → {} names a node beyond the graph's {n}",
            e.from, e.to
        )));
    }
    if let Some(e) = graph.edges.iter().find(|e| e.from == e.to) {
        return Err(SlamError::Graph(format!(
            "edge {} → {} joins a node to itself",
            e.from, e.to
        )));
    }
    if graph.fixed.iter().filter(|&&f| f).count() > 1 {
        return Err(SlamError::Graph(
            "the certificate is for a graph with at most one fixed node (the gauge)".into(),
        ));
    }
    Ok(())
}

/// Levenberg–Marquardt on the chordal cost `f` (module doc) from the graph's poses, at most
/// `iterations` steps, the fixed node (node 0 if none) held; returns the steps taken.
pub fn refine_chordal(graph: &mut PoseGraph, iterations: usize) -> Result<usize> {
    check(graph)?;
    let n = graph.poses.len();
    let anchor = graph.fixed.iter().position(|&f| f).unwrap_or(0);
    let var = |i: usize| -> Option<usize> {
        match i.cmp(&anchor) {
            std::cmp::Ordering::Less => Some(i),
            std::cmp::Ordering::Equal => None,
            std::cmp::Ordering::Greater => Some(i - 1),
        }
    };
    let unknowns = 6 * (n - 1);
    if unknowns == 0 {
        return Ok(0);
    }
    let precisions: Vec<(f64, f64)> = graph
        .edges
        .iter()
        .map(|e| isotropic_precisions(&e.information))
        .collect::<Result<_>>()?;
    let mut cost = chordal_cost(graph)?;
    let mut lambda = 1e-6;
    let mut steps = 0;
    let basis = [Vector3::x(), Vector3::y(), Vector3::z()];
    // Every system has the same pattern (every block is written whatever its values): one
    // symbolic factorisation serves them all.
    let mut symbolic: Option<SymbolicLlt<usize>> = None;
    while steps < iterations {
        // Per edge: 12 residuals (9 rotation, 3 translation), 12 unknowns ([δ_i; ω_i; δ_j; ω_j]).
        let mut diag = vec![Matrix6::<f64>::zeros(); n - 1];
        let mut off: Vec<(usize, usize, Matrix6<f64>)> = Vec::new();
        let mut gradient = vec![0.0f64; unknowns];
        // The Euclidean gradient of f in each rotation, for the Hessian's curvature term.
        let mut euclidean = vec![Matrix3::<f64>::zeros(); n];
        for (e, &(kappa, tau)) in graph.edges.iter().zip(&precisions) {
            let (ti, tj) = (&graph.poses[e.from], &graph.poses[e.to]);
            let (ri, rj) = (rotation(ti), rotation(tj));
            let z = rotation(&e.measurement);
            let tz = e.measurement.translation.vector;
            let mut jac = nalgebra::SMatrix::<f64, 12, 12>::zeros();
            let mut res = nalgebra::SVector::<f64, 12>::zeros();
            let (sk, st) = (kappa.sqrt(), tau.sqrt());
            let rot_res = (rj - ri * z) * sk;
            for (k, b) in basis.iter().enumerate() {
                let d_i = -ri * lie::hat(b) * z * sk;
                let d_j = rj * lie::hat(b) * sk;
                for (c, (vi, vj)) in d_i.iter().zip(d_j.iter()).enumerate() {
                    jac[(c, 3 + k)] = *vi;
                    jac[(c, 9 + k)] = *vj;
                }
            }
            for (c, v) in rot_res.iter().enumerate() {
                res[c] = *v;
            }
            let rot_diff = rj - ri * z;
            let t_diff = tj.translation.vector - ti.translation.vector - ri * tz;
            euclidean[e.from] -=
                (rot_diff * z.transpose() * kappa + t_diff * tz.transpose() * tau) * 2.0;
            euclidean[e.to] += rot_diff * (2.0 * kappa);
            let dt = t_diff * st;
            let d_omega_i = ri * lie::hat(&tz) * st;
            for r in 0..3 {
                res[9 + r] = dt[r];
                jac[(9 + r, r)] = -st;
                jac[(9 + r, 6 + r)] = st;
                for k in 0..3 {
                    jac[(9 + r, 3 + k)] = d_omega_i[(r, k)];
                }
            }
            let h = jac.transpose() * jac;
            let g = jac.transpose() * res;
            let (a, b) = (var(e.from), var(e.to));
            for (slot, node) in [(0usize, a), (1, b)] {
                if let Some(v) = node {
                    diag[v] += h.fixed_view::<6, 6>(6 * slot, 6 * slot);
                    for r in 0..6 {
                        gradient[6 * v + r] += g[6 * slot + r];
                    }
                }
            }
            if let (Some(a), Some(b)) = (a, b) {
                let block: Matrix6<f64> = h.fixed_view::<6, 6>(0, 6).into_owned();
                off.push((a, b, block));
            }
        }
        // Newton's curvature term: f(R Exp ω) has, beyond Gauss–Newton's JᵀJ, the second
        // order of Exp against the Euclidean gradient G: ½ ωᵀ(B − tr(B) I)ω with
        // B = sym(Rᵀ G) (in the halved normal equations: half of that).
        let gauss_newton = diag.clone();
        for (i, g) in euclidean.iter().enumerate() {
            let Some(v) = var(i) else {
                continue;
            };
            let a = rotation(&graph.poses[i]).transpose() * g;
            let b = (a + a.transpose()) * 0.5;
            let extra = (b - Matrix3::identity() * b.trace()) * 0.5;
            let mut block = diag[v].fixed_view_mut::<3, 3>(3, 3);
            block += extra;
        }
        let mut accepted = false;
        for attempt in 0..16 {
            // Newton first; where it keeps failing (far from a minimum), Gauss–Newton, whose
            // matrix is positive semidefinite. Damping scales with Gauss–Newton's diagonal.
            let blocks = if attempt < 8 { &diag } else { &gauss_newton };
            let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::new();
            for (v, d) in blocks.iter().enumerate() {
                for r in 0..6 {
                    for c in r..6 {
                        let mut value = d[(r, c)];
                        if r == c {
                            value += lambda * (gauss_newton[v][(r, r)].abs() + 1e-12);
                        }
                        triplets.push(Triplet::new(6 * v + r, 6 * v + c, value));
                    }
                }
            }
            for &(a, b, ref block) in &off {
                // Upper triangle: the block at (min, max), transposed when a > b (no self-loops:
                // `check`).
                let (row, col, m) = if a < b {
                    (a, b, *block)
                } else {
                    (b, a, block.transpose())
                };
                for r in 0..6 {
                    for c in 0..6 {
                        triplets.push(Triplet::new(6 * row + r, 6 * col + c, m[(r, c)]));
                    }
                }
            }
            let system =
                SparseColMat::<usize, f64>::try_new_from_triplets(unknowns, unknowns, &triplets)
                    .map_err(|e| SlamError::Solver(format!("chordal refinement: {e:?}")))?;
            let pattern = match &symbolic {
                Some(p) => p.clone(),
                None => {
                    let p = SymbolicLlt::try_new(system.symbolic(), Side::Upper).map_err(|e| {
                        SlamError::Solver(format!("chordal refinement: symbolic Cholesky: {e:?}"))
                    })?;
                    symbolic = Some(p.clone());
                    p
                }
            };
            // Away from a minimum Newton's matrix may be indefinite: damp more.
            let Ok(llt) = Llt::try_new_with_symbolic(pattern, system.as_ref(), Side::Upper) else {
                pvmap_core::cpu::clear_upper_vector_state_everywhere();
                lambda *= 8.0;
                continue;
            };
            let mut rhs = faer::Mat::<f64>::from_fn(unknowns, 1, |r, _| -gradient[r]);
            llt.solve_in_place(rhs.as_mut());
            pvmap_core::cpu::clear_upper_vector_state_everywhere();
            let mut trial = graph.clone();
            for i in 0..n {
                let Some(v) = var(i) else {
                    continue;
                };
                let delta = Vector3::new(rhs[(6 * v, 0)], rhs[(6 * v + 1, 0)], rhs[(6 * v + 2, 0)]);
                let omega = Vector3::new(
                    rhs[(6 * v + 3, 0)],
                    rhs[(6 * v + 4, 0)],
                    rhs[(6 * v + 5, 0)],
                );
                let pose = &mut trial.poses[i];
                pose.translation.vector += delta;
                pose.rotation *= nalgebra::UnitQuaternion::from_scaled_axis(omega);
            }
            let trial_cost = chordal_cost(&trial)?;
            if trial_cost <= cost {
                let gain = cost - trial_cost;
                *graph = trial;
                cost = trial_cost;
                lambda = (lambda / 4.0).max(1e-12);
                accepted = true;
                steps += 1;
                if gain <= 1e-14 * cost.max(1e-300) {
                    return Ok(steps);
                }
                break;
            }
            lambda *= 8.0;
        }
        if !accepted {
            break;
        }
    }
    Ok(steps)
}

/// The graph with each robust edge's information scaled by its kernel's weight at the poses
/// (module doc), kernels gone.
fn reweighted(graph: &PoseGraph) -> PoseGraph {
    let mut out = graph.clone();
    for e in &mut out.edges {
        let r = graph.residual(e);
        let squared = (r.transpose() * e.information * r)[0];
        e.information *= e.kernel.weight(squared);
        e.kernel = crate::RobustKernel::None;
    }
    out
}

/// One entry of a sparse matrix.
type Entry = Triplet<usize, usize, f64>;

/// The certificate matrix's pieces: `M` as upper-triangle triplets (4n × 4n, translations
/// first, then each rotation's three columns; duplicates add up) and `X` as its three rows.
fn data_matrix(graph: &PoseGraph) -> Result<(Vec<Entry>, [Vec<f64>; 3])> {
    let n = graph.poses.len();
    let rot = |i: usize, k: usize| n + 3 * i + k;
    let mut triplets: Vec<Entry> = Vec::new();
    // The upper triangle only: an off-diagonal entry arrives as (r, c) and as (c, r).
    let mut add = |r: usize, c: usize, v: f64| {
        if r <= c {
            triplets.push(Triplet::new(r, c, v));
        }
    };
    for e in &graph.edges {
        let (kappa, tau) = isotropic_precisions(&e.information)?;
        let (i, j) = (e.from, e.to);
        let z = rotation(&e.measurement);
        let tz = e.measurement.translation.vector;
        // κ (E_j − E_i Z)(E_j − E_i Z)ᵀ.
        for k in 0..3 {
            add(rot(i, k), rot(i, k), kappa);
            add(rot(j, k), rot(j, k), kappa);
            for l in 0..3 {
                add(rot(i, k), rot(j, l), -kappa * z[(k, l)]);
                add(rot(j, l), rot(i, k), -kappa * z[(k, l)]);
            }
        }
        // τ v vᵀ with v = e_j − e_i − E_i t̃.
        let mut v: Vec<(usize, f64)> = vec![(j, 1.0), (i, -1.0)];
        v.extend((0..3).map(|k| (rot(i, k), -tz[k])));
        for &(r, a) in &v {
            for &(c, b) in &v {
                add(r, c, tau * a * b);
            }
        }
    }
    let mut x = [vec![0.0; 4 * n], vec![0.0; 4 * n], vec![0.0; 4 * n]];
    for (i, pose) in graph.poses.iter().enumerate() {
        let r = rotation(pose);
        for row in 0..3 {
            x[row][i] = pose.translation.vector[row];
            for k in 0..3 {
                x[row][rot(i, k)] = r[(row, k)];
            }
        }
    }
    Ok((triplets, x))
}

/// `S = M − Λ` at the graph's poses (module doc).
struct CertificateMatrix {
    /// `S`'s upper triangle (4n × 4n; duplicates add up).
    upper: Vec<Entry>,
    /// The rows of `X`.
    x: [Vec<f64>; 3],
    /// `Σ tr Λ_i`.
    dual: f64,
    /// `‖X M‖_F`.
    xm_norm: f64,
}

fn certificate_matrix(graph: &PoseGraph) -> Result<CertificateMatrix> {
    let n = graph.poses.len();
    let (mut upper, x) = data_matrix(graph)?;
    // X M, row by row; the multipliers Λ_i = sym(R_iᵀ (X M)_{R_i}).
    let xm: Vec<Vec<f64>> = x.iter().map(|row| symmetric_product(&upper, row)).collect();
    let xm_norm = xm.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
    let mut dual = 0.0;
    for (i, pose) in graph.poses.iter().enumerate() {
        let r = rotation(pose);
        let block = Matrix3::from_fn(|row, k| xm[row][n + 3 * i + k]);
        let a = r.transpose() * block;
        let lambda = (a + a.transpose()) * 0.5;
        dual += lambda.trace();
        for k in 0..3 {
            for l in k..3 {
                upper.push(Triplet::new(n + 3 * i + k, n + 3 * i + l, -lambda[(k, l)]));
            }
        }
    }
    Ok(CertificateMatrix {
        upper,
        x,
        dual,
        xm_norm,
    })
}

/// `y = A x` for a symmetric matrix given by its upper-triangle triplets.
fn symmetric_product(upper: &[Entry], x: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for t in upper {
        y[t.row] += t.val * x[t.col];
        if t.row != t.col {
            y[t.col] += t.val * x[t.row];
        }
    }
    y
}

/// Refines the graph's poses onto the chordal cost ([`refine_chordal`]) and checks the
/// refined point's global optimality (module doc). The graph is left at the refined point.
pub fn certify(graph: &mut PoseGraph, config: &CertifyConfig) -> Result<Certificate> {
    check(graph)?;
    if graph
        .edges
        .iter()
        .any(|e| e.kernel != crate::RobustKernel::None)
    {
        let mut weighted = reweighted(graph);
        let certificate = certify(&mut weighted, config)?;
        graph.poses = weighted.poses;
        return Ok(certificate);
    }
    let cost_given = chordal_cost(graph)?;
    let refine_iterations = refine_chordal(graph, config.refine_iterations)?;
    let cost_refined = chordal_cost(graph)?;
    let n = graph.poses.len();
    let CertificateMatrix {
        upper,
        x,
        dual,
        xm_norm,
    } = certificate_matrix(graph)?;
    let xs: f64 = x
        .iter()
        .map(|row| {
            let y = symmetric_product(&upper, row);
            y.iter().map(|v| v * v).sum::<f64>()
        })
        .sum::<f64>()
        .sqrt();
    let stationarity = xs / xm_norm.max(f64::MIN_POSITIVE);
    // The gauge: the anchor's translation row and column go (f does not change with a common
    // translation, so the bound holds for the anchored problem and thus for all).
    let anchor = graph.fixed.iter().position(|&f| f).unwrap_or(0);
    let index = |k: usize| -> Option<usize> {
        match k.cmp(&anchor) {
            _ if k >= n => Some(k - 1),
            std::cmp::Ordering::Less => Some(k),
            std::cmp::Ordering::Equal => None,
            std::cmp::Ordering::Greater => Some(k - 1),
        }
    };
    let reduced: Vec<Entry> = upper
        .iter()
        .filter_map(|t| Some(Triplet::new(index(t.row)?, index(t.col)?, t.val)))
        .collect();
    let size = 4 * n - 1;
    let mut diagonal = vec![0.0f64; size];
    for t in reduced.iter().filter(|t| t.row == t.col) {
        diagonal[t.row] += t.val;
    }
    let scale = diagonal.iter().fold(0.0f64, |a, &b| a.max(b.abs()));
    let pattern = SparseColMat::<usize, f64>::try_new_from_triplets(size, size, &{
        let mut t = reduced.clone();
        t.extend((0..size).map(|k| Triplet::new(k, k, 0.0)));
        t
    })
    .map_err(|e| SlamError::Solver(format!("certificate matrix: {e:?}")))?;
    let symbolic = SymbolicLlt::try_new(pattern.symbolic(), Side::Upper)
        .map_err(|e| SlamError::Solver(format!("certificate: symbolic Cholesky: {e:?}")))?;
    // S + η·diag(0, I): the shift on the rotation coordinates only (the first n − 1 are the
    // translations left).
    let shifted = |eta: f64| -> Result<bool> {
        let mut t = reduced.clone();
        t.extend((0..size).map(|k| Triplet::new(k, k, if k >= n - 1 { eta } else { 0.0 })));
        let m = SparseColMat::<usize, f64>::try_new_from_triplets(size, size, &t)
            .map_err(|e| SlamError::Solver(format!("certificate matrix: {e:?}")))?;
        let ok = Llt::try_new_with_symbolic(symbolic.clone(), m.as_ref(), Side::Upper).is_ok();
        pvmap_core::cpu::clear_upper_vector_state_everywhere();
        Ok(ok)
    };
    // The least shift that factorises, from far below the tolerance (the tightest bound) up:
    // certified where it is at most the tolerance.
    let mut eta = scale * SMALLEST_SHIFT;
    let mut failed_at = None;
    let mut factorised = false;
    while eta <= scale * LARGEST_SHIFT {
        if shifted(eta)? {
            factorised = true;
            break;
        }
        failed_at = Some(eta);
        eta *= 10.0;
    }
    let certified = factorised && eta <= config.tolerance * scale * (1.0 + 1e-12);
    if certified {
        failed_at = None;
    }
    // S + η·diag(0, I) ⪰ 0 gives, for every feasible X (t_anchor = 0),
    // f(X) = tr(X S Xᵀ) + Σ tr Λ_i ≥ −η Σ ‖R_i‖² + Σ tr Λ_i = Σ tr Λ_i − 3nη.
    let lower_bound = certified.then_some(dual - 3.0 * n as f64 * eta);
    Ok(Certificate {
        cost_given,
        cost_refined,
        refine_iterations,
        stationarity,
        dual,
        lower_bound,
        shift: eta,
        failed_shift: failed_at,
        scale,
        certified,
    })
}

/// Which start [`optimize_certified`]'s answer comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// Levenberg–Marquardt from the graph's own poses, certified.
    OwnStart,
    /// Not certified from the graph's own poses; from the chordal initialisation (rotation
    /// averaging, [`crate::chordal_initialize`]), certified.
    ChordalRestart,
    /// Neither start certified: the graph keeps the one of lower cost.
    Uncertified,
}

/// The outcome of [`optimize_certified`].
#[derive(Debug, Clone, PartialEq)]
pub struct CertifiedSolve {
    /// Where the answer comes from.
    pub route: Route,
    /// The solver's report of the solve kept.
    pub report: crate::SolverReport,
    /// The certificate of the solve from the graph's own poses.
    pub own: Certificate,
    /// The certificate of the chordal restart, where one was made.
    pub restart: Option<Certificate>,
}

/// The escalation of [`optimize_certified`]: the graph from the chordal initialisation
/// ([`crate::chordal_initialize`], which replaces every free pose), solved by
/// Levenberg–Marquardt and certified; the graph itself is left as it is.
pub fn chordal_restart(
    graph: &PoseGraph,
    solver: &crate::SolverConfig,
    config: &CertifyConfig,
) -> Result<(PoseGraph, crate::SolverReport, Certificate)> {
    let mut restarted = graph.clone();
    crate::chordal_initialize(&mut restarted)?;
    let report = restarted.optimize(solver)?;
    let certificate = certify(&mut restarted.clone(), config)?;
    Ok((restarted, report, certificate))
}

/// Levenberg–Marquardt ([`PoseGraph::optimize`]) from the graph's poses, then the certificate
/// (module doc); where it does not hold, once more from the chordal initialisation, certified
/// in turn (the bound on work: one restart). The graph ends at the solve kept: the certified
/// one, or the lower of the two costs.
pub fn optimize_certified(
    graph: &mut PoseGraph,
    solver: &crate::SolverConfig,
    config: &CertifyConfig,
) -> Result<CertifiedSolve> {
    check(graph)?;
    let report = graph.optimize(solver)?;
    let own = certify(&mut graph.clone(), config)?;
    if own.certified {
        return Ok(CertifiedSolve {
            route: Route::OwnStart,
            report,
            own,
            restart: None,
        });
    }
    // The chordal initialisation replaces every free pose: the solved graph is as good a
    // start for it as the given one.
    let (restarted, restart_report, restart) = chordal_restart(graph, solver, config)?;
    let (route, report) = if restart.certified {
        *graph = restarted;
        (Route::ChordalRestart, restart_report)
    } else if restarted.cost() < graph.cost() {
        *graph = restarted;
        (Route::Uncertified, restart_report)
    } else {
        (Route::Uncertified, report)
    };
    Ok(CertifiedSolve {
        route,
        report,
        own,
        restart: Some(restart),
    })
}

#[cfg(test)]
mod tests;
