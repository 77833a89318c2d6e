//! Optimise a g2o pose graph: `cargo run --release --example posegraph_g2o -- FILE.g2o [OUT.g2o]`.

use anyhow::{Context, Result};
use pvmap::slam::g2o::{read_g2o, InformationPolicy};
use pvmap::slam::SolverConfig;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .context("usage: posegraph_g2o FILE.g2o [OUT.g2o]")?;
    let mut file = read_g2o(&path, InformationPolicy::Repair)?;
    let before = file.graph.cost();
    let report = file.graph.optimize(&SolverConfig::default())?;
    println!(
        "{} nodes, {} edges: cost {before:.4} → {:.4} in {} iterations ({:?})",
        file.graph.poses().len(),
        file.graph.edges().len(),
        file.graph.cost(),
        report.iterations,
        report.status
    );
    if let Some(out) = args.next() {
        file.write(&out)?;
    }
    Ok(())
}
