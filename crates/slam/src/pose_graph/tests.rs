//! Tests of the pose graph and its solver.

use super::pattern::BlockPattern;
use super::*;
use pvmap_core::rng::Rng;

fn random_pose(rng: &mut Rng, scale: f64) -> Se3 {
    lie::exp(&Vector6::from_fn(|_, _| rng.range(-scale, scale)))
}

/// The block pattern in elimination order holds every block where a dense assembly in
/// variable order puts it (random graph, a fixed node, blocks of random values).
#[test]
fn block_pattern_places_every_block() {
    let mut rng = Rng::new(11);
    let n = 25;
    let var: Vec<usize> = (0..n)
        .map(|i| {
            if i == 3 {
                usize::MAX
            } else if i < 3 {
                i
            } else {
                i - 1
            }
        })
        .collect();
    let n_vars = n - 1;
    let mut edges = Vec::new();
    for k in 0..60 {
        let from = if k < n - 1 { k } else { rng.below(n) };
        let to = if k < n - 1 { k + 1 } else { rng.below(n) };
        if from != to {
            edges.push(Edge {
                from,
                to,
                measurement: Se3::identity(),
                information: Matrix6::identity(),
                kernel: RobustKernel::None,
            });
        }
    }
    let pattern = BlockPattern::new(&edges, &var, n_vars).unwrap();
    let dim = 6 * n_vars;
    let mut values = vec![0.0; pattern.len()];
    let mut dense = nalgebra::DMatrix::<f64>::zeros(dim, dim);
    let mut add = |a: usize, b: usize, block: Matrix6<f64>| {
        pattern.add(&mut values, a, b, &block);
        let mut view = dense.view_mut((6 * a, 6 * b), (6, 6));
        view += block;
        if a != b {
            let mut view = dense.view_mut((6 * b, 6 * a), (6, 6));
            view += block.transpose();
        }
    };
    for e in &edges {
        let (a, b) = (var[e.from], var[e.to]);
        let random = |rng: &mut Rng| Matrix6::from_fn(|_, _| rng.range(-1.0, 1.0));
        for v in [a, b] {
            if v != usize::MAX {
                let m = random(&mut rng);
                add(v, v, m + m.transpose());
            }
        }
        if a != usize::MAX && b != usize::MAX {
            add(a, b, random(&mut rng));
        }
    }
    // Read the pattern back into variable order: entry (i, j) of the upper triangle in
    // elimination order is H[(var of i, var of j)].
    let mut variable_of = vec![0; n_vars];
    for (v, &p) in pattern.position.iter().enumerate() {
        variable_of[p] = v;
    }
    let scalar = |i: usize| 6 * variable_of[i / 6] + i % 6;
    let mut back = nalgebra::DMatrix::<f64>::zeros(dim, dim);
    let col_ptr = pattern.symbolic.col_ptr();
    let row_idx = pattern.symbolic.row_idx();
    for col in 0..dim {
        for k in col_ptr[col]..col_ptr[col + 1] {
            let row = row_idx[k];
            assert!(row <= col, "upper triangle only");
            back[(scalar(row), scalar(col))] = values[k];
            back[(scalar(col), scalar(row))] = values[k];
        }
    }
    assert!((back - &dense).abs().max() < 1e-12);
    assert_eq!(pattern.diagonal.len(), dim);
    for (i, &k) in pattern.diagonal.iter().enumerate() {
        assert_eq!(row_idx[k], i);
    }
}

/// Chord steps reach plain Levenberg–Marquardt's optimum, in fewer factorisations
/// (a noisy 600-node sphere from its chained odometry).
#[test]
fn chord_steps_reach_the_same_optimum() {
    use crate::synthetic::{sphere_graph, SphereGraphConfig};
    let graph = sphere_graph(&SphereGraphConfig {
        nodes: 600,
        nodes_per_ring: 30,
        rotation_sigma_rad: 0.02,
        seed: 4,
        ..SphereGraphConfig::default()
    })
    .graph;
    let (mut plain, mut chord) = (graph.clone(), graph);
    let plain_report = plain
        .optimize(&SolverConfig {
            chord_steps: 0,
            ..SolverConfig::default()
        })
        .unwrap();
    let chord_report = chord.optimize(&SolverConfig::default()).unwrap();
    assert_eq!(plain_report.status, SolverStatus::Converged);
    assert_eq!(chord_report.status, SolverStatus::Converged);
    assert_eq!(plain_report.chord_steps, 0);
    assert!(chord_report.chord_steps > 0, "{chord_report:?}");
    assert!(
        chord_report.iterations < plain_report.iterations,
        "{chord_report:?}"
    );
    let (a, b) = (plain.cost(), chord.cost());
    assert!((a - b).abs() < 1e-5 + 1e-9 * a, "plain {a}, chord {b}");
    for (p, q) in plain.poses.iter().zip(&chord.poses) {
        assert!(lie::log(&(p.inverse() * q)).norm() < 1e-5);
    }
}

/// Analytic Jacobians of the residual agree with central differences (small residuals).
#[test]
fn jacobians_match_finite_differences() {
    let mut rng = Rng::new(3);
    for _ in 0..20 {
        let ti = random_pose(&mut rng, 1.0);
        let tj = random_pose(&mut rng, 1.0);
        let truth = ti.inverse() * tj;
        let z = truth * lie::exp(&Vector6::from_fn(|_, _| rng.range(-0.05, 0.05)));
        let r_of = |a: &Se3, b: &Se3| lie::log(&(z.inverse() * a.inverse() * b));
        let r = r_of(&ti, &tj);
        let jr = lie::right_jacobian_inverse(&r);
        let jj = jr;
        let ji = -jr * lie::adjoint(&(tj.inverse() * ti));
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let num_j =
                (r_of(&ti, &(tj * lie::exp(&d))) - r_of(&ti, &(tj * lie::exp(&-d)))) / (2.0 * h);
            let num_i =
                (r_of(&(ti * lie::exp(&d)), &tj) - r_of(&(ti * lie::exp(&-d)), &tj)) / (2.0 * h);
            assert!((num_j - jj.column(k)).norm() < 1e-4, "∂r/∂δj column {k}");
            assert!((num_i - ji.column(k)).norm() < 1e-4, "∂r/∂δi column {k}");
        }
    }
}

/// A noisy chain with one loop closure converges to the ground truth it was made from.
#[test]
fn recovers_a_loop() {
    let mut rng = Rng::new(5);
    let truth: Vec<Se3> = (0..20)
        .map(|k| {
            let a = k as f64 * std::f64::consts::TAU / 20.0;
            Se3::new(
                nalgebra::Vector3::new(3.0 * a.cos(), 3.0 * a.sin(), 0.0),
                nalgebra::Vector3::new(0.0, 0.0, a),
            )
        })
        .collect();
    let mut graph = PoseGraph::default();
    let mut drift = truth[0];
    for (k, t) in truth.iter().enumerate() {
        if k > 0 {
            drift = drift
                * (truth[k - 1].inverse() * t)
                * lie::exp(&Vector6::from_fn(|_, _| rng.range(-0.02, 0.02)));
        }
        graph.add_node(if k == 0 { *t } else { drift }, k == 0);
    }
    let info = Matrix6::identity() * 100.0;
    for k in 0..20 {
        let (i, j) = (k, (k + 1) % 20);
        graph
            .add_edge(Edge {
                from: i,
                to: j,
                measurement: truth[i].inverse() * truth[j],
                information: info,
                kernel: RobustKernel::None,
            })
            .unwrap();
    }
    let before = graph.cost();
    let report = graph.optimize(&SolverConfig::default()).unwrap();
    assert_eq!(report.status, SolverStatus::Converged);
    assert!(
        graph.cost() < 1e-12 * before.max(1.0),
        "{} → {}",
        before,
        graph.cost()
    );
    for (p, t) in graph.poses.iter().zip(&truth) {
        assert!((p.translation.vector - t.translation.vector).norm() < 1e-6);
    }
    assert!(report.cost_history.windows(2).all(|w| w[1] <= w[0]));
}

/// With a wrong loop closure (5 m off), least squares drags the chain; DCS keeps it within
/// centimetres of the truth.
#[test]
fn dcs_rejects_a_wrong_loop_closure() {
    let truth: Vec<Se3> = (0..15)
        .map(|k| Se3::translation(0.5 * k as f64, 0.0, 0.0))
        .collect();
    let solve = |kernel: RobustKernel| {
        let mut graph = PoseGraph::default();
        for (k, t) in truth.iter().enumerate() {
            graph.add_node(*t, k == 0);
        }
        let info = Matrix6::identity() * 100.0;
        for k in 0..14 {
            graph
                .add_edge(Edge {
                    from: k,
                    to: k + 1,
                    measurement: truth[k].inverse() * truth[k + 1],
                    information: info,
                    kernel,
                })
                .unwrap();
        }
        // Claims node 14 sits at node 0 + 2 m, while it is at 7 m.
        graph
            .add_edge(Edge {
                from: 0,
                to: 14,
                measurement: Se3::translation(2.0, 0.0, 0.0),
                information: info,
                kernel,
            })
            .unwrap();
        graph.optimize(&SolverConfig::default()).unwrap();
        graph
            .poses
            .iter()
            .zip(&truth)
            .map(|(p, t)| (p.translation.vector - t.translation.vector).norm())
            .fold(0.0, f64::max)
    };
    let plain = solve(RobustKernel::None);
    let dcs = solve(RobustKernel::Dcs(1.0));
    assert!(plain > 1.0, "least squares should be wrecked: {plain}");
    assert!(dcs < 0.05, "DCS error {dcs}");
}

/// Robust kernels down-weight large errors and agree with least squares for small ones.
#[test]
fn kernels() {
    assert_eq!(RobustKernel::Huber(1.0).cost(0.25), 0.25);
    assert!((RobustKernel::Huber(1.0).cost(100.0) - 19.0).abs() < 1e-12);
    assert!(RobustKernel::Cauchy(1.0).weight(100.0) < 0.01);
    assert_eq!(RobustKernel::None.weight(1e6), 1.0);
    assert_eq!(RobustKernel::Dcs(1.0).weight(0.5), 1.0);
    assert!((RobustKernel::Dcs(1.0).weight(99.0) - 0.0004).abs() < 1e-12);
    // DCS's cost is continuous at Φ and its slope there is 1 (the weight).
    let (phi, h) = (2.0, 1e-6);
    let k = RobustKernel::Dcs(phi);
    assert!(((k.cost(phi + h) - k.cost(phi - h)) / (2.0 * h) - 1.0).abs() < 1e-4);
}
