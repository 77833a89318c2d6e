//! SE(3) pose graphs and their Levenberg–Marquardt solver on faer's sparse Cholesky.
//!
//! Nodes are `world_from_node` poses; an edge `(i, j, Z_ij, Ω_ij)` measures `T_i⁻¹ · T_j`.
//! The residual is `r_ij = Log(Z_ij⁻¹ · T_i⁻¹ · T_j)` in `[ρ; ω]` order (see [`crate::lie`]),
//! with right perturbations `T ⊕ δ = T · Exp(δ)`, so
//!
//! ```text
//! ∂r/∂δ_j = J_r⁻¹(r),        ∂r/∂δ_i = −J_r⁻¹(r) · Ad(T_j⁻¹ T_i).
//! ```
//!
//! The cost is `½ Σ ρ(r_ijᵀ Ω_ij r_ij)` with a robust kernel ρ (iteratively reweighted).
//! The normal equations are assembled in parallel over edges into a block-sparse upper
//! triangle, built directly in a fill-reducing elimination order (approximate minimum degree on
//! the block graph); the pattern and the symbolic factorisation are computed once, and each
//! iteration only refactorises numerically (supernodal Cholesky, from faer).
//!
//! | file | owns |
//! |---|---|
//! | `mod.rs` | the graph, its edges and robust kernels, the solver's settings and report, `optimize` |
//! | `pattern.rs` | the Hessian's block pattern in a fill-reducing elimination order |
//! | `tests.rs` | the solver against finite differences, known optima and a second ordering |

mod pattern;
#[cfg(test)]
mod tests;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymmetricOrdering,
};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::SparseColMatRef;
use faer::{Conj, Side};
use nalgebra::{Matrix6, Vector6};
use rayon::prelude::*;

use crate::error::{Result, SlamError};
use crate::lie::{self, Se3};
use pattern::BlockPattern;

/// A robust kernel on the squared Mahalanobis error `s = rᵀΩr`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustKernel {
    /// Plain least squares.
    None,
    /// Huber with threshold `δ` (on √s).
    Huber(f64),
    /// Cauchy with scale `c`.
    Cauchy(f64),
    /// Dynamic covariance scaling with parameter Φ (Agarwal et al., ICRA 2013): the residual
    /// is scaled by `min(1, 2Φ / (Φ + s))`, so a wrong loop closure's pull saturates instead of
    /// growing with its error.
    Dcs(f64),
}

impl RobustKernel {
    /// `ρ(s)`.
    pub fn cost(&self, s: f64) -> f64 {
        match *self {
            RobustKernel::None => s,
            RobustKernel::Huber(d) => {
                if s <= d * d {
                    s
                } else {
                    2.0 * d * s.sqrt() - d * d
                }
            }
            RobustKernel::Cauchy(c) => c * c * (1.0 + s / (c * c)).ln(),
            RobustKernel::Dcs(phi) => {
                // The closed-form cost of DCS: s for s ≤ Φ, else Φ(3s − Φ)/(s + Φ).
                if s <= phi {
                    s
                } else {
                    phi * (3.0 * s - phi) / (s + phi)
                }
            }
        }
    }

    /// The IRLS weight `ρ'(s)`.
    pub fn weight(&self, s: f64) -> f64 {
        match *self {
            RobustKernel::None => 1.0,
            RobustKernel::Huber(d) => {
                if s <= d * d {
                    1.0
                } else {
                    d / s.sqrt()
                }
            }
            RobustKernel::Cauchy(c) => 1.0 / (1.0 + s / (c * c)),
            RobustKernel::Dcs(phi) => {
                let scale = (2.0 * phi / (phi + s)).min(1.0);
                scale * scale
            }
        }
    }
}

/// A relative-pose measurement between two nodes.
#[derive(Debug, Clone, PartialEq)]
pub struct Edge {
    /// Index of node i.
    pub from: usize,
    /// Index of node j.
    pub to: usize,
    /// The measured `T_i⁻¹ · T_j`.
    pub measurement: Se3,
    /// Information matrix in `[ρ; ω]` tangent coordinates (symmetric positive definite).
    pub information: Matrix6<f64>,
    /// Robust kernel.
    pub kernel: RobustKernel,
}

/// A pose graph: nodes (a pose each, and whether it is held fixed) and edges between them.
/// Its parts are read through [`PoseGraph::poses`], [`PoseGraph::fixed`] and
/// [`PoseGraph::edges`] and changed only through methods that keep them consistent: one
/// `fixed` flag a node, every edge joining two distinct nodes with a positive-definite
/// information.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseGraph {
    /// `world_from_node` of every node.
    pub(crate) poses: Vec<Se3>,
    /// Whether each node is held fixed.
    pub(crate) fixed: Vec<bool>,
    /// Measurements.
    pub(crate) edges: Vec<Edge>,
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverConfig {
    /// Iteration cap.
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub relative_tolerance: f64,
    /// Or by less than this, absolutely (default 1e-5, GTSAM's `absoluteErrorTol`; a step that
    /// small no longer moves g2o's χ² in its fourth decimal on sphere2500 or parking-garage).
    pub absolute_tolerance: f64,
    /// Initial damping λ, relative to the Hessian's diagonal (default 1e-9: near
    /// Gauss–Newton, of the order of GTSAM's 1e-5 · I on these graphs; a rejected step
    /// raises it fourfold).
    pub initial_lambda: f64,
    /// Stop when every gradient component is below this (the cost is stationary).
    pub gradient_tolerance: f64,
    /// Factorise on faer's global parallelism (rayon) instead of one thread (default
    /// `false`). On 2 cores the one-thread factorisation was faster at every size measured
    /// (synthetic spheres of 1 k to 50 k nodes: 2× to 1.1×; sphere2500 0.54 → 0.38 s), as
    /// faer's parallel kernels pay more in scheduling than the small supernodes of a pose
    /// graph return; machines with many cores may gain on large graphs.
    pub parallel_factorisation: bool,
    /// Chord steps at most after each accepted iteration near the minimum (default 4; 0:
    /// plain LM). See [`PoseGraph::optimize`].
    pub chord_steps: usize,
}

impl Default for SolverConfig {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            relative_tolerance: 1e-9,
            absolute_tolerance: 1e-5,
            initial_lambda: 1e-9,
            gradient_tolerance: 1e-10,
            parallel_factorisation: false,
            chord_steps: 4,
        }
    }
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverStatus {
    /// The relative cost decrease or the gradient fell below its tolerance.
    Converged,
    /// The iteration cap was reached; the state is the best found.
    MaxIterations,
    /// No damping lowered the cost (typically a minimum to numerical precision); the state is
    /// the best found.
    Stalled,
}

/// What the solver did.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverReport {
    /// Why it stopped.
    pub status: SolverStatus,
    /// Iterations (numeric factorisations, each with its linear solve) performed.
    pub iterations: usize,
    /// Chord steps tried (linear solves on an earlier iteration's factorisation).
    pub chord_steps: usize,
    /// Cost `½ Σ ρ(rᵀΩr)` before each accepted step, and at the end.
    pub cost_history: Vec<f64>,
    /// Wall seconds spent once before the iterations: the block pattern and the symbolic
    /// factorisation (ordering, elimination tree, supernodes).
    pub setup_seconds: f64,
    /// Stored entries of the Cholesky factor (its fill, fixed by the ordering).
    pub factor_entries: usize,
}

impl PoseGraph {
    /// `world_from_node` of every node, by index.
    pub fn poses(&self) -> &[Se3] {
        &self.poses
    }

    /// The nodes' poses to change in place (an initial guess, a perturbation).
    pub fn poses_mut(&mut self) -> &mut [Se3] {
        &mut self.poses
    }

    /// Replaces every node's pose.
    ///
    /// # Errors
    /// [`SlamError::Graph`] where `poses` does not hold one pose a node.
    pub fn set_poses(&mut self, poses: Vec<Se3>) -> Result<()> {
        if poses.len() != self.poses.len() {
            return Err(SlamError::Graph(format!(
                "{} poses given for a graph of {} nodes",
                poses.len(),
                self.poses.len()
            )));
        }
        self.poses = poses;
        Ok(())
    }

    /// Whether each node is held fixed, by index.
    pub fn fixed(&self) -> &[bool] {
        &self.fixed
    }

    /// Holds node `node` fixed or frees it.
    ///
    /// # Errors
    /// [`SlamError::Graph`] where the graph has no such node.
    pub fn set_fixed(&mut self, node: usize, fixed: bool) -> Result<()> {
        let nodes = self.poses.len();
        let flag = self.fixed.get_mut(node).ok_or_else(|| {
            SlamError::Graph(format!("node {node} is not in a graph of {nodes} nodes"))
        })?;
        *flag = fixed;
        Ok(())
    }

    /// The measurements, in the order they were added.
    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// Nodes.
    pub fn node_count(&self) -> usize {
        self.poses.len()
    }

    /// Keeps the first `nodes` nodes and the edges between them.
    pub fn truncate_nodes(&mut self, nodes: usize) {
        self.poses.truncate(nodes);
        self.fixed.truncate(nodes);
        self.edges.retain(|e| e.from < nodes && e.to < nodes);
    }

    /// Adds a node; returns its index.
    pub fn add_node(&mut self, world_from_node: Se3, fixed: bool) -> usize {
        self.poses.push(world_from_node);
        self.fixed.push(fixed);
        self.poses.len() - 1
    }

    /// Adds an edge after checking its indices and information.
    pub fn add_edge(&mut self, edge: Edge) -> Result<()> {
        if edge.from >= self.poses.len() || edge.to >= self.poses.len() || edge.from == edge.to {
            return Err(SlamError::Graph(format!(
                "edge {} → {} does not join two distinct nodes of {}",
                edge.from,
                edge.to,
                self.poses.len()
            )));
        }
        if edge.information.cholesky().is_none() {
            return Err(SlamError::Graph(format!(
                "edge {} → {}: information matrix is not positive definite",
                edge.from, edge.to
            )));
        }
        self.edges.push(edge);
        Ok(())
    }

    /// The residual of one edge.
    pub fn residual(&self, e: &Edge) -> Vector6<f64> {
        let error = e.measurement.inverse() * self.poses[e.from].inverse() * self.poses[e.to];
        lie::log(&error)
    }

    /// `½ Σ ρ(rᵀΩr)`.
    pub fn cost(&self) -> f64 {
        self.edges
            .par_iter()
            .map(|e| {
                let r = self.residual(e);
                0.5 * e.kernel.cost((r.transpose() * e.information * r)[0])
            })
            .sum()
    }

    /// The gradient of the cost at the current state, over the free variables (`var[node]`:
    /// the node's variable, `usize::MAX` when fixed), with each edge's robust weight.
    fn gradient(&self, var: &[usize], dim: usize) -> Vec<f64> {
        let terms: Vec<(Vector6<f64>, Vector6<f64>)> = self
            .edges
            .par_iter()
            .map(|e| {
                let r = self.residual(e);
                let s = (r.transpose() * e.information * r)[0];
                let omega_r = e.information * r * e.kernel.weight(s);
                // g_j = J_jᵀ Ω r with J_j = J_r⁻¹; g_i = J_iᵀ Ω r = −Adᵀ g_j.
                let g_j = lie::right_jacobian_inverse(&r).transpose() * omega_r;
                let ad = lie::adjoint(&(self.poses[e.to].inverse() * self.poses[e.from]));
                (-(ad.transpose() * g_j), g_j)
            })
            .collect();
        let mut gradient = vec![0.0; dim];
        for (e, (g_i, g_j)) in self.edges.iter().zip(&terms) {
            for (v, g) in [(var[e.from], g_i), (var[e.to], g_j)] {
                if v != usize::MAX {
                    for k in 0..6 {
                        gradient[6 * v + k] += g[k];
                    }
                }
            }
        }
        gradient
    }

    /// Applies the step `T ← T · Exp(δ)` to every free node; variable `v`'s δ is in rows
    /// `6p..6p + 6` of `step`, `p = position[v]` (elimination order).
    fn retract(&mut self, var: &[usize], position: &[usize], step: &faer::Mat<f64>) {
        for (node, &v) in var.iter().enumerate() {
            if v != usize::MAX {
                let p = position[v];
                let delta = Vector6::from_fn(|k, _| step[(6 * p + k, 0)]);
                self.poses[node] *= lie::exp(&delta);
            }
        }
    }

    /// Minimises the cost by Levenberg–Marquardt. With no fixed node, node 0 is held fixed
    /// (the gauge). Returns the report; the graph holds the best state found.
    ///
    /// Near the minimum (an accepted step lowered the cost by less than 0.1 %) each iteration
    /// is followed by up to [`SolverConfig::chord_steps`] chord steps (Shamanskii's method):
    /// the gradient at the new state, solved with the iteration's factorisation, which is most
    /// of an iteration's cost. A chord step is kept when it lowers the cost; the steps stop
    /// at the first that does not, or that lowers it by more than a quarter of the step before
    /// (too slow to beat a fresh factorisation). The iterations end, as after a full step,
    /// when a kept step's decrease is below a tolerance, or when the model's decrease
    /// `½ gᵀ(H + λD)⁻¹g` of a chord step is (the Hessian barely changes there, so the
    /// model's decrease measures how far the minimum still is).
    pub fn optimize(&mut self, config: &SolverConfig) -> Result<SolverReport> {
        let mut fixed = self.fixed.clone();
        if !fixed.iter().any(|&f| f) {
            if let Some(first) = fixed.first_mut() {
                *first = true;
            }
        }
        // Variable index of each free node.
        let mut var = vec![usize::MAX; self.poses.len()];
        let mut n_vars = 0;
        for (i, f) in fixed.iter().enumerate() {
            if !f {
                var[i] = n_vars;
                n_vars += 1;
            }
        }
        let dim = 6 * n_vars;
        if dim == 0 {
            let cost = self.cost();
            return Ok(SolverReport {
                status: SolverStatus::Converged,
                iterations: 0,
                chord_steps: 0,
                cost_history: vec![cost],
                setup_seconds: 0.0,
                factor_entries: 0,
            });
        }
        let setup_start = std::time::Instant::now();
        let pattern = BlockPattern::new(&self.edges, &var, n_vars)?;
        let symbolic_llt = factorize_symbolic_cholesky(
            pattern.symbolic.as_ref(),
            Side::Upper,
            SymmetricOrdering::Identity,
            CholeskySymbolicParams {
                // Supernodal: pose-graph Hessians have dense 6×6 blocks, which supernodes turn
                // into dense kernels (faer's heuristic picks simplicial for them, 2× slower).
                supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SUPERNODAL,
                ..Default::default()
            },
        )
        .map_err(|e| SlamError::Solver(format!("symbolic Cholesky: {e:?}")))?;
        let par = if config.parallel_factorisation {
            faer::get_global_parallelism()
        } else {
            faer::Par::Seq
        };
        let mut l_values = vec![0.0f64; symbolic_llt.len_val()];
        let mut factor_mem = MemBuffer::new(
            symbolic_llt.factorize_numeric_llt_scratch::<f64>(par, Default::default()),
        );
        let mut solve_mem = MemBuffer::new(symbolic_llt.solve_in_place_scratch::<f64>(1, par));
        let mut values = vec![0.0; pattern.len()];
        let mut damped = vec![0.0; pattern.len()];
        let setup_seconds = setup_start.elapsed().as_secs_f64();
        // A decrease that ends the iterations (of a cost that was `before`).
        let small = |decrease: f64, before: f64| {
            decrease / before.max(1e-300) < config.relative_tolerance
                || decrease < config.absolute_tolerance
        };
        let mut lambda = config.initial_lambda;
        let mut cost = self.cost();
        let mut history = vec![cost];
        let mut status = SolverStatus::MaxIterations;
        let mut iterations = 0;
        let mut chord_steps = 0;
        let mut rejections = 0;
        struct Linearised {
            a: usize,
            b: usize,
            h_ii: Matrix6<f64>,
            h_jj: Matrix6<f64>,
            h_ij: Matrix6<f64>,
            g_i: Vector6<f64>,
            g_j: Vector6<f64>,
        }
        let mut lin: Vec<Linearised> = Vec::with_capacity(self.edges.len());
        while iterations < config.max_iterations {
            // Linearise every edge in parallel, with its Hessian blocks and gradient terms
            // (the 6×6 products are most of the assembly); the scatter into the Hessian's
            // values stays sequential.
            self.edges
                .par_iter()
                .map(|e| {
                    let r = self.residual(e);
                    let jr = lie::right_jacobian_inverse(&r);
                    let jj = jr;
                    let ji = -jr * lie::adjoint(&(self.poses[e.to].inverse() * self.poses[e.from]));
                    let s = (r.transpose() * e.information * r)[0];
                    let omega = e.information * e.kernel.weight(s);
                    let (ji_t_omega, jj_t_omega) = (ji.transpose() * omega, jj.transpose() * omega);
                    Linearised {
                        a: var[e.from],
                        b: var[e.to],
                        h_ii: ji_t_omega * ji,
                        h_jj: jj_t_omega * jj,
                        h_ij: ji_t_omega * jj,
                        g_i: ji_t_omega * r,
                        g_j: jj_t_omega * r,
                    }
                })
                .collect_into_vec(&mut lin);
            values.fill(0.0);
            let mut gradient = vec![0.0; dim];
            for l in &lin {
                let (a, b) = (l.a, l.b);
                if a != usize::MAX {
                    pattern.add(&mut values, a, a, &l.h_ii);
                    for k in 0..6 {
                        gradient[6 * a + k] += l.g_i[k];
                    }
                }
                if b != usize::MAX {
                    pattern.add(&mut values, b, b, &l.h_jj);
                    for k in 0..6 {
                        gradient[6 * b + k] += l.g_j[k];
                    }
                }
                if a != usize::MAX && b != usize::MAX {
                    pattern.add(&mut values, a, b, &l.h_ij);
                }
            }
            if gradient.iter().all(|g| g.abs() < config.gradient_tolerance) {
                status = SolverStatus::Converged;
                break;
            }
            // Marquardt damping on the diagonal.
            let mut accepted = false;
            while rejections < 20 {
                damped.copy_from_slice(&values);
                for &k in &pattern.diagonal {
                    damped[k] = values[k] + lambda * values[k].max(1e-9);
                }
                let h = SparseColMatRef::new(pattern.symbolic.as_ref(), &damped);
                let step = match symbolic_llt.factorize_numeric_llt(
                    &mut l_values,
                    h,
                    Side::Upper,
                    Default::default(),
                    par,
                    MemStack::new(&mut factor_mem),
                    Default::default(),
                ) {
                    Ok(llt) => {
                        // The system is in elimination order: variable v at position[v].
                        let mut rhs = pattern.descent_rhs(&gradient);
                        llt.solve_in_place_with_conj(
                            Conj::No,
                            rhs.as_mut(),
                            par,
                            MemStack::new(&mut solve_mem),
                        );
                        Some(rhs)
                    }
                    Err(_) => None,
                };
                // faer's dense kernels inside the factorisation leave the upper vector state
                // dirty, which slows the plain-Rust (SSE) cost evaluation and linearisation
                // below on Intel CPUs (`pvmap_core::cpu::clear_upper_vector_state`).
                pvmap_core::cpu::clear_upper_vector_state_everywhere();
                iterations += 1;
                let Some(step) = step else {
                    lambda *= 10.0;
                    rejections += 1;
                    continue;
                };
                let previous = self.poses.clone();
                self.retract(&var, &pattern.position, &step);
                let new_cost = self.cost();
                if new_cost.is_finite() && new_cost < cost {
                    let cost_before = cost;
                    cost = new_cost;
                    history.push(cost);
                    lambda = (lambda / 10.0).max(1e-12);
                    rejections = 0;
                    accepted = true;
                    if small(cost_before - new_cost, cost_before) {
                        status = SolverStatus::Converged;
                    } else if (cost_before - new_cost) < POLISHING * cost_before {
                        // Near the minimum the Hessian barely changes from one state to the
                        // next: chord steps on this factorisation.
                        let llt = LltRef::new(&symbolic_llt, &l_values);
                        let mut last_decrease = cost_before - new_cost;
                        for _ in 0..config.chord_steps {
                            chord_steps += 1;
                            let gradient = self.gradient(&var, dim);
                            let mut step = pattern.descent_rhs(&gradient);
                            llt.solve_in_place_with_conj(
                                Conj::No,
                                step.as_mut(),
                                par,
                                MemStack::new(&mut solve_mem),
                            );
                            pvmap_core::cpu::clear_upper_vector_state_everywhere();
                            // The model's decrease ½ gᵀ (H + λD)⁻¹ g = −½ gᵀ δ.
                            let predicted = -0.5 * pattern.dot_in_order(&gradient, &step);
                            let previous = self.poses.clone();
                            self.retract(&var, &pattern.position, &step);
                            let chord_cost = self.cost();
                            let decrease = cost - chord_cost;
                            let lowered = chord_cost.is_finite() && decrease > 0.0;
                            if lowered {
                                cost = chord_cost;
                                history.push(cost);
                            } else {
                                self.poses = previous;
                            }
                            if small(predicted, cost)
                                || (lowered && small(decrease, cost + decrease))
                            {
                                status = SolverStatus::Converged;
                                break;
                            }
                            if !lowered || decrease > 0.25 * last_decrease {
                                // Too slow to beat a fresh factorisation.
                                break;
                            }
                            last_decrease = decrease;
                        }
                    }
                    break;
                }
                self.poses = previous;
                lambda *= 4.0;
                rejections += 1;
                if iterations >= config.max_iterations {
                    break;
                }
            }
            if status == SolverStatus::Converged {
                break;
            }
            if !accepted {
                // Either the cap was reached mid-search, or no damping lowers the cost: the
                // state is the best found (for the latter, a minimum to numerical precision).
                if rejections >= 20 {
                    status = SolverStatus::Stalled;
                }
                break;
            }
        }
        Ok(SolverReport {
            status,
            iterations,
            chord_steps,
            cost_history: history,
            setup_seconds,
            factor_entries: symbolic_llt.len_val(),
        })
    }
}

/// An accepted step that lowers the cost by less than this fraction starts chord steps.
const POLISHING: f64 = 1e-3;
