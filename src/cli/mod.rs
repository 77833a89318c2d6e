//! Subcommands of the `pvmap` tool.

pub mod adapt;
pub mod bench;
pub mod export;
pub mod info;
pub mod map;
pub mod memory;
pub mod mesh;
pub mod segment;
pub mod sequence_args;
pub mod synth;
pub mod targets;
pub mod torch_compare;
pub mod track;
pub mod train;
pub mod weights;
