//! The certificate against a dense eigen-decomposition: a certified optimum, a refused local
//! minimum with its chordal restart, and the graphs it cannot certify.

use super::*;
use crate::synthetic::{sphere_graph, SphereGraphConfig};
use nalgebra::DMatrix;

fn graph(nodes: usize, rotation_sigma_rad: f64, seed: u64) -> PoseGraph {
    sphere_graph(&SphereGraphConfig {
        nodes,
        translation_sigma_m: 0.1,
        rotation_sigma_rad,
        seed,
        ..SphereGraphConfig::default()
    })
    .graph
}

fn dense(upper: &[Triplet<usize, usize, f64>], size: usize) -> DMatrix<f64> {
    let mut m = DMatrix::<f64>::zeros(size, size);
    for t in upper {
        m[(t.row, t.col)] += t.val;
        if t.row != t.col {
            m[(t.col, t.row)] += t.val;
        }
    }
    m
}

fn least_eigenvalue(m: DMatrix<f64>) -> f64 {
    m.symmetric_eigen()
        .eigenvalues
        .iter()
        .fold(f64::INFINITY, |a, &b| a.min(b))
}

#[test]
fn data_matrix_gives_the_chordal_cost_and_a_certified_optimum_a_psd_certificate() {
    // Expect: tr(X M Xᵀ) is the edge-by-edge chordal cost (1e-9 relative); after LM and
    // the refinement on a 90-node sphere with 0.05 rad noise the certificate holds, the
    // dense eigen-decomposition of S agrees (least eigenvalue ≥ −1e-8 of its scale, the
    // rows of X in its null space) and the bound is the refined cost to 1e-8.
    let mut g = graph(90, 0.05, 4);
    g.optimize(&crate::SolverConfig::default()).unwrap();
    let (m, x) = data_matrix(&g).unwrap();
    let m = dense(&m, 4 * 90);
    let quadratic: f64 = x
        .iter()
        .map(|row| {
            let v = nalgebra::DVector::from_column_slice(row);
            (v.transpose() * &m * &v)[0]
        })
        .sum();
    let cost = chordal_cost(&g).unwrap();
    assert!(
        (quadratic - cost).abs() <= 1e-9 * cost,
        "{quadratic} vs {cost}"
    );

    let c = certify(&mut g, &CertifyConfig::default()).unwrap();
    assert!(c.certified, "{c:?}");
    let lower = c.lower_bound.unwrap();
    assert!(lower <= c.cost_refined && c.cost_refined - lower <= 1e-8 * c.cost_refined);
    let s = certificate_matrix(&g).unwrap();
    let s_dense = dense(&s.upper, 4 * 90);
    for row in &s.x {
        let v = nalgebra::DVector::from_column_slice(row);
        assert!((&s_dense * &v).norm() <= 1e-6 * c.scale * v.norm());
    }
    let least = least_eigenvalue(s_dense);
    assert!(least >= -1e-8 * c.scale, "least eigenvalue {least}");
}

#[test]
fn a_local_minimum_is_not_certified_and_the_chordal_restart_is() {
    // Expect: on a 150-node sphere with 0.15 rad rotation noise, LM from the chained
    // odometry stops in a local minimum: not certified, and the dense least eigenvalue of
    // its S is clearly negative (a second algorithm); the chordal restart is certified and
    // its bound lies below the local minimum's cost, so `optimize_certified` keeps it.
    let mut g = graph(150, 0.15, 1);
    let solve = optimize_certified(
        &mut g,
        &crate::SolverConfig::default(),
        &CertifyConfig::default(),
    )
    .unwrap();
    assert_eq!(solve.route, Route::ChordalRestart);
    assert!(!solve.own.certified);
    let restart = solve.restart.unwrap();
    let lower = restart.lower_bound.unwrap();
    assert!(
        lower < solve.own.cost_refined * 0.99,
        "{lower} vs {}",
        solve.own.cost_refined
    );
    // The local minimum's own certificate matrix, densely.
    let mut local = graph(150, 0.15, 1);
    local.optimize(&crate::SolverConfig::default()).unwrap();
    refine_chordal(&mut local, 50).unwrap();
    let s = certificate_matrix(&local).unwrap();
    let least = least_eigenvalue(dense(&s.upper, 4 * 150));
    assert!(
        least < -1e-6 * solve.own.scale,
        "least eigenvalue {least}, scale {}",
        solve.own.scale
    );
}

#[test]
fn graphs_it_cannot_certify_are_errors() {
    // Expect: an empty graph, a self-loop, an edge past the nodes and two fixed nodes are
    // errors naming what is wrong.
    let config = CertifyConfig::default();
    assert!(certify(&mut PoseGraph::default(), &config).is_err());
    let mut g = graph(20, 0.01, 2);
    let mut looped = g.clone();
    looped.edges[0].to = looped.edges[0].from;
    let e = certify(&mut looped, &config).unwrap_err().to_string();
    assert!(e.contains("itself"), "{e}");
    let mut beyond = g.clone();
    beyond.edges[0].to = 99;
    let e = certify(&mut beyond, &config).unwrap_err().to_string();
    assert!(e.contains("beyond"), "{e}");
    g.fixed[0] = true;
    g.fixed[1] = true;
    let e = certify(&mut g, &config).unwrap_err().to_string();
    assert!(e.contains("fixed"), "{e}");
}
