//! pvmap-slam: graph-based RGB-D SLAM (ORB + RANSAC front end, pose-graph back end on a
//! faer sparse Cholesky solver, loop closure, trajectory evaluation).
//!
//! Not implemented yet: this crate holds only its documentation until the front-end and
//! back-end issues land. See `ARCHITECTURE.md` at the repository root.
