//! `SemanticVoxelMap`: hashed 8³ voxel blocks with per-voxel geometry and label distributions.
//!
//! Blocks are keyed by integer block coordinates `⌊p / (8 · voxel_size)⌋`. A block keeps a
//! 512-bit occupancy mask and its observed voxels only, in mask order (a voxel's slot is the
//! popcount of the mask below it), so memory follows the observed surface, not the volume.
//! 8³ rather than 16³: indoor surfaces are thin shells, and a plane crosses about 1/8 of an
//! 8³ block's voxels but only 1/16 of a 16³ block's, so smaller blocks waste less on masks and
//! hash entries per observed voxel while keeping the table small (a 5 × 4 m room: ~10⁴ blocks).
//!
//! Per voxel: the mean position (3 × u16 within the voxel, 0.3 µm steps at 2 cm), the mean
//! colour (3 × u8) and an observation count (u16) — 12 bytes — plus the labels: `Full`, C
//! f32 log-probabilities; `TopK(k)`, k × (u16 class, i16 log-probability) and an i16 residual.
//! `TopK(4)`: 12 + 16 + 2 = 30 bytes a voxel, plus the block's mask and table entry.
//!
//! Observations (the frames fused, by [`ObservationId`]) are kept so that the map can be rebuilt
//! at corrected poses. An observation integrated with its [`Anchor`] (the keyframe it hangs
//! from and its pose there, as SLAM hands it over) moves with that keyframe:
//! [`SemanticVoxelMap::reanchor`] takes the keyframes' new poses and nothing else, so no caller
//! keeps a second copy of which observation hangs where. Observations are most of a long run's
//! memory (about 2 MB a frame at 640×480), so [`MapConfig::max_kept_keyframes`] bounds them:
//! past the budget the oldest is *frozen* — its contribution stays in the map, folded into a
//! frozen base that rebuilds start from, and its cells are dropped, so it no longer moves when
//! poses are corrected. Rebuilding fuses the base, then the kept observations in id order: the
//! same order as integration, so a map that never froze one is unchanged by the budget.
//!
//! Frames are integrated in parallel without locks: the observation's cells are grouped by the
//! world block they land in, each group updates only its block, and groups run on the rayon pool.
//! Within a block cells are fused in observation order, so results do not depend on threads.

use std::collections::BTreeMap;

use rustc_hash::FxHashMap as HashMap;

use nalgebra::Point3;
use pvmap_core::{Anchor, Se3};
use rayon::prelude::*;

pub use crate::config::{LabelStorage, MapConfig};
use crate::error::{MapError, Result};
use crate::fusion::{self, TopKEntry};
use crate::integrate::FuseScratch;
use crate::observation::{Observation, ObserveScratch};

mod kept;

/// Voxels per block edge.
pub const BLOCK_EDGE: i32 = 8;
/// Voxels per block.
pub const BLOCK_VOXELS: usize = 512;

/// Upper bounds of one frame's cost to a map ([`SemanticVoxelMap::frame_memory_bound`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameMemoryBound {
    /// The frame's stored observation, kept for re-anchoring, bytes.
    pub observation_bytes: u64,
    /// The per-frame buffers the map keeps between integrations, bytes.
    pub buffer_bytes: u64,
}

/// The id of an observation in the map: a frame fused with [`SemanticVoxelMap::integrate`]
/// or [`SemanticVoxelMap::integrate_anchored`] (in `pvmap`'s pipeline a keyframe, or a frame
/// anchored to a keyframe that tracking reused), by which it is moved, removed or frozen. The
/// caller chooses the ids; the map orders them (rebuilds fuse observations in id order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct ObservationId(pub u64);

impl std::fmt::Display for ObservationId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

/// An observation kept for rebuilding: where it is fused, where it hangs, and its cells.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Kept {
    /// The pose it is fused at.
    pub world_from_camera: Se3,
    /// The keyframe it hangs from, where it was integrated anchored (not stored in map files:
    /// a loaded map's observations keep their poses).
    pub anchor: Option<Anchor>,
    /// Its aggregated cells.
    pub observation: Observation,
}

/// Geometry of one voxel: 12 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct VoxelGeometry {
    /// Mean position within the voxel, in 1/65536 of the voxel edge.
    pub offset: [u16; 3],
    /// Mean colour.
    pub color: [u8; 3],
    /// Observations fused (saturating).
    pub count: u16,
}

/// One 8³ block.
#[derive(Debug, Clone, PartialEq, Default)]
pub(crate) struct Block {
    pub mask: [u64; 8],
    pub geometry: Vec<VoxelGeometry>,
    /// Full: `voxels × C` log-probabilities.
    pub full: Vec<f32>,
    /// TopK: `voxels × k` entries.
    pub topk: Vec<TopKEntry>,
    /// TopK: one residual per voxel.
    pub residual: Vec<i16>,
}

impl Block {
    fn slot(&self, local: usize) -> Option<usize> {
        let (word, bit) = (local / 64, local % 64);
        if self.mask[word] >> bit & 1 == 0 {
            return None;
        }
        Some(self.rank(local))
    }

    pub(crate) fn rank(&self, local: usize) -> usize {
        let (word, bit) = (local / 64, local % 64);
        let below: u32 = self.mask[..word].iter().map(|m| m.count_ones()).sum();
        let partial = if bit == 0 {
            0
        } else {
            (self.mask[word] & ((1u64 << bit) - 1)).count_ones()
        };
        (below + partial) as usize
    }

    fn voxels(&self) -> usize {
        self.geometry.len()
    }
}

/// An observed voxel as [`SemanticVoxelMap::find`] gives it: block key, voxel within the
/// block, the block and the voxel's slot in it.
pub(crate) type Found<'a> = ([i32; 3], usize, &'a Block, usize);

/// What one integration did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct IntegrationStats {
    /// Camera-frame cells fused.
    pub cells: usize,
    /// Pixels those cells hold.
    pub pixels: usize,
    /// Voxels created.
    pub new_voxels: usize,
}

/// A voxel as seen through queries.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelInfo {
    /// Mean observed position, world frame.
    pub position: Point3<f32>,
    /// Mean colour.
    pub color: [u8; 3],
    /// Observations fused.
    pub count: u16,
    /// Most probable class.
    pub label: u16,
    /// Its probability.
    pub confidence: f32,
    /// Entropy of the distribution, nats.
    pub entropy: f32,
}

/// The semantic voxel map.
#[derive(Debug, Clone, PartialEq)]
pub struct SemanticVoxelMap {
    pub(crate) config: MapConfig,
    pub(crate) classes: usize,
    pub(crate) blocks: HashMap<[i32; 3], Block>,
    /// The observations kept for rebuilding, in the order they are fused.
    pub(crate) observations: BTreeMap<ObservationId, Kept>,
    /// The fused state of the frozen observations: where rebuilds start.
    pub(crate) frozen: HashMap<[i32; 3], Block>,
    /// The signed distance field of the frozen keyframes, at [`SemanticVoxelMap::tsdf_config`]
    /// (`None` until one freezes, and in a map loaded from a file).
    pub(crate) frozen_tsdf: Option<crate::tsdf::TsdfVolume>,
    /// Observations frozen (fused into the frozen base, their cells dropped).
    pub(crate) frozen_ids: std::collections::BTreeSet<ObservationId>,
    /// Buffers reused from frame to frame (not part of the map's value).
    scratch: Scratch,
}

/// The per-frame buffers of integration, kept so that a frame reuses memory already mapped
/// rather than faulting in ~15 MB of fresh pages. Not part of a map's value: a clone starts
/// empty, and any two compare equal.
#[derive(Default)]
struct Scratch {
    observe: ObserveScratch,
    fuse: FuseScratch,
}

impl std::fmt::Debug for Scratch {
    /// Its size only: the buffers are tens of megabytes of numbers.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scratch")
            .field("bytes", &(self.observe.bytes() + self.fuse.bytes()))
            .finish()
    }
}

impl Clone for Scratch {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl PartialEq for Scratch {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// Heap bytes of a block table: entries at its capacity plus each block's payload.
fn blocks_memory_bytes(blocks: &HashMap<[i32; 3], Block>) -> usize {
    // A hashbrown entry: key (12) + value + ~1 control byte, at the table's capacity.
    let entry = 12 + std::mem::size_of::<Block>() + 1;
    let table = blocks.capacity() * entry;
    let payload: usize = blocks
        .values()
        .map(|b| {
            b.geometry.capacity() * std::mem::size_of::<VoxelGeometry>()
                + b.full.capacity() * 4
                + b.topk.capacity() * std::mem::size_of::<TopKEntry>()
                + b.residual.capacity() * 2
        })
        .sum();
    table + payload
}

pub(crate) fn split_key(voxel: [i64; 3]) -> ([i32; 3], usize) {
    let e = i64::from(BLOCK_EDGE);
    let block = [
        voxel[0].div_euclid(e) as i32,
        voxel[1].div_euclid(e) as i32,
        voxel[2].div_euclid(e) as i32,
    ];
    let l = [
        voxel[0].rem_euclid(e),
        voxel[1].rem_euclid(e),
        voxel[2].rem_euclid(e),
    ];
    (block, (l[0] + e * (l[1] + e * l[2])) as usize)
}

impl SemanticVoxelMap {
    /// An empty map over `classes` labels.
    pub fn new(config: MapConfig, classes: usize) -> Result<Self> {
        config.validate()?;
        if classes == 0 || classes > usize::from(u16::MAX) {
            return Err(MapError::Config(format!(
                "{classes} classes: need 1 to 65535"
            )));
        }
        let mut config = config;
        if let LabelStorage::TopK(k) = config.storage {
            // Tracking more classes than exist is tracking them all.
            config.storage = LabelStorage::TopK(k.min(classes));
        }
        crate::tsdf::TsdfConfig {
            voxel_size_m: config.voxel_size_m,
            truncation_voxels: config.truncation_voxels,
            ..crate::tsdf::TsdfConfig::default()
        }
        .validate()?;
        Ok(Self {
            config,
            classes,
            blocks: HashMap::default(),
            observations: BTreeMap::new(),
            frozen: HashMap::default(),
            frozen_tsdf: None,
            frozen_ids: std::collections::BTreeSet::new(),
            scratch: Scratch::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Number of observed voxels.
    pub fn voxel_count(&self) -> usize {
        self.blocks.values().map(Block::voxels).sum()
    }

    /// Number of allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Observations frozen under [`MapConfig::max_kept_keyframes`]: fused, cells dropped.
    pub fn frozen_observations(&self) -> &std::collections::BTreeSet<ObservationId> {
        &self.frozen_ids
    }

    /// The observations integrated and kept (not frozen), with their current poses.
    pub fn observation_poses(&self) -> BTreeMap<ObservationId, Se3> {
        self.observations
            .iter()
            .map(|(id, kept)| (*id, kept.world_from_camera))
            .collect()
    }

    /// The kept observations that hang from a keyframe, with their anchors.
    pub fn anchors(&self) -> BTreeMap<ObservationId, Anchor> {
        self.observations
            .iter()
            .filter_map(|(id, kept)| Some((*id, kept.anchor?)))
            .collect()
    }

    /// Bytes of label storage per voxel in this map's mode.
    pub fn label_bytes_per_voxel(&self) -> usize {
        match self.config.storage {
            LabelStorage::Full => 4 * self.classes,
            LabelStorage::TopK(k) => 4 * k + 2,
        }
    }

    /// Heap bytes held by voxels, blocks and the block table (not the stored keyframe
    /// observations; see [`SemanticVoxelMap::observation_bytes`]).
    pub fn voxel_memory_bytes(&self) -> usize {
        blocks_memory_bytes(&self.blocks)
    }

    /// Heap bytes held by the frozen base (zero until a keyframe is frozen).
    pub fn frozen_memory_bytes(&self) -> usize {
        if self.frozen_ids.is_empty() {
            0
        } else {
            blocks_memory_bytes(&self.frozen)
        }
    }

    /// Bytes held by the keyframe observations kept for re-anchoring.
    pub fn observation_bytes(&self) -> usize {
        self.observations
            .values()
            .map(|kept| kept.observation.memory_bytes())
            .sum()
    }

    /// Bytes of the per-frame buffers the map keeps between integrations, so that a frame
    /// does not fault in fresh pages (`pvmap bench map`: 34 MB at 640×480 with 38 classes;
    /// the class sums, most of it, grow with the class count). Not counted by
    /// [`SemanticVoxelMap::voxel_memory_bytes`]; [`SemanticVoxelMap::release_buffers`] frees
    /// them.
    pub fn buffer_bytes(&self) -> usize {
        self.scratch.observe.bytes() + self.scratch.fuse.bytes()
    }

    /// Upper bounds of what one frame of `width × height` pixels costs a map of `config` with
    /// `classes` classes, from those figures alone (before any frame is seen): its stored
    /// observation (at most one cell per integrated pixel) and the per-frame buffers
    /// ([`SemanticVoxelMap::buffer_bytes`]) it may grow to. A caller that plans memory (the
    /// pipeline's budget) multiplies the first by [`MapConfig::max_kept_keyframes`].
    pub fn frame_memory_bound(
        config: &MapConfig,
        classes: usize,
        width: u32,
        height: u32,
    ) -> FrameMemoryBound {
        let stride = config.pixel_stride.max(1) as u64;
        let samples = u64::from(width).div_ceil(stride) * u64::from(height).div_ceil(stride);
        let c = classes as u64;
        FrameMemoryBound {
            // Mean point (12), colour (3), pixel count (4) and one byte a class per cell.
            observation_bytes: samples * (19 + c),
            // Per cell at most: its band's cell (40 B) and class sums (4 B a class), each in a
            // vector of up to twice its length; hash tables at up to four slots a cell (12 B
            // each) in the band and in the merge; the merge order (8 B, doubled); the fusion's
            // placed cells (two 16 B copies, doubled), block indices and block tables (~100 B).
            // Rows of keys and slots by column per band: 28 B a column, 32 rows a band.
            buffer_bytes: samples * (2 * (40 + 4 * c) + 2 * 48 + 16 + 64 + 100)
                + u64::from(width).div_ceil(stride) * 28 * u64::from(height).div_ceil(32),
        }
    }

    /// Frees the per-frame buffers (the next integration allocates them again), e.g. when a
    /// map is kept only for queries.
    pub fn release_buffers(&mut self) {
        self.scratch = Scratch::default();
    }

    /// The distribution of the voxel holding `point_in_world`, if observed.
    pub fn distribution(&self, point_in_world: &Point3<f32>) -> Option<Vec<f32>> {
        let (_, _, block, slot) = self.locate(point_in_world)?;
        Some(self.distribution_at(block, slot))
    }

    /// The block key, voxel within the block, block and slot holding `p`, if observed.
    fn locate(&self, p: &Point3<f32>) -> Option<Found<'_>> {
        let inv = 1.0 / self.config.voxel_size_m;
        self.find([
            (p.x * inv).floor() as i64,
            (p.y * inv).floor() as i64,
            (p.z * inv).floor() as i64,
        ])
    }

    /// The block key, voxel within the block, block and slot of voxel `voxel`, if observed.
    pub(crate) fn find(&self, voxel: [i64; 3]) -> Option<Found<'_>> {
        let (key, local) = split_key(voxel);
        let block = self.blocks.get(&key)?;
        Some((key, local, block, block.slot(local)?))
    }

    /// The mean observed position of a voxel found by [`SemanticVoxelMap::find`] (its
    /// geometry only: no label distribution is read).
    pub(crate) fn position_at(
        &self,
        key: &[i32; 3],
        local: usize,
        block: &Block,
        slot: usize,
    ) -> Point3<f32> {
        let g = block.geometry[slot];
        let v = self.config.voxel_size_m;
        let e = BLOCK_EDGE as usize;
        let l = [local % e, (local / e) % e, local / (e * e)];
        let coord = |k: usize| {
            let voxel = i64::from(key[k]) * i64::from(BLOCK_EDGE) + l[k] as i64;
            (voxel as f32 + f32::from(g.offset[k]) / 65535.0) * v
        };
        Point3::new(coord(0), coord(1), coord(2))
    }

    fn distribution_at(&self, block: &Block, slot: usize) -> Vec<f32> {
        let c = self.classes;
        match self.config.storage {
            LabelStorage::Full => block.full[slot * c..(slot + 1) * c]
                .iter()
                .map(|l| l.exp())
                .collect(),
            LabelStorage::TopK(k) => {
                let mut out = vec![0.0; c];
                fusion::topk_distribution(
                    &block.topk[slot * k..(slot + 1) * k],
                    block.residual[slot],
                    &mut out,
                );
                out
            }
        }
    }

    pub(crate) fn info_at(
        &self,
        key: &[i32; 3],
        local: usize,
        block: &Block,
        slot: usize,
    ) -> VoxelInfo {
        let g = block.geometry[slot];
        let dist = self.distribution_at(block, slot);
        let (mut label, mut confidence) = (0usize, f32::MIN);
        for (i, &p) in dist.iter().enumerate() {
            if p > confidence {
                confidence = p;
                label = i;
            }
        }
        let entropy = -dist
            .iter()
            .filter(|&&p| p > 0.0)
            .map(|&p| p * p.ln())
            .sum::<f32>();
        VoxelInfo {
            position: self.position_at(key, local, block, slot),
            color: g.color,
            count: g.count,
            label: label as u16,
            confidence,
            entropy,
        }
    }

    /// The voxel holding `point_in_world`, if observed.
    pub fn query(&self, point_in_world: &Point3<f32>) -> Option<VoxelInfo> {
        let (key, local, block, slot) = self.locate(point_in_world)?;
        Some(self.info_at(&key, local, block, slot))
    }

    /// Every observed voxel, in a deterministic order (by block key, then voxel).
    pub fn voxels(&self) -> Vec<VoxelInfo> {
        let mut keys: Vec<&[i32; 3]> = self.blocks.keys().collect();
        keys.sort();
        keys.par_iter()
            .flat_map_iter(|key| {
                let block = &self.blocks[*key];
                (0..BLOCK_VOXELS).filter_map(move |local| {
                    block
                        .slot(local)
                        .map(|slot| self.info_at(key, local, block, slot))
                })
            })
            .collect()
    }
}
