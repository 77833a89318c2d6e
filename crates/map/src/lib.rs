//! pvmap-map: the semantic voxel map with recursive Bayesian label fusion, keyframe
//! anchoring, PLY export and a native file format.
//!
//! Not implemented yet: this crate holds only its documentation until the semantic-map issue
//! lands. See `ARCHITECTURE.md` at the repository root.
