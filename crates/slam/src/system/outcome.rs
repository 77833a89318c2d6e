//! What [`super::Slam`] says about frames and keyframes: outcomes, states, reasons, counters.

use crate::dense::DenseCloud;
use crate::features::FrameFeatures;
use crate::lie::Se3;

pub use pvmap_core::{Anchor, KeyframeId};

/// Why a frame was not tracked.
#[derive(Debug, Clone, PartialEq)]
pub enum LostReason {
    /// No pixel has valid depth.
    NoDepth,
    /// Too few features with depth (black, saturated or textureless image).
    TooFewFeatures {
        /// Features with depth found.
        found: usize,
    },
    /// Too few descriptor matches with the reference keyframe.
    TooFewMatches {
        /// Matches found.
        matches: usize,
    },
    /// Too few inliers after RANSAC and refinement.
    TooFewInliers {
        /// Inliers found.
        inliers: usize,
    },
    /// The pose jumped implausibly far from the previous frame.
    Jump {
        /// Translation, metres.
        translation_m: f64,
        /// Rotation, degrees.
        rotation_deg: f64,
    },
    /// Lost earlier and no keyframe verified a relocalisation yet.
    NotRelocalised,
}

impl std::fmt::Display for LostReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LostReason::NoDepth => write!(f, "no valid depth"),
            LostReason::TooFewFeatures { found } => {
                write!(f, "too few features with depth ({found})")
            }
            LostReason::TooFewMatches { matches } => write!(f, "too few matches ({matches})"),
            LostReason::TooFewInliers { inliers } => write!(f, "too few inliers ({inliers})"),
            LostReason::Jump {
                translation_m,
                rotation_deg,
            } => write!(
                f,
                "implausible jump ({translation_m:.2} m, {rotation_deg:.1}°)"
            ),
            LostReason::NotRelocalised => write!(f, "not relocalised yet"),
        }
    }
}

/// The tracking state after a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum TrackingState {
    /// The first keyframe was created from this frame.
    Initialised,
    /// Tracked against the reference keyframe.
    Tracking,
    /// Recovered after being lost, against this keyframe.
    Relocalised {
        /// The keyframe it was relocalised against.
        keyframe: KeyframeId,
    },
    /// Not tracked; the run goes on.
    Lost(LostReason),
}

/// A verified loop closure.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopClosure {
    /// The new keyframe.
    pub keyframe: KeyframeId,
    /// The older keyframe it closed a loop with.
    pub matched: KeyframeId,
    /// Refined inliers of the verification.
    pub inliers: usize,
    /// Time spent verifying and optimising, milliseconds.
    pub optimise_ms: f64,
}

/// Per-stage times of one frame, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrackTimings {
    /// Feature extraction and lifting.
    pub features_ms: f64,
    /// Matching, RANSAC and refinement.
    pub tracking_ms: f64,
    /// Keyframe insertion, loop detection and graph optimisation.
    pub mapping_ms: f64,
}

/// What [`super::Slam::track`] says about a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackOutcome {
    /// Index of the frame among those given to this system.
    pub frame_index: usize,
    /// Its timestamp.
    pub timestamp_s: f64,
    /// Its estimated pose (`None` when lost).
    pub world_from_camera: Option<Se3>,
    /// The state.
    pub state: TrackingState,
    /// The keyframe this frame became, if any.
    pub keyframe: Option<KeyframeId>,
    /// When a keyframe was due but tracking switched to this existing keyframe instead
    /// ([`super::KeyframePolicy::reuse_fraction`]).
    pub reused_keyframe: Option<KeyframeId>,
    /// Matches with the reference keyframe.
    pub matches: usize,
    /// Inliers after refinement.
    pub inliers: usize,
    /// Where the frame hangs in the graph: its keyframe and `keyframe_from_camera` (`None`
    /// when lost). Its pose is [`Anchor::world_from_camera`] of the keyframe's
    /// ([`super::Slam::keyframe_pose`]), now and after any later optimisation.
    pub anchor: Option<Anchor>,
    /// Loop closures accepted on this frame.
    pub loop_closures: Vec<LoopClosure>,
    /// Stage times.
    pub timings: TrackTimings,
}

/// A keyframe.
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// Its id (index into [`super::Slam::keyframes`] and node of the pose graph).
    pub id: KeyframeId,
    /// The frame it was made from.
    pub frame_index: usize,
    /// The frame's timestamp.
    pub timestamp_s: f64,
    /// Its features.
    pub features: FrameFeatures,
    /// Points kept for dense refinement (empty when it is off).
    pub dense: DenseCloud,
}

/// Counters over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct SlamStats {
    /// Frames given.
    pub frames: usize,
    /// Frames tracked (including the first and relocalised ones).
    pub tracked: usize,
    /// Frames lost.
    pub lost: usize,
    /// Relocalisations.
    pub relocalisations: usize,
    /// Keyframes.
    pub keyframes: usize,
    /// Loop closures accepted.
    pub loop_closures: usize,
    /// Pose-graph solves after loop closures certified globally optimal
    /// ([`crate::certificate`]), from their own start or a chordal restart.
    pub certified_solves: usize,
    /// Pose-graph solves after loop closures that neither start certified.
    pub uncertified_solves: usize,
    /// Registrations (frames and graph edges) whose pose the dense refinement replaced.
    pub dense_refined: usize,
    /// Times a due keyframe was not made because tracking switched to an existing one
    /// ([`super::KeyframePolicy::reuse_fraction`]).
    pub keyframes_reused: usize,
}

impl SlamStats {
    /// The counters of a run that resumed after `before` (the counters up to its checkpoint):
    /// the sums, with the checkpoint's last frame, which the resumed tracker takes again,
    /// counted once.
    pub fn resumed_after(&self, before: &SlamStats) -> SlamStats {
        let overlap = usize::from(before.frames > 0 && self.frames > 0);
        SlamStats {
            frames: before.frames + self.frames - overlap,
            tracked: before.tracked + self.tracked - overlap.min(self.tracked),
            lost: before.lost + self.lost,
            relocalisations: before.relocalisations + self.relocalisations,
            keyframes: before.keyframes + self.keyframes,
            loop_closures: before.loop_closures + self.loop_closures,
            certified_solves: before.certified_solves + self.certified_solves,
            uncertified_solves: before.uncertified_solves + self.uncertified_solves,
            dense_refined: before.dense_refined + self.dense_refined,
            keyframes_reused: before.keyframes_reused + self.keyframes_reused,
        }
    }
}
