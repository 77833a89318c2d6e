//! The keyframes and the two indices over them: appearance ([`PlaceIndex`], for relocalisation
//! and loop candidates) and position (a kiddo kd-tree over keyframe positions under the current
//! graph, for loop candidates), with the keyframe-reuse policy's candidate search.

use kiddo::{KdTree, SquaredEuclidean};

use super::config::{KeyframePolicy, REUSE_CANDIDATES};
use super::outcome::Keyframe;
use crate::features::Descriptor;
use crate::lie::Se3;
use crate::place::PlaceIndex;

/// The rotation angle of a pose, degrees.
pub(crate) fn angle_deg(t: &Se3) -> f64 {
    t.rotation.angle().to_degrees()
}

/// Keyframes by id (ids are indices, in creation order) with their indices.
pub(crate) struct KeyframeStore {
    keyframes: Vec<Keyframe>,
    places: PlaceIndex,
    positions: KdTree<f64, 3>,
}

impl KeyframeStore {
    pub fn new() -> Self {
        Self {
            keyframes: Vec::new(),
            places: PlaceIndex::new(),
            positions: KdTree::new(),
        }
    }

    pub fn all(&self) -> &[Keyframe] {
        &self.keyframes
    }

    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// The id the next keyframe gets.
    pub fn next_id(&self) -> usize {
        self.keyframes.len()
    }

    pub fn get(&self, id: usize) -> &Keyframe {
        &self.keyframes[id]
    }

    /// Adds a keyframe (its id must be [`Self::next_id`]) at `world_from_camera`.
    pub fn insert(&mut self, keyframe: Keyframe, world_from_camera: &Se3) {
        debug_assert_eq!(keyframe.id.0, self.keyframes.len());
        self.places.add(&keyframe.features.descriptors);
        let t = world_from_camera.translation.vector;
        self.positions.add(&[t.x, t.y, t.z], keyframe.id.0 as u64);
        self.keyframes.push(keyframe);
    }

    /// Rebuilds the position index from the graph's poses (after an optimisation moved them).
    pub fn reindex(&mut self, poses: &[Se3]) {
        let mut tree: KdTree<f64, 3> = KdTree::new();
        for (i, p) in poses.iter().enumerate() {
            let v = p.translation.vector;
            tree.add(&[v.x, v.y, v.z], i as u64);
        }
        self.positions = tree;
    }

    /// Keyframes whose indexed position lies within `radius_m` of `world_from_camera`'s,
    /// closest first (ties by id).
    pub fn near(&self, world_from_camera: &Se3, radius_m: f64) -> Vec<usize> {
        let t = world_from_camera.translation.vector;
        let mut near = self
            .positions
            .within::<SquaredEuclidean>(&[t.x, t.y, t.z], radius_m * radius_m);
        near.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.item.cmp(&b.item)));
        near.iter().map(|n| n.item as usize).collect()
    }

    /// The `count` keyframes most similar in appearance to `descriptors` that `allowed`
    /// accepts, best first.
    pub fn similar(
        &self,
        descriptors: &[Descriptor],
        count: usize,
        allowed: impl Fn(usize) -> bool,
    ) -> Vec<usize> {
        self.places
            .query(descriptors, count, allowed)
            .into_iter()
            .map(|c| c.keyframe)
            .collect()
    }
}

/// Keyframes to try reusing instead of making a due one ([`KeyframePolicy::reuse_fraction`]):
/// those other than `reference` within the reuse radius of `world_from_camera` under the
/// graph's `poses`, nearest first, at most [`REUSE_CANDIDATES`].
pub(crate) fn reuse_candidates(
    poses: &[Se3],
    world_from_camera: &Se3,
    reference: usize,
    policy: &KeyframePolicy,
) -> Vec<usize> {
    if policy.reuse_fraction <= 0.0 {
        return Vec::new();
    }
    let (max_t, max_r) = (
        policy.max_translation_m * policy.reuse_fraction,
        policy.max_rotation_deg * policy.reuse_fraction,
    );
    let mut near: Vec<(f64, usize)> = poses
        .iter()
        .enumerate()
        .filter(|(k, _)| *k != reference)
        .filter_map(|(k, pose)| {
            let rel = world_from_camera.inverse() * pose;
            let t = rel.translation.vector;
            let t = t.norm();
            (t < max_t && angle_deg(&rel) < max_r).then_some((t, k))
        })
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    near.into_iter()
        .take(REUSE_CANDIDATES)
        .map(|(_, k)| k)
        .collect()
}
