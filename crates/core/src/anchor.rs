//! Where an observation hangs in a pose graph: the ids and the anchor that SLAM hands to the map.
//!
//! A SLAM system names its keyframes by [`KeyframeId`]; each frame it tracks hangs from one of
//! them by an [`Anchor`]: the keyframe and the frame's pose in it, `keyframe_from_camera`. The
//! frame's pose in the world is `world_from_keyframe · keyframe_from_camera`, now and after any
//! later optimisation moves the keyframe. A map that stores its observations' anchors
//! re-anchors them from the keyframes' poses alone (`pvmap_map::SemanticVoxelMap::reanchor`),
//! so no one else keeps a copy of which observation hangs from which keyframe.
//!
//! ```
//! use pvmap_core::{Anchor, KeyframeId, Se3};
//! use nalgebra::Vector3;
//! let anchor = Anchor {
//!     keyframe: KeyframeId(3),
//!     keyframe_from_camera: Se3::translation(0.1, 0.0, 0.0),
//! };
//! let world_from_keyframe = Se3::translation(1.0, 2.0, 0.0);
//! let world_from_camera = anchor.world_from_camera(&world_from_keyframe);
//! assert!((world_from_camera.translation.vector - Vector3::new(1.1, 2.0, 0.0)).norm() < 1e-12);
//! ```

use crate::Se3;

/// A keyframe's id: its index among a SLAM system's keyframes and its node in the pose graph
/// (`pvmap_slam` counts them from 0 in each system).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Default,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(transparent)]
pub struct KeyframeId(pub usize);

impl std::fmt::Display for KeyframeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

/// Where a frame hangs in a pose graph: its keyframe and its pose in that keyframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    /// The keyframe it hangs from (itself, for a frame that became a keyframe).
    pub keyframe: KeyframeId,
    /// The frame's pose in the keyframe (the identity for the keyframe itself).
    pub keyframe_from_camera: Se3,
}

impl Anchor {
    /// The frame's pose in the world, given its keyframe's: `world_from_keyframe ·
    /// keyframe_from_camera`.
    pub fn world_from_camera(&self, world_from_keyframe: &Se3) -> Se3 {
        world_from_keyframe * self.keyframe_from_camera
    }
}
