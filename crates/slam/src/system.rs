//! The SLAM system: frame-to-keyframe tracking with a constant-velocity prior, a keyframe
//! policy, relocalisation when lost, loop closure, and a keyframe pose graph.
//!
//! Per frame ([`Slam::track`]): ORB features lifted to 3D with the frame's depth; guided
//! matching against the reference keyframe around where the predicted pose projects its points
//! (brute force when that finds too few); RANSAC on the 3D–3D matches (3-point Umeyama, an
//! inlier bound growing with z²); a robust Gauss–Newton refinement on reprojection and depth
//! errors over all matches ([`crate::refine`]). A frame that cannot be tracked is reported as
//! [`TrackingState::Lost`] with its reason; the system then tries to relocalise every later
//! frame against all keyframes (appearance ranking with [`crate::place::PlaceIndex`], then
//! geometric verification) and never resets the map.
//!
//! Keyframes are the nodes of a [`PoseGraph`]: each new keyframe gets an edge from its
//! reference keyframe. After each new keyframe the loop closer looks for candidates among
//! older keyframes — near it under the current estimate (a kiddo kd-tree over keyframe
//! positions) and similar in appearance — verifies them with the same matching, RANSAC and
//! refinement, adds accepted closures as edges with a dynamic-covariance-scaling kernel (so a
//! wrong one cannot wreck the graph), and optimises the graph within the frame (a keyframe graph
//! of a few hundred nodes solves in milliseconds). The [`LoopClosure`] event carries the
//! corrected keyframe poses so a map can re-anchor.
//!
//! Dense refinement ([`crate::dense`], point-to-plane ICP on the depth images) then polishes
//! the feature estimate: of every tracked frame, or only of the graph's edges, as
//! [`DenseConfig::mode`] says; it is kept only where it is well conditioned and close to the
//! feature estimate.
//!
//! Every frame's pose is stored relative to its keyframe, so the trajectory follows the graph's
//! corrections. Runs are deterministic: RANSAC draws from a generator seeded with the config's
//! seed and the frame index.

use std::collections::HashMap;
use std::num::NonZeroUsize;
use std::time::Instant;

use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::{Matrix6, Point3};
use pvmap_core::image::is_valid_depth;
use pvmap_core::trajectory::StampedPose;
use pvmap_core::{PinholeCamera, RgbdFrame, Trajectory};

use crate::dense::{
    acceptable, align_point_to_plane, DenseCloud, DenseConfig, DenseMode, DepthGrid,
};
use crate::error::{Result, SlamError};
use crate::features::{
    DepthRange, FeatureExtractor, FrameFeatures, OrbConfig, OrbExtractor, RollingShutter,
};
use crate::lie::Se3;
use crate::matching::{match_brute_force, match_guided, Match, MatchConfig};
use crate::place::PlaceIndex;
use crate::pose_graph::{Edge, PoseGraph, RobustKernel, SolverConfig};
use crate::ransac::{
    ransac, Correspondence, DepthScaledThreshold, RansacConfig, RigidEstimator, UniformSampler,
};
use crate::refine::{refine_pose, Observation};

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

/// Everything [`Slam`] can be tuned with; every default is documented on its field.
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
    /// there (ARCHITECTURE.md, issue #17).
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
    /// file: [`Slam::set_initial_pose`] sets it from data).
    #[serde(skip)]
    pub initial_world_from_camera: Se3,
    /// Seed of RANSAC sampling.
    pub seed: u64,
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
        keyframe: usize,
    },
    /// Not tracked; the run goes on.
    Lost(LostReason),
}

/// A verified loop closure.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopClosure {
    /// The new keyframe.
    pub keyframe: usize,
    /// The older keyframe it closed a loop with.
    pub matched: usize,
    /// Refined inliers of the verification.
    pub inliers: usize,
    /// Keyframe poses (`world_from_camera`, by keyframe id) after optimisation.
    pub corrected: Vec<Se3>,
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

/// What [`Slam::track`] says about a frame.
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
    pub keyframe: Option<usize>,
    /// When a keyframe was due but tracking switched to this existing keyframe instead
    /// ([`KeyframePolicy::reuse_fraction`]).
    pub reused_keyframe: Option<usize>,
    /// Matches with the reference keyframe.
    pub matches: usize,
    /// Inliers after refinement.
    pub inliers: usize,
    /// Loop closures accepted on this frame.
    pub loop_closures: Vec<LoopClosure>,
    /// Stage times.
    pub timings: TrackTimings,
}

/// A keyframe.
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// Its id (index into [`Slam::keyframes`] and node of the pose graph).
    pub id: usize,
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
    /// Registrations (frames and graph edges) whose pose the dense refinement replaced.
    pub dense_refined: usize,
    /// Times a due keyframe was not made because tracking switched to an existing one
    /// ([`KeyframePolicy::reuse_fraction`]).
    pub keyframes_reused: usize,
}

struct FrameRecord {
    timestamp_s: f64,
    keyframe: usize,
    keyframe_from_camera: Se3,
}

/// A relative-pose registration of the current frame against a keyframe.
struct Registration {
    current_from_keyframe: Se3,
    matches: usize,
    inliers: usize,
}

/// The SLAM system.
pub struct Slam {
    camera: PinholeCamera,
    config: SlamConfig,
    extractor: Box<dyn FeatureExtractor>,
    keyframes: Vec<Keyframe>,
    graph: PoseGraph,
    places: PlaceIndex,
    positions: KdTree<f64, 3>,
    frames: Vec<FrameRecord>,
    loops: Vec<LoopClosure>,
    reference: usize,
    /// Inliers of the first frame tracked against the reference keyframe.
    reference_inliers: Option<usize>,
    /// `world_from_camera` of the last tracked frame and the motion into it.
    last: Option<(Se3, Se3)>,
    lost: bool,
    stats: SlamStats,
    /// The dense grid of the frame being tracked, kept between frames for its buffers.
    grid_buffer: DepthGrid,
}

impl std::fmt::Debug for Slam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Slam")
            .field("camera", &self.camera)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

/// Keeps poses with finite timestamps that increase strictly on the last kept one, which is
/// what a [`Trajectory`] holds.
fn increasing(poses: impl Iterator<Item = StampedPose>) -> Trajectory {
    let mut kept: Vec<StampedPose> = Vec::new();
    for p in poses {
        if p.timestamp_s.is_finite() && kept.last().is_none_or(|l| p.timestamp_s > l.timestamp_s) {
            kept.push(p);
        }
    }
    Trajectory::new(kept).unwrap_or_default()
}

fn angle_deg(t: &Se3) -> f64 {
    t.rotation.angle().to_degrees()
}

fn to_f64(p: &Point3<f32>) -> Point3<f64> {
    Point3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z))
}

impl Slam {
    /// A system with the pure-Rust ORB extractor.
    pub fn new(camera: PinholeCamera, config: SlamConfig) -> Result<Self> {
        let extractor = Box::new(OrbExtractor::new(config.orb));
        Self::with_extractor(camera, config, extractor)
    }

    /// A system with another feature extractor (for example OpenCV's ORB).
    pub fn with_extractor(
        camera: PinholeCamera,
        config: SlamConfig,
        extractor: Box<dyn FeatureExtractor>,
    ) -> Result<Self> {
        camera.validate()?;
        Ok(Self {
            camera,
            config,
            extractor,
            keyframes: Vec::new(),
            graph: PoseGraph::default(),
            places: PlaceIndex::new(),
            positions: KdTree::new(),
            frames: Vec::new(),
            loops: Vec::new(),
            reference: 0,
            reference_inliers: None,
            last: None,
            lost: false,
            stats: SlamStats::default(),
            grid_buffer: DepthGrid::default(),
        })
    }

    /// Sets the first keyframe's pose (for example the ground truth's first pose, so the map
    /// lives in its world); returns false, changing nothing, once a frame has been tracked.
    pub fn set_initial_pose(&mut self, world_from_camera: Se3) -> bool {
        if !self.keyframes.is_empty() {
            return false;
        }
        self.config.initial_world_from_camera = world_from_camera;
        true
    }

    /// The camera.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// The settings.
    pub fn config(&self) -> &SlamConfig {
        &self.config
    }

    /// Counters so far.
    pub fn stats(&self) -> SlamStats {
        self.stats
    }

    /// The keyframes, by id.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// A keyframe's current `world_from_camera`.
    pub fn keyframe_pose(&self, id: usize) -> Option<Se3> {
        self.graph.poses.get(id).copied()
    }

    /// The keyframe pose graph.
    pub fn graph(&self) -> &PoseGraph {
        &self.graph
    }

    /// Loop closures accepted so far.
    pub fn loop_closures(&self) -> &[LoopClosure] {
        &self.loops
    }

    /// The trajectory of every tracked frame under the current keyframe poses. Frames whose
    /// timestamp is not finite or does not increase on the one before are left out.
    pub fn trajectory(&self) -> Trajectory {
        increasing(self.frames.iter().map(|f| StampedPose {
            timestamp_s: f.timestamp_s,
            world_from_camera: self.graph.poses[f.keyframe] * f.keyframe_from_camera,
        }))
    }

    /// The keyframe trajectory (same rule for timestamps).
    pub fn keyframe_trajectory(&self) -> Trajectory {
        increasing(self.keyframes.iter().map(|k| StampedPose {
            timestamp_s: k.timestamp_s,
            world_from_camera: self.graph.poses[k.id],
        }))
    }

    /// Optimises the keyframe graph now (loop closure already does this when it adds an edge),
    /// and re-indexes the keyframe positions that loop-closure candidates are searched in.
    pub fn optimize(&mut self) -> Result<crate::pose_graph::SolverReport> {
        let report = self.graph.optimize(&SolverConfig::default())?;
        let mut tree: KdTree<f64, 3> = KdTree::new();
        for (i, p) in self.graph.poses.iter().enumerate() {
            let v = p.translation.vector;
            tree.add(&[v.x, v.y, v.z], i as u64);
        }
        self.positions = tree;
        Ok(report)
    }

    /// Tracks one frame. Frames that cannot be tracked give `Ok` with a `Lost` state; an `Err`
    /// means the frame does not fit this system (its size differs from the camera's) and
    /// changes nothing.
    pub fn track(&mut self, frame: &RgbdFrame) -> Result<TrackOutcome> {
        if frame.width() != self.camera.width || frame.height() != self.camera.height {
            return Err(SlamError::Frame(format!(
                "frame at t = {} s is {}x{} but the camera is {}x{}",
                frame.timestamp_s,
                frame.width(),
                frame.height(),
                self.camera.width,
                self.camera.height
            )));
        }
        let frame_index = self.stats.frames;
        self.stats.frames += 1;
        let start = Instant::now();
        let shutter = self.rolling_shutter(frame.timestamp_s);
        let features = FrameFeatures::from_frame_with_shutter(
            self.extractor.as_mut(),
            &frame.rgb,
            &frame.depth_m,
            &self.camera,
            &self.config.depth,
            shutter.as_ref(),
        );
        let features_ms = start.elapsed().as_secs_f64() * 1e3;
        let mut outcome = TrackOutcome {
            frame_index,
            timestamp_s: frame.timestamp_s,
            world_from_camera: None,
            state: TrackingState::Tracking,
            keyframe: None,
            reused_keyframe: None,
            matches: 0,
            inliers: 0,
            loop_closures: Vec::new(),
            timings: TrackTimings {
                features_ms,
                ..TrackTimings::default()
            },
        };
        // Every frame needs the dense grid in EveryFrame mode; in Keyframes mode only new
        // keyframes do, and it is built below when one is made.
        let mut grid = (self.config.dense.mode == DenseMode::EveryFrame
            || (self.config.dense.mode == DenseMode::Keyframes && self.keyframes.is_empty()))
        .then(|| self.build_grid(frame));
        let with_depth = features.with_depth();
        if with_depth < self.config.min_features {
            let reason = if !frame.depth_m.as_slice().iter().any(|&d| is_valid_depth(d)) {
                LostReason::NoDepth
            } else {
                LostReason::TooFewFeatures { found: with_depth }
            };
            return Ok(self.lose(outcome, reason));
        }
        if self.keyframes.is_empty() {
            let pose = self.config.initial_world_from_camera;
            let dense = self.keyframe_cloud(grid.as_ref());
            let id = self.add_keyframe(frame_index, frame.timestamp_s, features, dense, pose, None);
            self.frames.push(FrameRecord {
                timestamp_s: frame.timestamp_s,
                keyframe: id,
                keyframe_from_camera: Se3::identity(),
            });
            self.last = Some((pose, Se3::identity()));
            // Frames lost before the map existed leave nothing to relocalise against.
            self.lost = false;
            self.stats.tracked += 1;
            outcome.world_from_camera = Some(pose);
            outcome.state = TrackingState::Initialised;
            outcome.keyframe = Some(id);
            return Ok(outcome);
        }
        let track_start = Instant::now();
        let tracked = if self.lost {
            self.relocalise(&features, frame_index)
                .map(|(kf, reg)| {
                    self.reference = kf;
                    self.reference_inliers = None;
                    (reg, TrackingState::Relocalised { keyframe: kf })
                })
                .ok_or((LostReason::NotRelocalised, 0, 0))
        } else {
            let (last_pose, velocity) = self.last.unwrap_or((Se3::identity(), Se3::identity()));
            let world_from_ref = self.graph.poses[self.reference];
            let guess = (last_pose * velocity).inverse() * world_from_ref;
            self.register(self.reference, &features, Some(&guess), frame_index)
                .map_err(|reason| (reason, 0, 0))
                .and_then(|reg| {
                    let world_from_camera = world_from_ref * reg.current_from_keyframe.inverse();
                    let step = last_pose.inverse() * world_from_camera;
                    let (dt, dr) = (step.translation.vector.norm(), angle_deg(&step));
                    if dt > self.config.max_jump_m || dr > self.config.max_jump_deg {
                        let jump = LostReason::Jump {
                            translation_m: dt,
                            rotation_deg: dr,
                        };
                        return Err((jump, reg.matches, reg.inliers));
                    }
                    Ok((reg, TrackingState::Tracking))
                })
        };
        let (mut registration, state) = match tracked {
            Ok(t) => t,
            Err((reason, matches, inliers)) => {
                outcome.timings.tracking_ms = track_start.elapsed().as_secs_f64() * 1e3;
                outcome.matches = matches;
                outcome.inliers = inliers;
                return Ok(self.lose(outcome, reason));
            }
        };
        let relocalised = matches!(state, TrackingState::Relocalised { .. });
        if self.config.dense.mode == DenseMode::EveryFrame && !relocalised {
            self.densify(self.reference, &mut registration, grid.as_ref());
        }
        outcome.timings.tracking_ms = track_start.elapsed().as_secs_f64() * 1e3;
        let map_start = Instant::now();
        let world_from_ref = self.graph.poses[self.reference];
        let mut ref_from_camera = registration.current_from_keyframe.inverse();
        let mut world_from_camera = world_from_ref * ref_from_camera;
        let velocity = match (&self.last, relocalised) {
            (Some((last, _)), false) => last.inverse() * world_from_camera,
            _ => Se3::identity(),
        };
        self.last = Some((world_from_camera, velocity));
        self.lost = false;
        self.stats.tracked += 1;
        if relocalised {
            self.stats.relocalisations += 1;
        }
        outcome.matches = registration.matches;
        outcome.inliers = registration.inliers;
        outcome.state = state;

        let first_inliers = *self.reference_inliers.get_or_insert(registration.inliers);
        let policy = &self.config.keyframe;
        let make_keyframe = !relocalised
            && (ref_from_camera.translation.vector.norm() > policy.max_translation_m
                || angle_deg(&ref_from_camera) > policy.max_rotation_deg
                || registration.inliers < policy.min_inliers
                || (registration.inliers as f64) < policy.min_inlier_ratio * first_inliers as f64);
        let reuse = if make_keyframe {
            self.reusable_keyframe(&features, &world_from_camera, frame_index, grid.as_ref())
        } else {
            None
        };
        if let Some((k, k_from_camera)) = reuse {
            world_from_camera = self.graph.poses[k] * k_from_camera;
            self.last = Some((world_from_camera, velocity));
            self.reference = k;
            self.reference_inliers = None;
            self.stats.keyframes_reused += 1;
            outcome.reused_keyframe = Some(k);
            self.frames.push(FrameRecord {
                timestamp_s: frame.timestamp_s,
                keyframe: k,
                keyframe_from_camera: k_from_camera,
            });
        } else if make_keyframe {
            let reference = self.reference;
            if self.config.dense.mode == DenseMode::Keyframes {
                grid = Some(self.build_grid(frame));
                self.densify(reference, &mut registration, grid.as_ref());
                ref_from_camera = registration.current_from_keyframe.inverse();
                world_from_camera = world_from_ref * ref_from_camera;
                self.last = Some((world_from_camera, velocity));
            }
            let dense = self.keyframe_cloud(grid.as_ref());
            let id = self.add_keyframe(
                frame_index,
                frame.timestamp_s,
                features,
                dense,
                world_from_camera,
                Some((reference, &registration)),
            );
            outcome.keyframe = Some(id);
            self.frames.push(FrameRecord {
                timestamp_s: frame.timestamp_s,
                keyframe: id,
                keyframe_from_camera: Se3::identity(),
            });
            self.add_covisibility_edges(id, reference, frame_index, grid.as_ref());
            if self.optimize_window(id) {
                self.last = Some((self.graph.poses[id], velocity));
            }
            if self.config.loop_closure.enabled {
                outcome.loop_closures = self.close_loops(id, frame_index, grid.as_ref());
                if !outcome.loop_closures.is_empty() {
                    // The corrected pose of this frame is its keyframe's.
                    let corrected = self.graph.poses[id];
                    self.last = Some((corrected, velocity));
                }
            }
            self.reference = id;
            self.reference_inliers = None;
        } else {
            self.frames.push(FrameRecord {
                timestamp_s: frame.timestamp_s,
                keyframe: self.reference,
                keyframe_from_camera: ref_from_camera,
            });
        }
        outcome.world_from_camera = self.last.map(|(p, _)| p);
        outcome.timings.mapping_ms = map_start.elapsed().as_secs_f64() * 1e3;
        if let Some(grid) = grid {
            self.grid_buffer = grid;
        }
        Ok(outcome)
    }

    /// An existing keyframe to track against instead of making a new one, with the frame's
    /// pose in it (see [`KeyframePolicy::reuse_fraction`]): the nearest few within the reuse
    /// radius, other than the reference, tried nearest first.
    fn reusable_keyframe(
        &self,
        features: &FrameFeatures,
        world_from_camera: &Se3,
        frame_index: usize,
        grid: Option<&DepthGrid>,
    ) -> Option<(usize, Se3)> {
        let policy = &self.config.keyframe;
        if policy.reuse_fraction <= 0.0 {
            return None;
        }
        let (max_t, max_r) = (
            policy.max_translation_m * policy.reuse_fraction,
            policy.max_rotation_deg * policy.reuse_fraction,
        );
        let mut near: Vec<(f64, usize)> = self
            .graph
            .poses
            .iter()
            .enumerate()
            .filter(|(k, _)| *k != self.reference)
            .filter_map(|(k, pose)| {
                let rel = world_from_camera.inverse() * pose;
                let t = rel.translation.vector.norm();
                (t < max_t && angle_deg(&rel) < max_r).then_some((t, k))
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(_, k) in near.iter().take(3) {
            let guess = world_from_camera.inverse() * self.graph.poses[k];
            let Ok(mut reg) = self.register(k, features, Some(&guess), frame_index) else {
                continue;
            };
            if reg.inliers < policy.min_inliers {
                continue;
            }
            if self.config.dense.mode == DenseMode::EveryFrame {
                if let Some(pose) = self.dense_pose(k, &reg, grid) {
                    reg.current_from_keyframe = pose;
                }
            }
            let k_from_camera = reg.current_from_keyframe.inverse();
            // The two estimates of this frame disagree by the drift since k; more than a
            // plausible jump means a wrong registration.
            let step = world_from_camera.inverse() * self.graph.poses[k] * k_from_camera;
            if step.translation.vector.norm() > self.config.max_jump_m
                || angle_deg(&step) > self.config.max_jump_deg
            {
                continue;
            }
            return Some((k, k_from_camera));
        }
        None
    }

    /// The dense grid of `frame`, in the buffers kept from the last frame (the tracked path
    /// puts them back).
    fn build_grid(&mut self, frame: &RgbdFrame) -> DepthGrid {
        let mut grid = std::mem::take(&mut self.grid_buffer);
        // The photometric term compares colour at depth pixels: a rolling shutter shifts rows
        // of colour against depth by the motion during the readout, so it is left out then.
        let rgb = self
            .config
            .dense
            .photometric_sigma
            .filter(|_| self.config.rolling_shutter_readout_s.is_none())
            .map(|_| &frame.rgb);
        grid.rebuild(
            &frame.depth_m,
            rgb,
            &self.camera,
            self.config.dense.target_stride,
            self.config.dense.max_depth_m,
        );
        grid
    }

    /// The points a new keyframe keeps for dense refinement.
    fn keyframe_cloud(&self, grid: Option<&DepthGrid>) -> DenseCloud {
        let step =
            (self.config.dense.source_stride / self.config.dense.target_stride.max(1)).max(1);
        grid.map(|g| g.sample(step)).unwrap_or_default()
    }

    /// Replaces the registration's pose against keyframe `kf` by the dense one where that is
    /// acceptable (see [`crate::dense::acceptable`]).
    fn densify(&mut self, kf: usize, reg: &mut Registration, grid: Option<&DepthGrid>) {
        if let Some(pose) = self.dense_pose(kf, reg, grid) {
            reg.current_from_keyframe = pose;
            self.stats.dense_refined += 1;
        }
    }

    /// The dense `current_from_keyframe` against keyframe `kf`, if acceptable.
    fn dense_pose(&self, kf: usize, reg: &Registration, grid: Option<&DepthGrid>) -> Option<Se3> {
        let grid = grid?;
        let source = &self.keyframes[kf].dense;
        if source.points.is_empty() {
            return None;
        }
        let config = &self.config.dense;
        align_point_to_plane(
            source,
            grid,
            &self.camera,
            &reg.current_from_keyframe,
            config,
        )
        .filter(|a| acceptable(a, &reg.current_from_keyframe, config))
        .map(|a| a.b_from_a)
    }

    fn lose(&mut self, mut outcome: TrackOutcome, reason: LostReason) -> TrackOutcome {
        self.stats.lost += 1;
        self.lost = true;
        outcome.state = TrackingState::Lost(reason);
        outcome
    }

    fn add_keyframe(
        &mut self,
        frame_index: usize,
        timestamp_s: f64,
        features: FrameFeatures,
        dense: DenseCloud,
        world_from_camera: Se3,
        from: Option<(usize, &Registration)>,
    ) -> usize {
        let id = self.keyframes.len();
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
            // Indices are valid and the information is positive definite by construction.
            let _ = self.graph.add_edge(edge);
        }
        self.places.add(&features.descriptors);
        let t = world_from_camera.translation.vector;
        self.positions.add(&[t.x, t.y, t.z], id as u64);
        self.keyframes.push(Keyframe {
            id,
            frame_index,
            timestamp_s,
            features,
            dense,
        });
        self.stats.keyframes += 1;
        id
    }

    /// Registers `features` against keyframe `kf`; with a guess (`current_from_keyframe`)
    /// matching is guided, else brute force.
    fn register(
        &self,
        kf: usize,
        features: &FrameFeatures,
        guess: Option<&Se3>,
        frame_index: usize,
    ) -> std::result::Result<Registration, LostReason> {
        let keyframe = &self.keyframes[kf].features;
        let scale = self.extractor.scale_factor();
        let mut matches: Vec<Match> = Vec::new();
        if let Some(g) = guess {
            matches = match_guided(
                keyframe,
                features,
                g,
                &self.camera,
                scale,
                &self.config.matching,
            );
            if matches.len() < 4 * self.config.min_inliers {
                let wide = MatchConfig {
                    radius_px: self.config.matching.radius_px * 3.0,
                    ..self.config.matching
                };
                let more = match_guided(keyframe, features, g, &self.camera, scale, &wide);
                if more.len() > matches.len() {
                    matches = more;
                }
            }
        }
        if matches.len() < 2 * self.config.min_inliers {
            let brute = match_brute_force(
                &keyframe.descriptors,
                &features.descriptors,
                &self.config.matching,
            );
            if brute.len() > matches.len() {
                matches = brute;
            }
        }
        if matches.len() < self.config.min_inliers {
            return Err(LostReason::TooFewMatches {
                matches: matches.len(),
            });
        }
        // RANSAC over matches with depth on both sides.
        let (data, index): (Vec<Correspondence>, Vec<usize>) = matches
            .iter()
            .enumerate()
            .filter_map(|(m, mt)| {
                let a = keyframe.points_in_camera[mt.query]?;
                let b = features.points_in_camera[mt.train]?;
                Some((
                    Correspondence {
                        point_in_a: to_f64(&a),
                        point_in_b: to_f64(&b),
                    },
                    m,
                ))
            })
            .unzip();
        let mut sampler = UniformSampler::new(
            self.config.seed ^ (frame_index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ kf as u64,
        );
        let initial = match ransac(
            &RigidEstimator,
            &self.config.threshold,
            &mut sampler,
            &data,
            &self.config.ransac,
        ) {
            Some(r) => {
                let mut keep = vec![false; matches.len()];
                for (&m, &inl) in index.iter().zip(&r.inliers) {
                    keep[m] = inl;
                }
                Some((r.model, keep))
            }
            None => None,
        };
        let Some((initial, ransac_inliers)) = initial else {
            return Err(LostReason::TooFewInliers { inliers: 0 });
        };
        let observations: Vec<Observation> = matches
            .iter()
            .zip(&ransac_inliers)
            .filter_map(|(mt, &inl)| {
                let p = keyframe.points_in_camera[mt.query]?;
                let k = &features.keypoints[mt.train];
                let depth = features.points_in_camera[mt.train].map(|q| f64::from(q.z));
                let sigma = f64::from(scale).powi(i32::from(k.octave));
                let obs = Observation {
                    point_in_reference: to_f64(&p),
                    pixel: [f64::from(k.x), f64::from(k.y)],
                    depth_m: depth,
                    sigma_px: sigma,
                };
                // RANSAC outliers with depth are dropped; matches without current depth are
                // kept if they reproject near their keypoint under the RANSAC pose.
                if depth.is_some() {
                    return inl.then_some(obs);
                }
                let q = initial * obs.point_in_reference;
                let px = self.camera.project(&q)?;
                let e = ((px.x - obs.pixel[0]).powi(2) + (px.y - obs.pixel[1]).powi(2)).sqrt();
                (e < 8.0 * sigma).then_some(obs)
            })
            .collect();
        let refined = refine_pose(&observations, &initial, &self.camera, 3, 6);
        let Some(refined) = refined else {
            return Err(LostReason::TooFewInliers { inliers: 0 });
        };
        let inliers = refined.inlier_count();
        if inliers < self.config.min_inliers {
            return Err(LostReason::TooFewInliers { inliers });
        }
        Ok(Registration {
            current_from_keyframe: refined.current_from_reference,
            matches: matches.len(),
            inliers,
        })
    }

    /// Tries keyframes best appearance first; the one with most inliers above the bound wins.
    fn relocalise(
        &self,
        features: &FrameFeatures,
        frame_index: usize,
    ) -> Option<(usize, Registration)> {
        let mut candidates: Vec<usize> = self
            .places
            .query(
                &features.descriptors,
                self.config.relocalisation_candidates,
                |_| true,
            )
            .into_iter()
            .map(|c| c.keyframe)
            .collect();
        if !candidates.contains(&self.reference) {
            candidates.push(self.reference);
        }
        candidates
            .into_iter()
            .filter_map(|kf| {
                self.register(kf, features, None, frame_index)
                    .ok()
                    .filter(|r| r.inliers >= self.config.relocalisation_inliers)
                    .map(|r| (kf, r))
            })
            .max_by_key(|(kf, r)| (r.inliers, usize::MAX - kf))
    }

    /// Registers the new keyframe against the few keyframes before its reference and adds an
    /// edge for each that registers: a chain with these extra links drifts less.
    fn add_covisibility_edges(
        &mut self,
        id: usize,
        reference: usize,
        frame_index: usize,
        grid: Option<&DepthGrid>,
    ) {
        let world_from_new = self.graph.poses[id];
        let count = self.config.covisibility_edges;
        let earlier: Vec<usize> = (reference.saturating_sub(count)..reference).rev().collect();
        for k in earlier {
            let guess = world_from_new.inverse() * self.graph.poses[k];
            let Ok(mut reg) =
                self.register(k, &self.keyframes[id].features, Some(&guess), frame_index)
            else {
                continue;
            };
            self.densify(k, &mut reg, grid);
            let _ = self.graph.add_edge(Edge {
                from: k,
                to: id,
                measurement: reg.current_from_keyframe.inverse(),
                information: edge_information(),
                kernel: RobustKernel::Huber(3.0),
            });
        }
    }

    /// The rolling shutter of this frame at `timestamp_s`: the configured readout and the motion
    /// model's angular velocity (none while lost or before two frames are tracked).
    fn rolling_shutter(&self, timestamp_s: f64) -> Option<RollingShutter> {
        let readout_s = self.config.rolling_shutter_readout_s?;
        let (_, velocity) = self.last.as_ref().filter(|_| !self.lost)?;
        let previous_s = self.frames.last()?.timestamp_s;
        let dt = timestamp_s - previous_s;
        if !(dt > 0.0 && dt.is_finite()) {
            return None;
        }
        // velocity = camera_{t−1}_from_camera_t; constant velocity carries it to t + δ.
        Some(RollingShutter {
            readout_s,
            angular_velocity_rad_s: velocity.rotation.scaled_axis() / dt,
        })
    }

    /// The sliding-window optimisation of [`SlamConfig::local_window`] ending at keyframe
    /// `newest`; true if it moved the poses. Keyframe 0 never moves (it fixes the gauge); a
    /// window whose solve fails leaves the poses as they were.
    fn optimize_window(&mut self, newest: usize) -> bool {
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
            // Copied from a valid graph: indices distinct, information positive definite.
            let _ = local.add_edge(Edge { from, to, ..*e });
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

    /// Looks for, verifies and applies loop closures for the new keyframe `id`.
    /// A closure whose optimisation fails is taken back (edge and poses), so tracking goes on.
    fn close_loops(
        &mut self,
        id: usize,
        frame_index: usize,
        grid: Option<&DepthGrid>,
    ) -> Vec<LoopClosure> {
        let start = Instant::now();
        let cfg = self.config.loop_closure;
        if id < cfg.min_keyframe_gap {
            return Vec::new();
        }
        let newest_allowed = id - cfg.min_keyframe_gap;
        let world_from_new = self.graph.poses[id];
        let t = world_from_new.translation.vector;
        let axis = world_from_new.rotation * nalgebra::Vector3::z();
        // Spatial candidates, closest first, then appearance ones: (keyframe, spatial?).
        let mut near = self.positions.within::<SquaredEuclidean>(
            &[t.x, t.y, t.z],
            cfg.search_radius_m * cfg.search_radius_m,
        );
        near.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.item.cmp(&b.item)));
        let mut candidates: Vec<(usize, bool)> = near
            .iter()
            .map(|n| n.item as usize)
            .filter(|&k| {
                let other_axis = self.graph.poses[k].rotation * nalgebra::Vector3::z();
                k <= newest_allowed
                    && axis.angle(&other_axis).to_degrees() <= cfg.max_view_angle_deg
            })
            .take(cfg.max_verifications)
            .map(|k| (k, true))
            .collect();
        let features = &self.keyframes[id].features;
        for c in self
            .places
            .query(&features.descriptors, cfg.appearance_candidates, |k| {
                k <= newest_allowed
            })
        {
            if !candidates.iter().any(|&(k, _)| k == c.keyframe) {
                candidates.push((c.keyframe, false));
            }
        }
        // Candidates that verify, in order, up to the per-keyframe cap, each becomes an edge;
        // one optimisation applies them together.
        let accepted: Vec<(usize, Registration)> = candidates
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
        let mut accepted = accepted;
        for (k, reg) in &mut accepted {
            self.densify(*k, reg, grid);
        }
        if accepted.is_empty() {
            return Vec::new();
        }
        let before = self.graph.poses.clone();
        let edges_before = self.graph.edges.len();
        for (k, reg) in &accepted {
            let edge = Edge {
                from: *k,
                to: id,
                measurement: reg.current_from_keyframe.inverse(),
                information: edge_information(),
                kernel: RobustKernel::Dcs(cfg.dcs_phi),
            };
            // Indices are valid and the information is positive definite by construction.
            let _ = self.graph.add_edge(edge);
        }
        if self.optimize().is_err() {
            self.graph.edges.truncate(edges_before);
            self.graph.poses = before;
            return Vec::new();
        }
        let optimise_ms = start.elapsed().as_secs_f64() * 1e3;
        let closures: Vec<LoopClosure> = accepted
            .iter()
            .map(|(k, reg)| LoopClosure {
                keyframe: id,
                matched: *k,
                inliers: reg.inliers,
                corrected: self.graph.poses.clone(),
                optimise_ms,
            })
            .collect();
        self.stats.loop_closures += closures.len();
        self.loops.extend(closures.iter().cloned());
        closures
    }
}

/// The information of a registration as a pose-graph edge.
///
/// The Gauss–Newton information of one registration treats the keyframe's 3D points as exact
/// and its errors as independent, so it is too confident by orders of magnitude, and the
/// overconfidence varies with the number of inliers; a loop closure's residual (the drift of
/// the chain) then looks like an outlier to the robust kernel. Every edge therefore gets the
/// same information, σ = 1 cm per axis in translation and 0.5° in rotation, which is about the
/// RPE of one keyframe step.
/// Levenberg–Marquardt iterations of the sliding-window optimisation at most (it starts at
/// the tracked poses, a few centimetres from its optimum).
const LOCAL_WINDOW_ITERATIONS: usize = 10;

fn edge_information() -> Matrix6<f64> {
    let t = 1.0 / (0.01f64 * 0.01);
    let r = 1.0 / 0.5f64.to_radians().powi(2);
    Matrix6::from_diagonal(&nalgebra::Vector6::new(t, t, t, r, r, r))
}
