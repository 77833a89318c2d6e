//! The kept observations of a [`SemanticVoxelMap`]: integrating a frame (aggregated, kept,
//! fused), the keyframe budget (the oldest frozen into the base), re-anchoring from keyframe
//! poses and moving by observation, and the rebuild both end in (see the parent module).

use std::collections::BTreeMap;
use std::num::NonZeroUsize;

use pvmap_core::{Anchor, KeyframeId, PinholeCamera, RgbdFrame, Se3};
use pvmap_semantics::ProbabilityImage;

use super::{IntegrationStats, Kept, ObservationId, SemanticVoxelMap};
use crate::error::{MapError, Result};
use crate::integrate::fuse_into;
use crate::observation::{observe_with, Observation};

impl SemanticVoxelMap {
    /// Integrates a frame at `world_from_camera`: aggregates its labelled pixels, keeps them for
    /// rebuilding, and fuses them. An id seen before is replaced (its old contribution removed
    /// by rebuilding). The probabilities may be at the segmenter's own resolution, read by
    /// Pillow's nearest neighbour ([`crate::observe`]). The observation moves only when it is
    /// moved by id ([`SemanticVoxelMap::move_observations`]).
    pub fn integrate(
        &mut self,
        id: ObservationId,
        world_from_camera: &Se3,
        frame: &RgbdFrame,
        camera: &PinholeCamera,
        probabilities: &ProbabilityImage,
    ) -> Result<IntegrationStats> {
        self.insert(id, *world_from_camera, None, frame, camera, probabilities)
    }

    /// [`SemanticVoxelMap::integrate`] for a frame that hangs from a keyframe: fused at
    /// `anchor.world_from_camera(world_from_keyframe)`, and moved with the keyframe whenever
    /// [`SemanticVoxelMap::reanchor`] is given its new pose.
    pub fn integrate_anchored(
        &mut self,
        id: ObservationId,
        anchor: Anchor,
        world_from_keyframe: &Se3,
        frame: &RgbdFrame,
        camera: &PinholeCamera,
        probabilities: &ProbabilityImage,
    ) -> Result<IntegrationStats> {
        let world_from_camera = anchor.world_from_camera(world_from_keyframe);
        self.insert(
            id,
            world_from_camera,
            Some(anchor),
            frame,
            camera,
            probabilities,
        )
    }

    fn insert(
        &mut self,
        id: ObservationId,
        world_from_camera: Se3,
        anchor: Option<Anchor>,
        frame: &RgbdFrame,
        camera: &PinholeCamera,
        probabilities: &ProbabilityImage,
    ) -> Result<IntegrationStats> {
        if probabilities.classes() != self.classes {
            return Err(MapError::Shape(format!(
                "probabilities have {} classes but the map has {}",
                probabilities.classes(),
                self.classes
            )));
        }
        let obs = observe_with(
            &mut self.scratch.observe,
            frame,
            camera,
            probabilities,
            self.config.voxel_size_m,
            self.config.min_depth_m,
            self.config.max_depth_m,
            self.config.pixel_stride,
        )?;
        if let Some(entry) = self.observations.get_mut(&id) {
            // An observation integrated again replaces its old contribution.
            let stats = IntegrationStats {
                cells: obs.len(),
                pixels: obs.pixels.iter().map(|&p| p as usize).sum(),
                new_voxels: 0,
            };
            *entry = Kept {
                world_from_camera,
                anchor,
                observation: obs,
            };
            self.rebuild();
            return Ok(stats);
        }
        let stats = self.fuse(&obs, &world_from_camera);
        self.observations.insert(
            id,
            Kept {
                world_from_camera,
                anchor,
                observation: obs,
            },
        );
        self.enforce_budget();
        Ok(stats)
    }

    /// [`SemanticVoxelMap::enforce_budget`], for tests that change the budget.
    #[cfg(test)]
    pub(crate) fn enforce_budget_for_tests(&mut self) {
        self.enforce_budget();
    }

    /// Freezes the oldest kept observations while more than the budget are kept.
    fn enforce_budget(&mut self) {
        let Some(max) = self.config.max_kept_keyframes.map(NonZeroUsize::get) else {
            return;
        };
        while self.observations.len() > max {
            let Some((id, kept)) = self.observations.pop_first() else {
                break;
            };
            let (pose, obs) = (kept.world_from_camera, kept.observation);
            fuse_into(
                &mut self.scratch.fuse,
                &mut self.frozen,
                &self.config,
                self.classes,
                &obs,
                &pose,
            );
            let tsdf_config = self.tsdf_config();
            self.frozen_tsdf
                .get_or_insert_with(|| crate::tsdf::TsdfVolume::unchecked(tsdf_config))
                .integrate(&obs, &pose);
            self.frozen_ids.insert(id);
        }
    }

    /// Moves every kept observation that hangs from a keyframe in `world_from_keyframe` to that
    /// keyframe's new pose (e.g. after pose-graph optimisation) and rebuilds the map from the
    /// kept observations, in id order: the result equals integrating the same frames from
    /// scratch at the new poses. Observations of keyframes not in `world_from_keyframe`,
    /// unanchored ones and frozen ones keep their poses; keyframes no observation hangs from
    /// are passed over (a graph holds keyframes whose frames the map never took). Returns how
    /// many observations moved.
    pub fn reanchor(&mut self, world_from_keyframe: &BTreeMap<KeyframeId, Se3>) -> usize {
        let mut moved = 0;
        for kept in self.observations.values_mut() {
            let Some(anchor) = kept.anchor else {
                continue;
            };
            if let Some(world_from_k) = world_from_keyframe.get(&anchor.keyframe) {
                let pose = anchor.world_from_camera(world_from_k);
                if kept.world_from_camera != pose {
                    kept.world_from_camera = pose;
                    moved += 1;
                }
            }
        }
        if moved > 0 {
            self.rebuild();
        }
        moved
    }

    /// Moves observations by id to new poses and rebuilds the map as
    /// [`SemanticVoxelMap::reanchor`] does; an anchored observation moved this way keeps its
    /// anchor's keyframe and takes the pose given. Observations not in `poses` keep theirs;
    /// frozen ones stay where they were fused. Returns how many moved; an id the map never
    /// held is an error (and nothing moves).
    pub fn move_observations(&mut self, poses: &BTreeMap<ObservationId, Se3>) -> Result<usize> {
        if let Some(bad) = poses
            .keys()
            .find(|id| !self.observations.contains_key(id) && !self.frozen_ids.contains(id))
        {
            return Err(MapError::UnknownObservation(*bad));
        }
        let mut moved = 0;
        for (id, pose) in poses {
            if let Some(kept) = self.observations.get_mut(id) {
                if kept.world_from_camera != *pose {
                    kept.world_from_camera = *pose;
                    moved += 1;
                }
            }
        }
        if moved > 0 {
            self.rebuild();
        }
        Ok(moved)
    }

    /// Removes an observation's contribution.
    pub fn remove_observation(&mut self, id: ObservationId) -> Result<()> {
        self.observations
            .remove(&id)
            .ok_or(MapError::UnknownObservation(id))?;
        self.rebuild();
        Ok(())
    }

    fn rebuild(&mut self) {
        self.blocks = self.frozen.clone();
        let observations = std::mem::take(&mut self.observations);
        for kept in observations.values() {
            self.fuse(&kept.observation, &kept.world_from_camera);
        }
        self.observations = observations;
    }

    /// Fuses an observation at a pose.
    fn fuse(&mut self, obs: &Observation, world_from_camera: &Se3) -> IntegrationStats {
        fuse_into(
            &mut self.scratch.fuse,
            &mut self.blocks,
            &self.config,
            self.classes,
            obs,
            world_from_camera,
        )
    }
}
