//! Loop closing's parts: candidate keyframes for a new keyframe (near it under the current
//! estimate and looking the same way, then similar in appearance), and a transaction on the
//! pose graph that takes back its edges and poses unless committed. [`super::Slam`] verifies
//! the candidates with a [`super::Registration`] each and adds the accepted ones as edges
//! with a dynamic-covariance-scaling kernel inside one transaction.

use super::config::LoopConfig;
use super::keyframes::KeyframeStore;
use crate::lie::Se3;
use crate::pose_graph::PoseGraph;

/// A loop candidate: a keyframe, and whether it was found near (true: verify with a pose
/// guess) or by appearance (false: brute-force matching).
pub(crate) type Candidate = (usize, bool);

/// The loop candidates of keyframe `id` at `poses[id]`, spatial ones first (closest first, at
/// most [`LoopConfig::max_verifications`]), then appearance ones not already listed. Only
/// keyframes at least [`LoopConfig::min_keyframe_gap`] older are candidates.
pub(crate) fn candidates(
    store: &KeyframeStore,
    poses: &[Se3],
    id: usize,
    config: &LoopConfig,
) -> Vec<Candidate> {
    if id < config.min_keyframe_gap {
        return Vec::new();
    }
    let newest_allowed = id - config.min_keyframe_gap;
    let world_from_new = poses[id];
    let axis = world_from_new.rotation * nalgebra::Vector3::z();
    let mut out: Vec<Candidate> = store
        .near(&world_from_new, config.search_radius_m)
        .into_iter()
        .filter(|&k| {
            let other_axis = poses[k].rotation * nalgebra::Vector3::z();
            k <= newest_allowed && axis.angle(&other_axis).to_degrees() <= config.max_view_angle_deg
        })
        .take(config.max_verifications)
        .map(|k| (k, true))
        .collect();
    let descriptors = &store.get(id).features.descriptors;
    for k in store.similar(descriptors, config.appearance_candidates, |k| {
        k <= newest_allowed
    }) {
        if !out.iter().any(|&(c, _)| c == k) {
            out.push((k, false));
        }
    }
    out
}

/// Changes to a pose graph that are taken back (edges added since, and every pose) when the
/// transaction is dropped without [`GraphTransaction::commit`].
pub(crate) struct GraphTransaction<'a> {
    graph: &'a mut PoseGraph,
    poses: Vec<Se3>,
    edges: usize,
    committed: bool,
}

impl<'a> GraphTransaction<'a> {
    /// Starts a transaction on `graph`.
    pub fn begin(graph: &'a mut PoseGraph) -> Self {
        Self {
            poses: graph.poses.clone(),
            edges: graph.edges.len(),
            graph,
            committed: false,
        }
    }

    /// The graph, to change.
    pub fn graph(&mut self) -> &mut PoseGraph {
        self.graph
    }

    /// Keeps the changes.
    pub fn commit(mut self) {
        self.committed = true;
    }
}

impl Drop for GraphTransaction<'_> {
    fn drop(&mut self) {
        if !self.committed {
            self.graph.edges.truncate(self.edges);
            self.graph.poses = std::mem::take(&mut self.poses);
        }
    }
}
