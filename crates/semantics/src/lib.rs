//! pvmap-semantics: label sets, probability images, the `Segmenter` trait, an oracle
//! segmenter and segmentation metrics.
//!
//! Not implemented yet: this crate holds only its documentation until the semantic-map issue
//! lands. See `ARCHITECTURE.md` at the repository root.
