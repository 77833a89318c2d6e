//! The mapping step of [`Slam::track`] for a new keyframe: its node and reference edge,
//! covisibility edges to the keyframes before its reference, the optional sliding-window
//! optimisation, and loop closing (candidates from [`super::loops`], verified by registration,
//! applied in one graph transaction).

use std::collections::HashMap;
use std::time::Instant;

use super::config::{COVISIBILITY_HUBER, LOCAL_WINDOW_ITERATIONS};
use super::loops::{self, GraphTransaction};
use super::{edge_information, Keyframe, KeyframeId, LoopClosure, Registration, Slam};
use crate::certificate::{optimize_certified, CertifyConfig, Route};
use crate::dense::{DenseCloud, DepthGrid};
use crate::error::Result;
use crate::features::FrameFeatures;
use crate::lie::Se3;
use crate::pose_graph::{Edge, PoseGraph, RobustKernel, SolverConfig};

impl Slam {
    pub(super) fn add_keyframe(
        &mut self,
        frame_index: usize,
        timestamp_s: f64,
        features: FrameFeatures,
        dense: DenseCloud,
        world_from_camera: Se3,
        from: Option<(usize, &Registration)>,
    ) -> Result<usize> {
        let id = self.store.next_id();
        let fixed = id == 0;
        self.graph.add_node(world_from_camera, fixed);
        if let Some((reference, reg)) = from {
            // The edge measures reference_from_new.
            let edge = Edge {
                from: reference,
                to: id,
                measurement: reg.current_from_keyframe.inverse(),
                information: edge_information(),
                kernel: RobustKernel::None,
            };
            if let Err(e) = self.graph.add_edge(edge) {
                // The graph is left as it was: no node without its keyframe.
                self.graph.truncate_nodes(id);
                return Err(e);
            }
        }
        self.store.insert(
            Keyframe {
                id: KeyframeId(id),
                frame_index,
                timestamp_s,
                features,
                dense,
            },
            &world_from_camera,
        );
        self.stats.keyframes += 1;
        Ok(id)
    }

    /// Registers the new keyframe against the few keyframes before its reference and adds an
    /// edge for each that registers: a chain with these extra links drifts less.
    pub(super) fn add_covisibility_edges(
        &mut self,
        id: usize,
        reference: usize,
        frame_index: usize,
        grid: Option<&DepthGrid>,
    ) -> Result<()> {
        let world_from_new = self.graph.poses[id];
        let count = self.config.covisibility_edges;
        let earlier: Vec<usize> = (reference.saturating_sub(count)..reference).rev().collect();
        for k in earlier {
            let guess = world_from_new.inverse() * self.graph.poses[k];
            let Ok(mut reg) = self.registrar().register(
                k,
                &self.store.get(k).features,
                &self.store.get(id).features,
                Some(&guess),
                frame_index,
            ) else {
                continue;
            };
            self.densify(k, &mut reg, grid);
            self.graph.add_edge(Edge {
                from: k,
                to: id,
                measurement: reg.current_from_keyframe.inverse(),
                information: edge_information(),
                kernel: RobustKernel::Huber(COVISIBILITY_HUBER),
            })?;
        }
        Ok(())
    }

    /// The sliding-window optimisation of [`SlamConfig::local_window`] ending at keyframe
    /// `newest`; true if it moved the poses. Keyframe 0 never moves (it fixes the gauge); a
    /// window whose solve fails leaves the poses as they were.
    pub(super) fn optimize_window(&mut self, newest: usize) -> bool {
        let Some(window) = self.config.local_window else {
            return false;
        };
        let first_free = (newest + 1).saturating_sub(window.get()).max(1);
        if first_free > newest {
            return false;
        }
        let free = |k: usize| k >= first_free && k <= newest;
        let mut local = PoseGraph::default();
        let mut index: HashMap<usize, usize> = HashMap::new();
        let mut node = |local: &mut PoseGraph, k: usize, poses: &[Se3]| -> usize {
            *index
                .entry(k)
                .or_insert_with(|| local.add_node(poses[k], !free(k)))
        };
        for k in first_free..=newest {
            node(&mut local, k, &self.graph.poses);
        }
        for e in &self.graph.edges {
            if !(free(e.from) || free(e.to)) {
                continue;
            }
            let (from, to) = (
                node(&mut local, e.from, &self.graph.poses),
                node(&mut local, e.to, &self.graph.poses),
            );
            // Copied from a valid graph; a window that cannot hold it is not solved.
            if local.add_edge(Edge { from, to, ..*e }).is_err() {
                return false;
            }
        }
        if !local.fixed.iter().any(|&f| f) {
            return false;
        }
        let config = SolverConfig {
            max_iterations: LOCAL_WINDOW_ITERATIONS,
            ..SolverConfig::default()
        };
        if local.optimize(&config).is_err() {
            return false;
        }
        for k in first_free..=newest {
            if let Some(&i) = index.get(&k) {
                self.graph.poses[k] = local.poses[i];
            }
        }
        true
    }

    /// Looks for, verifies and applies loop closures for the new keyframe `id`: the
    /// candidates that verify, in order, up to [`LoopConfig::max_closures_per_keyframe`], each
    /// become an edge, and one optimisation applies them together, inside a graph transaction:
    /// if the optimisation fails the edges and poses are taken back and tracking goes on.
    pub(super) fn close_loops(
        &mut self,
        id: usize,
        frame_index: usize,
        grid: Option<&DepthGrid>,
    ) -> Vec<LoopClosure> {
        let start = Instant::now();
        let cfg = self.config.loop_closure;
        let candidates = loops::candidates(&self.store, &self.graph.poses, id, &cfg);
        let world_from_new = self.graph.poses[id];
        let features = &self.store.get(id).features;
        let mut accepted: Vec<(usize, Registration)> = candidates
            .into_iter()
            .filter_map(|(k, spatial)| {
                let guess = spatial.then(|| world_from_new.inverse() * self.graph.poses[k]);
                self.register(k, features, guess.as_ref(), frame_index)
                    .ok()
                    .filter(|reg| reg.inliers >= cfg.min_inliers)
                    .map(|reg| (k, reg))
            })
            .take(cfg.max_closures_per_keyframe.max(1))
            .collect();
        for (k, reg) in &mut accepted {
            self.densify(*k, reg, grid);
        }
        if accepted.is_empty() {
            return Vec::new();
        }
        let mut transaction = GraphTransaction::begin(&mut self.graph);
        for (k, reg) in &accepted {
            let edge = Edge {
                from: *k,
                to: id,
                measurement: reg.current_from_keyframe.inverse(),
                information: edge_information(),
                kernel: RobustKernel::Dcs(cfg.dcs_phi),
            };
            // A closure the graph refuses is dropped with the others: the transaction rolls
            // the graph back.
            if transaction.graph().add_edge(edge).is_err() {
                return Vec::new();
            }
        }
        // Solved and certified (`certificate::optimize_certified`: a chordal restart where the
        // solution is not the global optimum); a graph the certificate does not apply to is
        // solved as it is.
        let graph = transaction.graph();
        match optimize_certified(graph, &SolverConfig::default(), &CertifyConfig::default()) {
            Ok(solve) if solve.route == Route::Uncertified => self.stats.uncertified_solves += 1,
            Ok(_) => self.stats.certified_solves += 1,
            Err(_) => {
                if graph.optimize(&SolverConfig::default()).is_err() {
                    return Vec::new();
                }
            }
        }
        transaction.commit();
        self.store.reindex(&self.graph.poses);
        let optimise_ms = start.elapsed().as_secs_f64() * 1e3;
        let closures: Vec<LoopClosure> = accepted
            .iter()
            .map(|(k, reg)| LoopClosure {
                keyframe: KeyframeId(id),
                matched: KeyframeId(*k),
                inliers: reg.inliers,
                optimise_ms,
            })
            .collect();
        self.stats.loop_closures += closures.len();
        self.loops.extend(closures.iter().cloned());
        closures
    }
}
