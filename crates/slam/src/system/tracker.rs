//! The tracker's state between frames.

use super::outcome::LostReason;
use crate::lie::Se3;

/// Where tracking stands after a frame.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum TrackerState {
    /// No keyframe yet: the next frame with enough features starts the map.
    Uninitialised,
    /// Tracking against a reference keyframe with a constant-velocity motion model.
    Tracking(Motion),
    /// Lost: every frame tries to relocalise against all keyframes (the last reference
    /// among them).
    Lost {
        /// The reference keyframe when tracking was lost.
        reference: usize,
        /// Why the last frame was lost.
        reason: LostReason,
    },
}

/// The state of a tracked camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Motion {
    /// The keyframe frames are registered against.
    pub reference: usize,
    /// Inliers of the first frame tracked against the reference (`None` until one is).
    pub reference_inliers: Option<usize>,
    /// The last tracked frame's pose.
    pub world_from_camera: Se3,
    /// The motion into it, `camera_{t−1}_from_camera_t`.
    pub velocity: Se3,
}

impl TrackerState {
    /// The state after a lost frame.
    pub fn lose(&self, reason: LostReason) -> Self {
        match self {
            Self::Uninitialised => Self::Uninitialised,
            Self::Tracking(m) => Self::Lost {
                reference: m.reference,
                reason,
            },
            Self::Lost { reference, .. } => Self::Lost {
                reference: *reference,
                reason,
            },
        }
    }

    /// The motion model while tracking.
    pub fn motion(&self) -> Option<&Motion> {
        match self {
            Self::Tracking(m) => Some(m),
            _ => None,
        }
    }
}
