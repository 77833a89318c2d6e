//! Readers and writers for the files users hand to pvmap.

pub mod camera_file;
pub mod color_to_depth;
pub mod images;
pub mod recording;
pub mod sequence;
pub(crate) mod text;
pub mod tum;

pub use text::write_atomic;
