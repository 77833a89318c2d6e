//! Everything [`super::Slam`] is tuned with: [`SlamConfig`] and its parts (serde structs; a
//! TOML file names only what it changes), and the few tuned numbers that are constants.

use std::num::NonZeroUsize;

use pvmap_core::config::{positive, InvalidSetting};

use crate::dense::DenseConfig;
use crate::features::{DepthRange, OrbConfig};
use crate::lie::Se3;
use crate::matching::MatchConfig;
use crate::ransac::{DepthScaledThreshold, RansacConfig};

/// Keyframes tried for reuse when a keyframe is due, nearest first
/// ([`KeyframePolicy::reuse_fraction`]).
pub const REUSE_CANDIDATES: usize = 3;
/// Guided matching that finds fewer than this many times [`SlamConfig::min_inliers`] matches
/// is repeated with a search radius [`WIDE_SEARCH_RADIUS_FACTOR`] times wider (a fast turn
/// moves points further than the motion model predicts).
pub const WIDE_SEARCH_BELOW_INLIER_MULTIPLE: usize = 4;
/// See [`WIDE_SEARCH_BELOW_INLIER_MULTIPLE`].
pub const WIDE_SEARCH_RADIUS_FACTOR: f32 = 3.0;
/// Matching falls back to brute force below this many times [`SlamConfig::min_inliers`]
/// guided matches (or with no pose guess).
pub const BRUTE_FORCE_BELOW_INLIER_MULTIPLE: usize = 2;
/// A match without depth in the current frame is kept for refinement when it reprojects
/// within this many σ of its keypoint (σ: the keypoint's octave scale) under the RANSAC pose.
pub const DEPTHLESS_MATCH_GATE_SIGMA: f64 = 8.0;
/// Robust refinement: rounds of outlier rejection, and Gauss–Newton iterations in each.
pub const REFINE_ROUNDS: usize = 3;
/// See [`REFINE_ROUNDS`].
pub const REFINE_ITERATIONS: usize = 6;
/// Huber kernel width of covisibility edges, in σ of the edge information.
pub const COVISIBILITY_HUBER: f64 = 3.0;
/// Levenberg–Marquardt iterations of the sliding-window optimisation at most (it starts at
/// the tracked poses, a few centimetres from its optimum).
pub const LOCAL_WINDOW_ITERATIONS: usize = 10;
/// The σ of every registration edge: translation per axis, metres ...
///
/// The Gauss–Newton information of one registration treats the keyframe's 3D points as exact
/// and its errors as independent, so it is too confident by orders of magnitude, and the
/// overconfidence varies with the number of inliers; a loop closure's residual (the drift of
/// the chain) then looks like an outlier to the robust kernel. Every edge therefore gets the
/// same information, about the RPE of one keyframe step.
pub const EDGE_SIGMA_M: f64 = 0.01;
/// ... and rotation per axis, degrees (see [`EDGE_SIGMA_M`]).
pub const EDGE_SIGMA_DEG: f64 = 0.5;

/// When a tracked frame becomes a keyframe.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeyframePolicy {
    /// Translation from the reference keyframe, metres (default 0.15).
    pub max_translation_m: f64,
    /// Rotation from the reference keyframe, degrees (default 12).
    pub max_rotation_deg: f64,
    /// Inliers below this fraction of those of the first frame tracked against the reference
    /// keyframe (default 0.6).
    pub min_inlier_ratio: f64,
    /// Inliers below this count (default 80).
    pub min_inliers: usize,
    /// Keyframe reuse (default 0.5; 0 turns it off): when a keyframe is due and an existing one
    /// lies within this fraction of `max_translation_m` and `max_rotation_deg` of the current
    /// pose and the frame registers against it with at least `min_inliers` inliers, tracking
    /// switches to that keyframe instead of making a new one. Revisiting a place then adds no
    /// keyframe, so the graph, the place database and memory stay bounded on repeated paths.
    pub reuse_fraction: f64,
}

impl Default for KeyframePolicy {
    fn default() -> Self {
        Self {
            max_translation_m: 0.15,
            max_rotation_deg: 12.0,
            min_inlier_ratio: 0.6,
            min_inliers: 80,
            reuse_fraction: 0.5,
        }
    }
}

/// Loop-closure settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopConfig {
    /// Whether loop closure runs (default true).
    pub enabled: bool,
    /// Spatial candidates lie within this distance of the new keyframe, metres (default 1.5).
    pub search_radius_m: f64,
    /// ... and their optical axes within this angle, degrees (default 45).
    pub max_view_angle_deg: f64,
    /// Candidates are at least this many keyframes older than the new one (default 10).
    pub min_keyframe_gap: usize,
    /// Appearance candidates checked per keyframe (default 2).
    pub appearance_candidates: usize,
    /// Verified closures need this many refined inliers (default 60).
    pub min_inliers: usize,
    /// Spatial candidates verified per keyframe, closest first (default 3).
    pub max_verifications: usize,
    /// Verified candidates that become loop edges per keyframe, in candidate order (default
    /// 3). More than one constrains the correction from several places at the cost of a
    /// verification each.
    pub max_closures_per_keyframe: usize,
    /// DCS kernel parameter Φ on loop edges (default 5).
    pub dcs_phi: f64,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            search_radius_m: 1.5,
            max_view_angle_deg: 45.0,
            min_keyframe_gap: 10,
            appearance_candidates: 2,
            min_inliers: 60,
            max_verifications: 3,
            max_closures_per_keyframe: 3,
            dcs_phi: 5.0,
        }
    }
}

/// Everything [`super::Slam`] can be tuned with; every default is documented on its field.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlamConfig {
    /// ORB settings (default: 1000 features, 8 levels, scale 1.2).
    pub orb: OrbConfig,
    /// Depth range and edge rejection for keypoints.
    pub depth: DepthRange,
    /// Matching thresholds.
    pub matching: MatchConfig,
    /// RANSAC settings.
    pub ransac: RansacConfig,
    /// RANSAC inlier bound.
    pub threshold: DepthScaledThreshold,
    /// A frame needs this many features with depth to be tracked or start the map (default 30).
    pub min_features: usize,
    /// A tracked frame needs this many refined inliers (default 20).
    pub min_inliers: usize,
    /// Relocalisation needs this many refined inliers (default 40).
    pub relocalisation_inliers: usize,
    /// Keyframes tried when relocalising, best appearance first (default 6).
    pub relocalisation_candidates: usize,
    /// A tracked frame moving more than this from the previous one is a jump, metres (default 0.5).
    pub max_jump_m: f64,
    /// ... or turning more than this, degrees (default 40).
    pub max_jump_deg: f64,
    /// The keyframe policy.
    pub keyframe: KeyframePolicy,
    /// Loop closure.
    pub loop_closure: LoopConfig,
    /// Each new keyframe is also registered against this many keyframes before its reference,
    /// adding an edge for each that registers (default 3).
    pub covisibility_edges: usize,
    /// After each new keyframe and its covisibility edges, optimise the newest this many
    /// keyframes over the edges that touch them, the keyframes just outside held fixed: a
    /// sliding-window pose-graph optimisation, so that the covisibility edges count while
    /// tracking and not only after a loop closure. Default `None` (off): on the synthetic
    /// rooms a window of 10 halves the drift, but on real Kinect frames (7-Scenes) it doubles
    /// it, the covisibility registrations over longer baselines being the less accurate ones
    /// there (BENCHMARKS.md, issue #17).
    #[serde(with = "pvmap_core::config::off")]
    pub local_window: Option<NonZeroUsize>,
    /// The colour camera's rolling-shutter readout, first row to last, seconds (`None`: a
    /// global shutter). With it, keypoints are moved to the frame's timestamp by the motion
    /// model's angular velocity before use ([`crate::features::RollingShutter`]), and the dense
    /// refinement leaves its photometric term out (colour rows are shifted against depth).
    /// Fast-rotation synthetic room with a 30 ms readout: ATE 5.2 → 3.4 cm by the keypoint
    /// correction, → 2.0 cm without the photometric term (0.67 cm with a global shutter).
    #[serde(with = "pvmap_core::config::off")]
    pub rolling_shutter_readout_s: Option<f64>,
    /// Dense point-to-plane refinement (default: on every frame).
    pub dense: DenseConfig,
    /// The first keyframe's `world_from_camera` (default identity; not part of a config
    /// file: [`super::Slam::set_initial_pose`] sets it from data).
    #[serde(skip)]
    pub initial_world_from_camera: Se3,
    /// Seed of RANSAC sampling.
    pub seed: u64,
}

impl SlamConfig {
    /// Checks every knob whose range the system relies on, naming the first out of range by
    /// its TOML path (`depth.max_depth_m`); [`super::Slam::new`] refuses a config that fails.
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        positive("depth.max_depth_m", f64::from(self.depth.max_depth_m))?;
        positive(
            "keyframe.max_translation_m",
            self.keyframe.max_translation_m,
        )?;
        positive("keyframe.max_rotation_deg", self.keyframe.max_rotation_deg)?;
        positive(
            "loop_closure.search_radius_m",
            self.loop_closure.search_radius_m,
        )?;
        if let Some(r) = self.rolling_shutter_readout_s {
            if !(r.is_finite() && (0.0..1.0).contains(&r)) {
                return Err(InvalidSetting::new(
                    "rolling_shutter_readout_s",
                    r,
                    "must be in [0, 1) seconds",
                ));
            }
        }
        let reuse = self.keyframe.reuse_fraction;
        if !(reuse.is_finite() && (0.0..=1.0).contains(&reuse)) {
            return Err(InvalidSetting::new(
                "keyframe.reuse_fraction",
                reuse,
                "must be in [0, 1]",
            ));
        }
        if self.orb.features == 0 {
            return Err(InvalidSetting::new("orb.features", 0, "must be at least 1"));
        }
        Ok(())
    }
}

impl Default for SlamConfig {
    fn default() -> Self {
        Self {
            orb: OrbConfig::default(),
            depth: DepthRange::default(),
            matching: MatchConfig::default(),
            ransac: RansacConfig {
                max_iterations: 300,
                confidence: 0.999,
                min_inliers: 8,
            },
            threshold: DepthScaledThreshold::default(),
            min_features: 30,
            min_inliers: 20,
            relocalisation_inliers: 40,
            relocalisation_candidates: 6,
            max_jump_m: 0.5,
            max_jump_deg: 40.0,
            keyframe: KeyframePolicy::default(),
            loop_closure: LoopConfig::default(),
            covisibility_edges: 3,
            local_window: None,
            rolling_shutter_readout_s: None,
            dense: DenseConfig::default(),
            initial_world_from_camera: Se3::identity(),
            seed: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SlamError;

    #[test]
    fn an_out_of_range_knob_is_refused_by_name() {
        // Expect the defaults to pass, and each broken knob to be named by its TOML path, by
        // the config and by `Slam::new`.
        assert_eq!(SlamConfig::default().validate(), Ok(()));
        type Breaks = fn(&mut SlamConfig);
        let cases: [(Breaks, &str); 5] = [
            (
                |c| c.depth.max_depth_m = -1.0,
                "depth.max_depth_m = -1 must be positive",
            ),
            (
                |c| c.keyframe.max_rotation_deg = f64::NAN,
                "keyframe.max_rotation_deg",
            ),
            (
                |c| c.keyframe.reuse_fraction = 1.5,
                "keyframe.reuse_fraction = 1.5",
            ),
            (
                |c| c.rolling_shutter_readout_s = Some(2.0),
                "rolling_shutter_readout_s = 2",
            ),
            (
                |c| c.orb.features = 0,
                "orb.features = 0 must be at least 1",
            ),
        ];
        for (breaks, named) in cases {
            let mut config = SlamConfig::default();
            breaks(&mut config);
            let e = config.validate().unwrap_err();
            assert!(e.to_string().starts_with(named), "{e}");
            let camera = pvmap_core::CameraPreset::Freiburg1.camera();
            match crate::Slam::new(camera, config) {
                Err(SlamError::Setting(s)) => assert_eq!(s, e),
                other => panic!("{named}: {:?}", other.err()),
            }
        }
    }
}
