//! The pipeline's memory budget: its per-keyframe buffers planned from the frame size and the
//! label set before the first frame, and a bound on the keyframes waiting for the worker.
//!
//! What grows with image size × classes: the frames in the worker's queue and backlog, the
//! segmenter's probabilities (one being fused and one handed back for reuse), the map's
//! per-frame buffers and the observations it keeps for re-anchoring
//! ([`pvmap_map::SemanticVoxelMap::frame_memory_bound`] times `max_kept_keyframes`). Their sum
//! must fit the budget, or the pipeline is refused before it starts; what is left of the
//! budget bounds the backlog, and a keyframe past it makes tracking wait for the worker
//! instead of holding another frame. The segmenter's own working memory (an ONNX model's plan)
//! has its own budget (`pvmap_onnx::OnnxModel::set_memory_limit`); the voxels grow with the
//! space explored, not with the frame, and are not planned here.

use pvmap_map::SemanticVoxelMap;
use pvmap_semantics::Segmenter;

use super::{PipelineConfig, PipelineError, Result};

/// The planned memory of one pipeline ([`super::Pipeline::memory`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryPlan {
    /// The budget, bytes.
    pub limit_bytes: u64,
    /// One frame (colour and depth), bytes.
    pub frame_bytes: u64,
    /// Everything planned but the backlog, bytes: the frames in flight, two probability
    /// images, the map's buffers and its kept observations, each at its bound.
    pub fixed_bytes: u64,
}

/// `bytes` in GB with two decimals.
pub(super) fn gb(bytes: u64) -> String {
    format!("{:.2} GB", bytes as f64 / 1e9)
}

/// `bytes` in MB below a GB, else in GB.
fn size(bytes: u64) -> String {
    if bytes < 1_000_000_000 {
        format!("{:.1} MB", bytes as f64 / 1e6)
    } else {
        gb(bytes)
    }
}

impl MemoryPlan {
    /// Plans a pipeline of `config` for frames of `width × height` segmented by `segmenter`;
    /// refuses one that cannot fit, naming every share.
    pub(super) fn new(
        config: &PipelineConfig,
        width: u32,
        height: u32,
        segmenter: &dyn Segmenter,
    ) -> Result<Self> {
        let limit_bytes = config.memory_limit_bytes();
        let pixels = u64::from(width) * u64::from(height);
        // Colour (3 bytes) and depth (an f32) a pixel.
        let frame_bytes = pixels * 7;
        let classes = segmenter.label_set().len();
        let (out_w, out_h) = segmenter.output_size(width, height);
        let probability_bytes = u64::from(out_w) * u64::from(out_h) * classes as u64 * 4;
        let map = SemanticVoxelMap::frame_memory_bound(&config.mapping, classes, width, height);
        let kept = config
            .mapping
            .max_kept_keyframes
            .map_or(1, |n| n.get() as u64);
        // The queue, the keyframe the worker holds and the one tracking has just made.
        let in_flight = config.queue as u64 + 2;
        let shares = [
            in_flight * frame_bytes,
            2 * probability_bytes,
            map.buffer_bytes,
            kept * map.observation_bytes,
        ];
        let fixed_bytes = shares.iter().fold(0u64, |a, &b| a.saturating_add(b));
        if fixed_bytes > limit_bytes {
            return Err(PipelineError::Memory {
                needed_bytes: fixed_bytes,
                limit_bytes,
                detail: format!(
                    "{width}x{height} frames with {classes} classes ({}): {in_flight} frames in \
                     flight {}, 2 probability images of {out_w}x{out_h} {}, the map's buffers {}, \
                     {kept} kept observations of up to {} each {}",
                    segmenter.label_set().name(),
                    size(shares[0]),
                    size(shares[1]),
                    size(shares[2]),
                    size(map.observation_bytes),
                    size(shares[3]),
                ),
            });
        }
        Ok(Self {
            limit_bytes,
            frame_bytes,
            fixed_bytes,
        })
    }

    /// Keyframes the backlog may hold before tracking waits for the worker (at least one).
    pub fn backlog_frames(&self) -> usize {
        let room = self.limit_bytes - self.fixed_bytes;
        (room / self.frame_bytes.max(1)).clamp(1, usize::MAX as u64) as usize
    }
}
