//! Pose graphs from g2o files: the standard benchmarks reach their published optima, files
//! round trip, and bad input is named.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../../../tests/common/data.rs"]
mod common;

use pvmap_slam::g2o::{parse_g2o, read_g2o, InformationPolicy};
use pvmap_slam::{SolverConfig, SolverStatus};

/// sphere2500 and parking-garage reach the optima SE-Sync reports (g2o χ² 727.149 and 1.2387).
#[test]
fn benchmark_graphs_reach_published_optima() {
    for (name, optimum, tolerance) in [
        ("sphere2500.g2o", 727.149, 0.01),
        ("parking-garage.g2o", 1.2387, 1e-3),
    ] {
        let Some(path) = common::shared_data(&format!("posegraphs/{name}")) else {
            return;
        };
        let mut g = read_g2o(&path, InformationPolicy::Reject).unwrap();
        let report = g.graph.optimize(&SolverConfig::default()).unwrap();
        assert_eq!(report.status, SolverStatus::Converged, "{name}");
        let chi2 = g.g2o_chi2();
        assert!(
            (chi2 - optimum).abs() < tolerance,
            "{name}: χ² {chi2} vs {optimum}"
        );
        assert!(
            report.cost_history.windows(2).all(|w| w[1] <= w[0]),
            "{name}: cost rose"
        );
    }
}

/// On the benchmark graphs (sphere2500, parking-garage, smallGrid3D), chord steps reach plain
/// Levenberg–Marquardt's g2o χ² to 1e-5 relative, with no more factorisations, and fewer on
/// sphere2500 (7 → 5 on this solver).
#[test]
fn chord_steps_reach_plain_lm_optima_on_benchmarks() {
    for name in ["sphere2500.g2o", "parking-garage.g2o", "smallGrid3D.g2o"] {
        let Some(path) = common::shared_data(&format!("posegraphs/{name}")) else {
            return;
        };
        let solve = |chord_steps: usize| {
            let mut g = read_g2o(&path, InformationPolicy::Reject).unwrap();
            let report = g
                .graph
                .optimize(&SolverConfig {
                    chord_steps,
                    ..SolverConfig::default()
                })
                .unwrap();
            assert_eq!(report.status, SolverStatus::Converged, "{name}");
            (g.g2o_chi2(), report.iterations)
        };
        let (plain, plain_iterations) = solve(0);
        let (chord, chord_iterations) = solve(4);
        assert!(
            (plain - chord).abs() <= 1e-5 * plain,
            "{name}: χ² {chord} with chord steps, {plain} without"
        );
        assert!(chord_iterations <= plain_iterations, "{name}");
        if name == "sphere2500.g2o" {
            assert!(chord_iterations < plain_iterations, "{name}");
        }
    }
}

/// The bundled tiny grid optimises, and write → read keeps every pose to 1e-12.
#[test]
fn tiny_grid_round_trip() {
    let mut g = read_g2o(common::fixture("tinyGrid3D.g2o"), InformationPolicy::Reject).unwrap();
    assert_eq!((g.graph.poses().len(), g.graph.edges().len()), (9, 11));
    let before = g.g2o_chi2();
    g.graph.optimize(&SolverConfig::default()).unwrap();
    assert!(g.g2o_chi2() < 0.1 * before);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.g2o");
    g.write(&path).unwrap();
    let back = read_g2o(&path, InformationPolicy::Reject).unwrap();
    assert_eq!(back.ids, g.ids);
    for (a, b) in back.graph.poses().iter().zip(g.graph.poses()) {
        assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-12);
    }
    assert_eq!(back.g2o_information, g.g2o_information);
}

const IDENTITY_INFO: &str = "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1";

/// An information matrix that is not positive definite is refused naming file, line and edge,
/// or repaired on request.
#[test]
fn non_positive_definite_information() {
    let text = format!(
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {}\n",
        "1 0 0 0 0 0 1 0 0 0 0 -1 0 0 0 1 0 0 1 0 1"
    );
    let e = parse_g2o(&text, "bad.g2o".as_ref(), InformationPolicy::Reject)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("bad.g2o:3:") && e.contains("edge 0 → 1") && e.contains("positive definite"),
        "{e}"
    );
    let g = parse_g2o(&text, "bad.g2o".as_ref(), InformationPolicy::Repair).unwrap();
    assert_eq!(g.repaired, 1);
    assert!(g.graph.edges()[0].information.cholesky().is_some());
}

/// Edges before vertices, missing vertices composed from odometry, FIX, and bad lines.
#[test]
fn file_variants_and_errors() {
    let text = format!(
        "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {IDENTITY_INFO}\nEDGE_SE3:QUAT 1 2 1 0 0 0 0 0 1 {IDENTITY_INFO}\nVERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nFIX 0\n"
    );
    let g = parse_g2o(&text, "v.g2o".as_ref(), InformationPolicy::Reject).unwrap();
    assert_eq!(g.graph.poses().len(), 3);
    assert!(
        (g.graph.poses()[2].translation.x - 2.0).abs() < 1e-12,
        "vertex 2 composed from odometry"
    );
    assert!(g.graph.fixed()[0]);
    let e = parse_g2o(
        "VERTEX_SE3:QUAT 0 0 0 x 0 0 0 1\n",
        "b.g2o".as_ref(),
        InformationPolicy::Reject,
    )
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("b.g2o:1:") && e.contains("\"x\""), "{e}");
    let e = parse_g2o(
        "VERTEX_SE3:QUAT 0 0 0 0\n",
        "c.g2o".as_ref(),
        InformationPolicy::Reject,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("needs 8 values"), "{e}");
    let e = parse_g2o(
        "VERTEX_SE2 0 0 0 0\n",
        "d.g2o".as_ref(),
        InformationPolicy::Reject,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("unsupported"), "{e}");
    let e = parse_g2o(
        &format!("EDGE_SE3:QUAT 5 6 1 0 0 0 0 0 1 {IDENTITY_INFO}\n"),
        "e.g2o".as_ref(),
        InformationPolicy::Reject,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("neither declared nor reachable"), "{e}");
}

/// A synthetic graph written as g2o (information converted back to g2o's coordinates) reads
/// back as the same graph: same poses, edges and cost, to rounding of the text.
#[test]
fn synthetic_graphs_write_as_g2o() {
    use pvmap_slam::g2o::G2oGraph;
    use pvmap_slam::synthetic::{sphere_graph, SphereGraphConfig};
    let g = sphere_graph(&SphereGraphConfig {
        nodes: 300,
        nodes_per_ring: 30,
        rotation_sigma_rad: 0.2,
        ..SphereGraphConfig::default()
    })
    .graph;
    let cost = g.cost();
    let (poses, edges) = (g.poses().len(), g.edges().len());
    let text = G2oGraph::from_pose_graph(g).to_g2o_string();
    let back = parse_g2o(
        &text,
        std::path::Path::new("synthetic.g2o"),
        InformationPolicy::Reject,
    )
    .unwrap();
    assert_eq!(
        (back.graph.poses().len(), back.graph.edges().len()),
        (poses, edges)
    );
    let relative = (back.graph.cost() - cost).abs() / cost;
    assert!(
        relative < 1e-6,
        "cost {cost} read back as {}",
        back.graph.cost()
    );
}

/// At full size on the benchmark graphs: sphere2500 from pvmap's solution is certified with a
/// bound equal to the refined chordal cost (SE-Sync's cost in pvmap's ω-tangent weighting:
/// 827.651792) to 1e-8; sphere_bignoise_vertex3 solved from the file's poses is a local
/// minimum the certificate refuses, and `optimize_certified`'s chordal restart is certified
/// at 746598.975 and kept (its pvmap cost below the local minimum's).
#[test]
fn benchmark_graphs_are_certified_and_a_local_minimum_is_not() {
    use pvmap_slam::certificate::{certify, optimize_certified, CertifyConfig, Route};
    let config = CertifyConfig::default();
    let Some(path) = common::shared_data("posegraphs/sphere2500.g2o") else {
        return;
    };
    let mut g = read_g2o(&path, InformationPolicy::Reject).unwrap();
    g.graph.optimize(&SolverConfig::default()).unwrap();
    let c = certify(&mut g.graph.clone(), &config).unwrap();
    let lower = c.lower_bound.expect("sphere2500 certified");
    assert!((lower - 827.651792).abs() < 1e-4, "bound {lower}");
    assert!(c.cost_refined - lower <= 1e-8 * c.cost_refined, "{c:?}");

    let Some(path) = common::shared_data("posegraphs/sphere_bignoise_vertex3.g2o") else {
        return;
    };
    let mut g = read_g2o(&path, InformationPolicy::Reject).unwrap();
    let mut local = g.graph.clone();
    local.optimize(&SolverConfig::default()).unwrap();
    let solve = optimize_certified(&mut g.graph, &SolverConfig::default(), &config).unwrap();
    assert!(!solve.own.certified);
    assert_eq!(solve.route, Route::ChordalRestart);
    let lower = solve.restart.unwrap().lower_bound.unwrap();
    assert!((lower - 746598.975).abs() < 1e-2, "bound {lower}");
    assert!(
        g.graph.cost() < 0.5 * local.cost(),
        "{} vs {}",
        g.graph.cost(),
        local.cost()
    );
}
