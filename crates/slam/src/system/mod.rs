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
//! of a few hundred nodes solves in milliseconds). After a [`LoopClosure`] a map re-anchors to
//! [`Slam::keyframe_pose`]s.
//!
//! Dense refinement ([`crate::dense`], point-to-plane ICP on the depth images) then polishes
//! the feature estimate: of every tracked frame, or only of the graph's edges, as
//! [`crate::dense::DenseConfig::mode`] says; it is kept only where it is well conditioned and close to the
//! feature estimate.
//!
//! Every frame's pose is stored relative to its keyframe, so the trajectory follows the graph's
//! corrections. Runs are deterministic: RANSAC draws from a generator seeded with the config's
//! seed and the frame index.

//! Parts, each in its own module behind the [`Slam`] façade:
//!
//! | module | concern |
//! |---|---|
//! | `config` | [`SlamConfig`] and its parts; the tuned numbers that are constants |
//! | `outcome` | what a frame gives: [`TrackOutcome`], [`TrackingState`], [`LostReason`], counters |
//! | `tracker` | the tracker's state between frames: uninitialised, tracking (reference keyframe and motion model), lost (with why) |
//! | `registration` | one `Registration` of a frame against a keyframe: matching, RANSAC, refinement |
//! | `keyframes` | the keyframes with their appearance and position indices; the reuse policy's candidates |
//! | `loops` | loop candidates, and a pose-graph transaction that rolls itself back |
//! | `mapping` | a new keyframe's node and edges, covisibility edges, the sliding window, loop closing |

mod config;
mod keyframes;
mod loops;
mod mapping;
mod outcome;
mod registration;
mod tracker;

use std::time::Instant;

use nalgebra::Matrix6;
use pvmap_core::image::is_valid_depth;
use pvmap_core::trajectory::StampedPose;
use pvmap_core::{PinholeCamera, RgbdFrame, Trajectory};

use crate::dense::{acceptable, align_point_to_plane, DenseCloud, DenseMode, DepthGrid};
use crate::error::{Result, SlamError};
use crate::features::{FeatureExtractor, FrameFeatures, OrbExtractor, RollingShutter};
use crate::lie::Se3;
use crate::pose_graph::{PoseGraph, SolverConfig};

pub use config::{KeyframePolicy, LoopConfig, SlamConfig};
// The tracker's fixed tuning (config.rs: each constant says where its value comes from) is
// the crate's own, not settings: not exported.
use config::{EDGE_SIGMA_DEG, EDGE_SIGMA_M};
pub use outcome::{
    Anchor, Keyframe, KeyframeId, LoopClosure, LostReason, SlamStats, TrackOutcome, TrackTimings,
    TrackingState,
};
use registration::Registration;

use keyframes::{angle_deg, reuse_candidates, KeyframeStore};
use registration::Registrar;
use tracker::{Motion, TrackerState};

/// Where a frame hangs in the graph.
struct FrameRecord {
    timestamp_s: f64,
    keyframe: usize,
    keyframe_from_camera: Se3,
}

/// The SLAM system.
pub struct Slam {
    camera: PinholeCamera,
    config: SlamConfig,
    extractor: Box<dyn FeatureExtractor>,
    store: KeyframeStore,
    graph: PoseGraph,
    frames: Vec<FrameRecord>,
    loops: Vec<LoopClosure>,
    state: TrackerState,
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

/// The information of a registration as a pose-graph edge ([`EDGE_SIGMA_M`],
/// [`EDGE_SIGMA_DEG`]).
fn edge_information() -> Matrix6<f64> {
    let t = 1.0 / (EDGE_SIGMA_M * EDGE_SIGMA_M);
    let r = 1.0 / EDGE_SIGMA_DEG.to_radians().powi(2);
    Matrix6::from_diagonal(&nalgebra::Vector6::new(t, t, t, r, r, r))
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
        config.validate()?;
        Ok(Self {
            camera,
            config,
            extractor,
            store: KeyframeStore::new(),
            graph: PoseGraph::default(),
            frames: Vec::new(),
            loops: Vec::new(),
            state: TrackerState::Uninitialised,
            stats: SlamStats::default(),
            grid_buffer: DepthGrid::default(),
        })
    }

    /// Sets the first keyframe's pose (for example the ground truth's first pose, so the map
    /// lives in its world); returns false, changing nothing, once a frame has been tracked.
    pub fn set_initial_pose(&mut self, world_from_camera: Se3) -> bool {
        if !self.store.is_empty() {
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
        self.store.all()
    }

    /// A keyframe's current `world_from_camera`.
    pub fn keyframe_pose(&self, id: KeyframeId) -> Option<Se3> {
        self.graph.poses.get(id.0).copied()
    }

    /// Every keyframe's current `world_from_camera`, by id: what a map re-anchors from
    /// (`pvmap_map::SemanticVoxelMap::reanchor`).
    pub fn keyframe_poses(&self) -> std::collections::BTreeMap<KeyframeId, Se3> {
        self.store
            .all()
            .iter()
            .filter_map(|k| Some((k.id, self.keyframe_pose(k.id)?)))
            .collect()
    }

    /// Why tracking is lost now (the reason of the last frame lost since the map started);
    /// `None` while tracking or before the first keyframe.
    pub fn lost_reason(&self) -> Option<&LostReason> {
        match &self.state {
            TrackerState::Lost { reason, .. } => Some(reason),
            _ => None,
        }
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
        increasing(self.store.all().iter().map(|k| StampedPose {
            timestamp_s: k.timestamp_s,
            world_from_camera: self.graph.poses[k.id.0],
        }))
    }

    /// Optimises the keyframe graph now (loop closure already does this when it adds an edge),
    /// and re-indexes the keyframe positions that loop-closure candidates are searched in.
    pub fn optimize(&mut self) -> Result<crate::pose_graph::SolverReport> {
        let report = self.graph.optimize(&SolverConfig::default())?;
        self.store.reindex(&self.graph.poses);
        Ok(report)
    }

    fn registrar(&self) -> Registrar<'_> {
        Registrar {
            camera: &self.camera,
            config: &self.config,
            scale_factor: self.extractor.scale_factor(),
        }
    }

    /// Registers `features` against keyframe `kf` (see [`Registrar::register`]).
    fn register(
        &self,
        kf: usize,
        features: &FrameFeatures,
        guess: Option<&Se3>,
        frame_index: usize,
    ) -> std::result::Result<Registration, LostReason> {
        self.registrar().register(
            kf,
            &self.store.get(kf).features,
            features,
            guess,
            frame_index,
        )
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
            anchor: None,
            loop_closures: Vec::new(),
            timings: TrackTimings {
                features_ms,
                ..TrackTimings::default()
            },
        };
        // Every frame needs the dense grid in EveryFrame mode; in Keyframes mode only new
        // keyframes do, and it is built below when one is made.
        let mut grid = (self.config.dense.mode == DenseMode::EveryFrame
            || (self.config.dense.mode == DenseMode::Keyframes && self.store.is_empty()))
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
        let (reference, motion) = match &self.state {
            TrackerState::Uninitialised => {
                return self.initialise(frame, features, grid, outcome);
            }
            TrackerState::Tracking(m) => (m.reference, Some(*m)),
            TrackerState::Lost { reference, .. } => (*reference, None),
        };
        let track_start = Instant::now();
        let tracked = match motion {
            None => self
                .relocalise(&features, frame_index, reference)
                .map(|(kf, reg)| {
                    let state = TrackingState::Relocalised {
                        keyframe: KeyframeId(kf),
                    };
                    (kf, reg, state)
                })
                .ok_or((LostReason::NotRelocalised, 0, 0)),
            Some(m) => {
                let world_from_ref = self.graph.poses[reference];
                let guess = (m.world_from_camera * m.velocity).inverse() * world_from_ref;
                self.register(reference, &features, Some(&guess), frame_index)
                    .map_err(|reason| (reason, 0, 0))
                    .and_then(|reg| {
                        let world_from_camera =
                            world_from_ref * reg.current_from_keyframe.inverse();
                        let step = m.world_from_camera.inverse() * world_from_camera;
                        let (dt, dr) = (step.translation.vector.norm(), angle_deg(&step));
                        if dt > self.config.max_jump_m || dr > self.config.max_jump_deg {
                            let jump = LostReason::Jump {
                                translation_m: dt,
                                rotation_deg: dr,
                            };
                            return Err((jump, reg.matches, reg.inliers));
                        }
                        Ok((reference, reg, TrackingState::Tracking))
                    })
            }
        };
        let (reference, mut registration, state) = match tracked {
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
            self.densify_against_model(reference, &mut registration, grid.as_ref());
        }
        outcome.timings.tracking_ms = track_start.elapsed().as_secs_f64() * 1e3;
        let map_start = Instant::now();
        let world_from_ref = self.graph.poses[reference];
        let mut ref_from_camera = registration.current_from_keyframe.inverse();
        let mut world_from_camera = world_from_ref * ref_from_camera;
        // A relocalised frame starts the motion model afresh.
        let (velocity, first_inliers) = match motion {
            Some(m) if !relocalised => (
                m.world_from_camera.inverse() * world_from_camera,
                m.reference_inliers.unwrap_or(registration.inliers),
            ),
            _ => (Se3::identity(), registration.inliers),
        };
        self.stats.tracked += 1;
        if relocalised {
            self.stats.relocalisations += 1;
        }
        outcome.matches = registration.matches;
        outcome.inliers = registration.inliers;
        outcome.state = state;

        let policy = &self.config.keyframe;
        let make_keyframe = !relocalised
            && (ref_from_camera.translation.vector.norm() > policy.max_translation_m
                || angle_deg(&ref_from_camera) > policy.max_rotation_deg
                || registration.inliers < policy.min_inliers
                || (registration.inliers as f64) < policy.min_inlier_ratio * first_inliers as f64);
        let reuse = if make_keyframe {
            self.reusable_keyframe(
                &features,
                &world_from_camera,
                reference,
                frame_index,
                grid.as_ref(),
            )
        } else {
            None
        };
        let next = if let Some((k, k_from_camera)) = reuse {
            world_from_camera = self.graph.poses[k] * k_from_camera;
            self.stats.keyframes_reused += 1;
            outcome.reused_keyframe = Some(KeyframeId(k));
            self.record(frame.timestamp_s, k, k_from_camera, &mut outcome);
            Motion {
                reference: k,
                reference_inliers: None,
                world_from_camera,
                velocity,
            }
        } else if make_keyframe {
            if self.config.dense.mode == DenseMode::Keyframes {
                grid = Some(self.build_grid(frame));
                self.densify(reference, &mut registration, grid.as_ref());
                ref_from_camera = registration.current_from_keyframe.inverse();
                world_from_camera = world_from_ref * ref_from_camera;
            }
            let dense = self.keyframe_cloud(grid.as_ref());
            let id = self.add_keyframe(
                frame_index,
                frame.timestamp_s,
                features,
                dense,
                world_from_camera,
                Some((reference, &registration)),
            )?;
            outcome.keyframe = Some(KeyframeId(id));
            self.record(frame.timestamp_s, id, Se3::identity(), &mut outcome);
            self.add_covisibility_edges(id, reference, frame_index, grid.as_ref())?;
            if self.optimize_window(id) {
                world_from_camera = self.graph.poses[id];
            }
            if self.config.loop_closure.enabled {
                outcome.loop_closures = self.close_loops(id, frame_index, grid.as_ref());
                if !outcome.loop_closures.is_empty() {
                    // The corrected pose of this frame is its keyframe's.
                    world_from_camera = self.graph.poses[id];
                }
            }
            Motion {
                reference: id,
                reference_inliers: None,
                world_from_camera,
                velocity,
            }
        } else {
            self.record(frame.timestamp_s, reference, ref_from_camera, &mut outcome);
            Motion {
                reference,
                reference_inliers: Some(first_inliers),
                world_from_camera,
                velocity,
            }
        };
        outcome.world_from_camera = Some(next.world_from_camera);
        self.state = TrackerState::Tracking(next);
        outcome.timings.mapping_ms = map_start.elapsed().as_secs_f64() * 1e3;
        if let Some(grid) = grid {
            self.grid_buffer = grid;
        }
        Ok(outcome)
    }

    /// Keeps a tracked frame's place in the graph, and says it in the outcome.
    fn record(
        &mut self,
        timestamp_s: f64,
        keyframe: usize,
        keyframe_from_camera: Se3,
        outcome: &mut TrackOutcome,
    ) {
        self.frames.push(FrameRecord {
            timestamp_s,
            keyframe,
            keyframe_from_camera,
        });
        outcome.anchor = Some(Anchor {
            keyframe: KeyframeId(keyframe),
            keyframe_from_camera,
        });
    }

    /// The first keyframe, from the first frame with enough features.
    fn initialise(
        &mut self,
        frame: &RgbdFrame,
        features: FrameFeatures,
        grid: Option<DepthGrid>,
        mut outcome: TrackOutcome,
    ) -> Result<TrackOutcome> {
        let pose = self.config.initial_world_from_camera;
        let dense = self.keyframe_cloud(grid.as_ref());
        let id = self.add_keyframe(
            outcome.frame_index,
            frame.timestamp_s,
            features,
            dense,
            pose,
            None,
        )?;
        self.record(frame.timestamp_s, id, Se3::identity(), &mut outcome);
        self.state = TrackerState::Tracking(Motion {
            reference: id,
            reference_inliers: None,
            world_from_camera: pose,
            velocity: Se3::identity(),
        });
        self.stats.tracked += 1;
        outcome.world_from_camera = Some(pose);
        outcome.state = TrackingState::Initialised;
        outcome.keyframe = Some(KeyframeId(id));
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
        reference: usize,
        frame_index: usize,
        grid: Option<&DepthGrid>,
    ) -> Option<(usize, Se3)> {
        let policy = &self.config.keyframe;
        for k in reuse_candidates(&self.graph.poses, world_from_camera, reference, policy) {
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
        let pose = self.dense_pose_from(&self.store.get(kf).dense, reg, grid);
        self.take_dense(pose, reg);
    }

    /// [`Self::densify`] against the model of `kf` and the
    /// [`DenseConfig::model_keyframes`](crate::dense::DenseConfig::model_keyframes) before it.
    fn densify_against_model(
        &mut self,
        kf: usize,
        reg: &mut Registration,
        grid: Option<&DepthGrid>,
    ) {
        let count = self.config.dense.model_keyframes.min(kf);
        if count == 0 || grid.is_none() {
            return self.densify(kf, reg, grid);
        }
        let kf_from_world = self.graph.poses[kf].inverse();
        let others: Vec<(&DenseCloud, Se3)> = (kf - count..kf)
            .rev()
            .map(|k| {
                (
                    &self.store.get(k).dense,
                    kf_from_world * self.graph.poses[k],
                )
            })
            .collect();
        let model = self.store.get(kf).dense.merged(&others);
        let pose = self.dense_pose_from(&model, reg, grid);
        self.take_dense(pose, reg);
    }

    fn take_dense(&mut self, pose: Option<Se3>, reg: &mut Registration) {
        if let Some(pose) = pose {
            reg.current_from_keyframe = pose;
            self.stats.dense_refined += 1;
        }
    }

    /// The dense `current_from_keyframe` against keyframe `kf`, if acceptable.
    fn dense_pose(&self, kf: usize, reg: &Registration, grid: Option<&DepthGrid>) -> Option<Se3> {
        self.dense_pose_from(&self.store.get(kf).dense, reg, grid)
    }

    /// The dense `current_from_keyframe` from `source` (points in the keyframe's frame), if
    /// acceptable.
    fn dense_pose_from(
        &self,
        source: &DenseCloud,
        reg: &Registration,
        grid: Option<&DepthGrid>,
    ) -> Option<Se3> {
        let grid = grid?;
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
        self.state = self.state.lose(reason.clone());
        outcome.state = TrackingState::Lost(reason);
        outcome
    }

    /// Tries keyframes best appearance first, and the last reference; the one with most
    /// inliers above [`SlamConfig::relocalisation_inliers`] wins.
    fn relocalise(
        &self,
        features: &FrameFeatures,
        frame_index: usize,
        reference: usize,
    ) -> Option<(usize, Registration)> {
        let mut candidates = self.store.similar(
            &features.descriptors,
            self.config.relocalisation_candidates,
            |_| true,
        );
        if !candidates.contains(&reference) {
            candidates.push(reference);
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

    /// The rolling shutter of this frame at `timestamp_s`: the configured readout and the motion
    /// model's angular velocity (none while lost or before two frames are tracked).
    fn rolling_shutter(&self, timestamp_s: f64) -> Option<RollingShutter> {
        let readout_s = self.config.rolling_shutter_readout_s?;
        let velocity = self.state.motion()?.velocity;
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
}
