//! pvmap-slam: graph-based RGB-D SLAM.
//!
//! The back end: SE(3) Lie maps ([`lie`]), pose graphs with robust kernels and a
//! Levenberg–Marquardt solver on faer's sparse Cholesky ([`pose_graph`]), chordal
//! initialisation ([`chordal`]), g2o files ([`g2o`]), synthetic graphs of any size
//! ([`synthetic`]). The front end: ORB features ([`features`], and OpenCV's behind the `opencv`
//! feature), matching ([`matching`]), RANSAC with a rigid 3-point estimator ([`ransac`]),
//! robust pose refinement ([`refine`]), a place index for relocalisation and loop candidates
//! ([`place`]), and the streaming tracker with keyframes and loop closure ([`system`]).
//! Evaluation: Umeyama alignment ([`align`]), ATE and RPE ([`eval`]).
//!
//! ```
//! use pvmap_slam::g2o::{parse_g2o, InformationPolicy};
//! use pvmap_slam::pose_graph::SolverConfig;
//!
//! let text = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1.1 0 0 0 0 0 1\n\
//!             EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1\n";
//! let mut g = parse_g2o(text, "inline.g2o".as_ref(), InformationPolicy::Reject)?;
//! g.graph.optimize(&SolverConfig::default())?;
//! assert!((g.graph.poses()[1].translation.x - 1.0).abs() < 1e-9);
//! # Ok::<(), pvmap_slam::error::SlamError>(())
//! ```
#![deny(missing_docs)]

pub mod align;
pub mod certificate;
pub mod chordal;
pub mod dense;
pub mod error;
pub mod eval;
pub mod features;
pub mod g2o;
pub mod lie;
pub mod matching;
#[cfg(feature = "opencv")]
pub mod opencv_orb;
pub mod place;
pub mod pose_graph;
pub mod ransac;
pub mod refine;
pub mod synthetic;
pub mod system;

pub use chordal::chordal_initialize;
pub use error::{Result, SlamError};
pub use pose_graph::{Edge, PoseGraph, RobustKernel, SolverConfig, SolverReport, SolverStatus};
pub use system::{
    Anchor, Keyframe, KeyframeId, KeyframePolicy, LoopClosure, LoopConfig, LostReason, Slam,
    SlamConfig, SlamStats, TrackOutcome, TrackingState,
};
