//! g2o pose-graph files (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, FIX): any bytes give a graph or an
//! error; a parsed graph writes back and parses again, and a small one optimises without a
//! panic.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pvmap::slam::g2o::{parse_g2o, InformationPolicy};
use pvmap::slam::SolverConfig;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    for policy in [InformationPolicy::Reject, InformationPolicy::Repair] {
        if let Ok(mut g) = parse_g2o(text, Path::new("graph.g2o"), policy) {
            let _ = g.g2o_chi2();
            let written = g.to_g2o_string();
            parse_g2o(&written, Path::new("again.g2o"), InformationPolicy::Repair)
                .expect("a written graph parses");
            if g.graph.poses.len() <= 16 {
                let config = SolverConfig {
                    max_iterations: 3,
                    ..SolverConfig::default()
                };
                let _ = g.graph.optimize(&config);
            }
        }
    }
});
