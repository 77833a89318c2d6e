//! `pvmap bench posegraph`: a g2o file's optimisation, or the synthetic scaling table.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{ensure, Result};

use super::PosegraphArgs;

pub(super) fn run_posegraph(args: &PosegraphArgs) -> Result<ExitCode> {
    use anyhow::Context;
    use pvmap::slam::g2o::{read_g2o, InformationPolicy};
    use pvmap::slam::SolverConfig;
    let Some(file) = &args.file else {
        if let Some(out) = &args.write_synthetic {
            use pvmap::slam::synthetic::{sphere_graph, SphereGraphConfig};
            let [nodes] = args.synthetic.as_slice() else {
                anyhow::bail!("--write-synthetic takes one --synthetic size");
            };
            let g = sphere_graph(&SphereGraphConfig {
                nodes: *nodes,
                translation_sigma_m: args.translation_noise_m,
                rotation_sigma_rad: args.rotation_noise_rad,
                seed: args.seed,
                ..SphereGraphConfig::default()
            });
            pvmap::slam::g2o::G2oGraph::from_pose_graph(g.graph).write(out)?;
            println!(
                "wrote {} ({nodes} nodes, noise {} m / {} rad, seed {})",
                out.display(),
                args.translation_noise_m,
                args.rotation_noise_rad,
                args.seed
            );
            return Ok(ExitCode::SUCCESS);
        }
        return run_posegraph_scaling(args);
    };
    let policy = if args.repair {
        InformationPolicy::Repair
    } else {
        InformationPolicy::Reject
    };
    let start = Instant::now();
    let mut g = read_g2o(file, policy).with_context(|| format!("reading {}", file.display()))?;
    let read_s = start.elapsed().as_secs_f64();
    let (chi2_before, cost_before) = (g.g2o_chi2(), g.graph.cost());
    let start = Instant::now();
    if args.chordal {
        pvmap::slam::chordal_initialize(&mut g.graph)?;
        println!(
            "chordal initialisation {:.3} s, g2o_chi2 {:.6}",
            start.elapsed().as_secs_f64(),
            g.g2o_chi2()
        );
    }
    let solver = SolverConfig {
        max_iterations: args.max_iterations,
        parallel_factorisation: args.parallel_factorisation,
        chord_steps: args.chord_steps,
        ..SolverConfig::default()
    };
    let report = g.graph.optimize(&solver)?;
    let solve_s = start.elapsed().as_secs_f64();
    println!(
        "{}: {} poses, {} edges ({} repaired), read in {:.3} s",
        file.display(),
        g.graph.poses().len(),
        g.graph.edges().len(),
        g.repaired,
        read_s
    );
    println!(
        "status {:?}, iterations {} (+{} chord steps), solve_s {:.3} (factorisation on {})",
        report.status,
        report.iterations,
        report.chord_steps,
        solve_s,
        factorisation_threads(args)
    );
    println!(
        "g2o_chi2 {chi2_before:.6} -> {:.6} (sum e'We, e = [dt; q_vec])",
        g.g2o_chi2()
    );
    println!("pvmap_cost {cost_before:.6} -> {:.6} (1/2 sum r'Wr, r = Log(Z^-1 Ti^-1 Tj) = [rho; omega])", g.graph.cost());
    if let Some(out) = &args.out {
        g.write(out)?;
    }
    if !args.no_certificate {
        print_certificate(&g.graph, &solver)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Certifies the solution (`pvmap_slam::certificate`) on a copy and prints the outcome (the
/// solution's gap in SE-Sync's cost to the certified bound); where it is not certified, solves
/// again from the chordal initialisation and certifies that (`optimize_certified`'s escalation).
fn print_certificate(
    graph: &pvmap::slam::PoseGraph,
    solver: &pvmap::slam::SolverConfig,
) -> Result<()> {
    use pvmap::slam::certificate::{certify, chordal_restart, CertifyConfig};
    let config = CertifyConfig::default();
    let start = Instant::now();
    let mut refined = graph.clone();
    let c = certify(&mut refined, &config)?;
    print_one("solution", &c, &config, start.elapsed().as_secs_f64());
    if c.certified {
        // pvmap's own cost is not SE-Sync's: LM from the certified point tells whether the
        // solution is the optimum of pvmap's cost in the certified optimum's basin.
        let mut from_certified = refined;
        from_certified.optimize(solver)?;
        let (own, there) = (graph.cost(), from_certified.cost());
        println!(
            "pvmap_cost of the solution {own:.6}, of LM from the certified point {there:.6} (relative difference {:.2e}{})",
            (own - there) / there.abs().max(f64::MIN_POSITIVE),
            if own <= there * (1.0 + 1e-6) { ": the certified basin" } else { ": another basin" }
        );
        return Ok(());
    }
    // The escalation `optimize_certified` makes: once more from the chordal start.
    let start = Instant::now();
    let (restarted, _, r) = chordal_restart(graph, solver, &config)?;
    print_one(
        "chordal restart",
        &r,
        &config,
        start.elapsed().as_secs_f64(),
    );
    println!(
        "pvmap_cost of the solution {:.6}, of the chordal restart {:.6}: {}",
        graph.cost(),
        restarted.cost(),
        match (r.certified, r.lower_bound) {
            (true, Some(lower)) => format!(
                "the solution is a local minimum, {:.2}% above the certified optimum in SE-Sync's cost",
                100.0 * (c.cost_refined - lower) / lower.abs().max(f64::MIN_POSITIVE)
            ),
            _ => "neither certified".to_string(),
        }
    );
    Ok(())
}

fn print_one(
    what: &str,
    c: &pvmap::slam::certificate::Certificate,
    config: &pvmap::slam::certificate::CertifyConfig,
    seconds: f64,
) {
    println!(
        "{what}: chordal cost (SE-Sync's) {:.6} -> {:.6} after {} refinement steps, stationarity {:.2e}, dual {:.6}",
        c.cost_given, c.cost_refined, c.refine_iterations, c.stationarity, c.dual
    );
    match (c.lower_bound, c.failed_shift) {
        (Some(lower), _) => println!(
            "{what}: certificate CERTIFIED, every pose set costs >= {lower:.6} (shift {:.3e}, at most {:.0e} x {:.3e}); \
             refined point within {:.2e} of the optimum, the solution's chordal gap {:.3e} ({seconds:.3} s)",
            c.shift,
            config.tolerance,
            c.scale,
            (c.cost_refined - lower) / lower.abs().max(f64::MIN_POSITIVE),
            (c.cost_given - lower) / lower.abs().max(f64::MIN_POSITIVE),
        ),
        (None, failed) => println!(
            "{what}: certificate NOT certified, the rotation shift S needs to be PSD in ({}, {:.3e}] (scale {:.3e}) ({seconds:.3} s)",
            failed.map_or("?".into(), |u| format!("{u:.3e}")),
            c.shift,
            c.scale
        ),
    }
}

/// Time per iteration against graph size on synthetic sphere graphs.
pub(super) fn run_posegraph_scaling(args: &PosegraphArgs) -> Result<ExitCode> {
    use pvmap::slam::synthetic::{sphere_graph, SphereGraphConfig};
    use pvmap::slam::SolverConfig;
    println!(
        "synthetic sphere graphs, 50 nodes a ring, noise 0.05 m / 0.01 rad, LM from the chained \
         odometry, {} threads, factorisation on {}",
        rayon::current_num_threads(),
        factorisation_threads(args)
    );
    println!(
        "| nodes | edges | iterations | chord steps | setup s | per iteration ms | per iteration per node µs \
         | factor entries | final χ²/dof | status |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    for &nodes in &args.synthetic {
        ensure!(
            nodes >= 2,
            "--synthetic: a graph needs at least 2 nodes, got {nodes}"
        );
        let mut g = sphere_graph(&SphereGraphConfig {
            nodes,
            translation_sigma_m: args.translation_noise_m,
            rotation_sigma_rad: args.rotation_noise_rad,
            seed: args.seed,
            ..SphereGraphConfig::default()
        })
        .graph;
        let start = Instant::now();
        let report = g.optimize(&SolverConfig {
            max_iterations: args.max_iterations,
            parallel_factorisation: args.parallel_factorisation,
            chord_steps: args.chord_steps,
            ..SolverConfig::default()
        })?;
        let total_s = start.elapsed().as_secs_f64();
        // Per factorisation, its chord steps included.
        let per_iteration_s = (total_s - report.setup_seconds) / report.iterations.max(1) as f64;
        let dof = 6.0 * (g.edges().len() as f64 - (nodes as f64 - 1.0));
        println!(
            "| {nodes} | {} | {} | {} | {:.3} | {:.2} | {:.2} | {} | {:.3} | {:?} |",
            g.edges().len(),
            report.iterations,
            report.chord_steps,
            report.setup_seconds,
            per_iteration_s * 1e3,
            per_iteration_s * 1e6 / nodes as f64,
            report.factor_entries,
            2.0 * g.cost() / dof,
            report.status
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// How many threads the factorisation runs on, in words.
fn factorisation_threads(args: &PosegraphArgs) -> String {
    if args.parallel_factorisation {
        format!("{} threads", rayon::current_num_threads())
    } else {
        "one thread".into()
    }
}
