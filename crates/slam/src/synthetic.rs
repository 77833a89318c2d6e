//! Synthetic pose graphs of any size with known ground truth, for scaling benchmarks and tests.
//!
//! [`sphere_graph`] builds the graph g2o's `create_sphere` tool popularised (and from which
//! `sphere2500.g2o` comes): a robot walks rings of constant latitude around a sphere, one node
//! per step; odometry edges join consecutive nodes and loop edges join each node to the node
//! beneath it on the previous ring. Measurements are the true relative poses perturbed by
//! Gaussian noise in the tangent space (`[ρ; ω]`, right perturbation, see [`crate::lie`]); the
//! initial estimate chains the noisy odometry, so it drifts as a real one does.

use nalgebra::{Matrix6, UnitQuaternion, Vector3, Vector6};
use pvmap_core::rng::Rng;

use crate::lie::{self, Se3};
use crate::pose_graph::{Edge, PoseGraph, RobustKernel};

/// Shape and noise of a [`sphere_graph`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphereGraphConfig {
    /// Number of nodes (at least 2).
    pub nodes: usize,
    /// Nodes on each ring (the last ring may be partial).
    pub nodes_per_ring: usize,
    /// Sphere radius in metres.
    pub radius_m: f64,
    /// Standard deviation of each translation component of a measurement, metres.
    pub translation_sigma_m: f64,
    /// Standard deviation of each rotation component of a measurement, radians.
    pub rotation_sigma_rad: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for SphereGraphConfig {
    /// 2500 nodes on 50 rings of radius 100 m with 0.05 m / 0.01 rad noise (g2o's defaults
    /// give `sphere2500`-like graphs).
    fn default() -> Self {
        Self {
            nodes: 2500,
            nodes_per_ring: 50,
            radius_m: 100.0,
            translation_sigma_m: 0.05,
            rotation_sigma_rad: 0.01,
            seed: 1,
        }
    }
}

/// A synthetic graph and the poses it was made from.
#[derive(Debug, Clone)]
pub struct SyntheticGraph {
    /// The graph; its poses are the chained noisy odometry.
    pub graph: PoseGraph,
    /// The true `world_from_node` of every node.
    pub ground_truth: Vec<Se3>,
}

/// Builds a sphere graph (see the module doc). Node 0 is fixed.
///
/// ```
/// use pvmap_slam::synthetic::{sphere_graph, SphereGraphConfig};
/// let g = sphere_graph(&SphereGraphConfig { nodes: 200, nodes_per_ring: 20, ..Default::default() });
/// assert_eq!(g.graph.poses().len(), 200);
/// assert_eq!(g.graph.edges().len(), 199 + 180); // odometry, then one loop edge per node past ring 1
/// ```
pub fn sphere_graph(config: &SphereGraphConfig) -> SyntheticGraph {
    let n = config.nodes.max(2);
    let per_ring = config.nodes_per_ring.max(3);
    let rings = n.div_ceil(per_ring);
    let mut ground_truth = Vec::with_capacity(n);
    for k in 0..n {
        let (ring, step) = (k / per_ring, k % per_ring);
        // Latitude from near the south pole to near the north pole; longitude around the ring.
        let polar = std::f64::consts::PI * (ring as f64 + 1.0) / (rings as f64 + 1.0);
        let azimuth = std::f64::consts::TAU * step as f64 / per_ring as f64;
        let position = Vector3::new(
            polar.sin() * azimuth.cos(),
            polar.sin() * azimuth.sin(),
            -polar.cos(),
        ) * config.radius_m;
        // The robot faces along the ring (x forward), z out of the sphere.
        let up = position.normalize();
        let forward = Vector3::new(-azimuth.sin(), azimuth.cos(), 0.0);
        let left = up.cross(&forward);
        let rotation = nalgebra::Rotation3::from_basis_unchecked(&[forward, left, up]);
        ground_truth.push(Se3::from_parts(
            position.into(),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ));
    }
    let mut rng = Rng::new(config.seed);
    let (st, sr) = (
        config.translation_sigma_m.max(0.0),
        config.rotation_sigma_rad.max(0.0),
    );
    // Noise-free graphs still get a finite information (that of 1 µm / 1 µrad).
    let (wt, wr) = (1.0 / st.max(1e-6).powi(2), 1.0 / sr.max(1e-6).powi(2));
    let information = Matrix6::from_diagonal(&Vector6::new(wt, wt, wt, wr, wr, wr));
    let mut noisy = |from: usize, to: usize| {
        let truth = ground_truth[from].inverse() * ground_truth[to];
        let xi = Vector6::new(
            st * rng.normal(),
            st * rng.normal(),
            st * rng.normal(),
            sr * rng.normal(),
            sr * rng.normal(),
            sr * rng.normal(),
        );
        Edge {
            from,
            to,
            measurement: truth * lie::exp(&xi),
            information,
            kernel: RobustKernel::None,
        }
    };
    let mut edges: Vec<Edge> = (1..n).map(|k| noisy(k - 1, k)).collect();
    for k in per_ring..n {
        edges.push(noisy(k - per_ring, k));
    }
    let mut poses = Vec::with_capacity(n);
    poses.push(ground_truth[0]);
    for e in edges.iter().take(n - 1) {
        let next = poses[e.from] * e.measurement;
        poses.push(next);
    }
    let mut fixed = vec![false; n];
    fixed[0] = true;
    SyntheticGraph {
        graph: PoseGraph {
            poses,
            fixed,
            edges,
        },
        ground_truth,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose_graph::SolverConfig;

    #[test]
    fn noise_free_graph_has_zero_cost_at_the_truth_and_the_odometry_is_the_truth() {
        // Expect: with no noise every residual at the true poses vanishes, and chaining the
        // odometry reproduces them.
        let g = sphere_graph(&SphereGraphConfig {
            nodes: 300,
            nodes_per_ring: 30,
            translation_sigma_m: 0.0,
            rotation_sigma_rad: 0.0,
            ..Default::default()
        });
        for (p, t) in g.graph.poses.iter().zip(&g.ground_truth) {
            assert!((p.translation.vector - t.translation.vector).norm() < 1e-9);
        }
        let mut at_truth = g.graph.clone();
        at_truth.poses.clone_from(&g.ground_truth);
        for e in &at_truth.edges {
            assert!(at_truth.residual(e).norm() < 1e-6);
        }
        // Odometry steps on a ring are 2πr·sin(polar)/30 long: well under the ring's length.
        let step =
            (g.ground_truth[1].translation.vector - g.ground_truth[0].translation.vector).norm();
        assert!(step > 0.1 && step < 100.0, "{step}");
    }

    #[test]
    fn optimisation_pulls_drifted_odometry_back_towards_the_truth() {
        // Expect: the noisy chain drifts; optimising the loop edges brings the mean position
        // error down by at least 3×, and the cost to about half the number of residual terms.
        let g = sphere_graph(&SphereGraphConfig {
            nodes: 600,
            nodes_per_ring: 30,
            ..Default::default()
        });
        let error = |poses: &[Se3]| {
            poses
                .iter()
                .zip(&g.ground_truth)
                .map(|(p, t)| (p.translation.vector - t.translation.vector).norm())
                .sum::<f64>()
                / poses.len() as f64
        };
        let before = error(&g.graph.poses);
        let mut graph = g.graph.clone();
        graph.optimize(&SolverConfig::default()).unwrap();
        let after = error(&graph.poses);
        assert!(after * 3.0 < before, "{before} -> {after}");
        // χ² at the optimum ≈ (measurements − unknowns) = 6·(edges − free nodes).
        let dof = 6.0 * (graph.edges.len() as f64 - 599.0);
        let chi2 = 2.0 * graph.cost();
        assert!(chi2 > 0.5 * dof && chi2 < 1.5 * dof, "χ² {chi2}, dof {dof}");
    }
}
