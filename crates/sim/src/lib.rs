//! pvmap-sim: synthetic indoor worlds with exact ground truth, rendered to TUM-format
//! RGB-D sequences with labels.
//!
//! Not implemented yet: this crate holds only its documentation until the synthetic-worlds issue
//! lands. See `ARCHITECTURE.md` at the repository root.
