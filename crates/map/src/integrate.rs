//! Fusing an observation into the block table: the per-frame core of
//! [`SemanticVoxelMap::integrate`](crate::SemanticVoxelMap::integrate) and of every rebuild.
//!
//! 1. Each cell is placed in the world: its block, its voxel within the block, and its
//!    offset within the voxel.
//! 2. Cells are grouped by block, in order of each block's first cell (a counting sort, so a
//!    group keeps its cells in observation order), and each group is sorted by (voxel, cell).
//! 3. Groups run in parallel, each on its own block, which it takes out of the table: the
//!    block grows once to hold every voxel the frame adds (one merge of old and new slots,
//!    at exact capacity), then each cell is fused into its voxel.
//!
//! A voxel's cells are fused in observation order whatever the grouping, and distinct voxels
//! do not interact, so the map does not depend on the number of threads.

use rustc_hash::FxHashMap as HashMap;

use nalgebra::Point3;
use pvmap_core::Se3;
use rayon::prelude::*;

use crate::fusion::{self, TopKEntry};
use crate::map::{Block, IntegrationStats, LabelStorage, MapConfig, VoxelGeometry, BLOCK_EDGE};
use crate::observation::{floor_i32, Observation};
use crate::rounding;

// Placing cells splits voxel coordinates into blocks by shifts of 3 bits.
const _: () = assert!(BLOCK_EDGE == 8);

/// Buffers of [`fuse_into`] kept between frames (a map keeps one), so that a frame reuses
/// memory already mapped.
#[derive(Debug, Default)]
pub(crate) struct FuseScratch {
    placed: Vec<([i32; 3], Placed)>,
    group_of: HashMap<[i32; 3], u32>,
    keys: Vec<[i32; 3]>,
    counts: Vec<u32>,
    groups: Vec<u32>,
    starts: Vec<usize>,
    sorted: Vec<Placed>,
}

impl FuseScratch {
    /// Heap bytes held (the group table at its capacity, ~ 13 bytes an entry).
    pub(crate) fn bytes(&self) -> usize {
        self.placed.capacity() * std::mem::size_of::<([i32; 3], Placed)>()
            + self.group_of.capacity() * 17
            + self.keys.capacity() * 12
            + (self.counts.capacity() + self.groups.capacity()) * 4
            + self.starts.capacity() * 8
            + self.sorted.capacity() * std::mem::size_of::<Placed>()
    }
}

/// A cell placed in the world.
#[derive(Debug, Clone, Copy, Default)]
struct Placed {
    /// Voxel within the block (`0..512`) in the high half, cell index in the low half: the
    /// order in which a block's cells are fused.
    order: u64,
    /// Offset within the voxel, in 1/65535 of its edge.
    offset: [u16; 3],
}

impl Placed {
    fn local(&self) -> usize {
        (self.order >> 32) as usize
    }

    fn cell(&self) -> usize {
        (self.order & 0xFFFF_FFFF) as usize
    }
}

/// Fuses an observation at a pose into a block table.
pub(crate) fn fuse_into(
    scratch: &mut FuseScratch,
    blocks: &mut HashMap<[i32; 3], Block>,
    config: &MapConfig,
    classes: usize,
    obs: &Observation,
    world_from_camera: &Se3,
) -> IntegrationStats {
    let inv_voxel = 1.0 / config.voxel_size_m;
    let pose = world_from_camera.cast::<f32>();
    let FuseScratch {
        placed,
        group_of,
        keys,
        counts,
        groups,
        starts,
        sorted,
    } = scratch;
    // 1. Place every cell.
    placed.clear();
    placed.par_extend(obs.points_in_camera.par_iter().enumerate().map(|(i, p)| {
        let w = pose * Point3::new(p[0], p[1], p[2]);
        let scaled = [w.x * inv_voxel, w.y * inv_voxel, w.z * inv_voxel];
        // ⌊·⌋ without a libm call (exact for the ±2³¹ voxels an i32 holds).
        let voxel = scaled.map(floor_i32);
        // The offset within the voxel, truncated as `as u16` truncates, in float arithmetic
        // (a saturating conversion costs several instructions a coordinate).
        let offset = std::array::from_fn(|k| {
            let scaled_offset = ((scaled[k] - voxel[k] as f32) * 65535.0).clamp(0.0, 65535.0);
            rounding::small_integer(rounding::floor_small(scaled_offset)) as u16
        });
        // Blocks of 8³: the arithmetic shift floors, the low bits are the voxel within.
        let block = voxel.map(|v| v >> 3);
        let within = voxel.map(|v| (v & 7) as u64);
        let local = within[0] + 8 * (within[1] + 8 * within[2]);
        (
            block,
            Placed {
                order: local << 32 | i as u64,
                offset,
            },
        )
    }));
    // 2. Group by block: consecutive cells mostly share one, so the table is asked once a
    // run.
    group_of.clear();
    keys.clear();
    counts.clear();
    groups.clear();
    let mut last: Option<([i32; 3], u32)> = None;
    for (block, _) in placed.iter() {
        let g = match last {
            Some((key, g)) if key == *block => g,
            _ => {
                let g = *group_of.entry(*block).or_insert_with(|| {
                    keys.push(*block);
                    counts.push(0);
                    (keys.len() - 1) as u32
                });
                last = Some((*block, g));
                g
            }
        };
        counts[g as usize] += 1;
        groups.push(g);
    }
    starts.clear();
    let mut next = 0;
    for &c in counts.iter() {
        starts.push(next);
        next += c as usize;
    }
    starts.push(next);
    let mut fill = starts.clone();
    sorted.clear();
    sorted.resize(placed.len(), Placed::default());
    for ((_, p), &g) in placed.iter().zip(groups.iter()) {
        sorted[fill[g as usize]] = *p;
        fill[g as usize] += 1;
    }
    // 3. Each group on its own block.
    let mut work: Vec<(Block, &mut [Placed])> = Vec::with_capacity(keys.len());
    let mut rest: &mut [Placed] = sorted;
    for (g, key) in keys.iter().enumerate() {
        let (group, tail) = rest.split_at_mut(starts[g + 1] - starts[g]);
        rest = tail;
        work.push((blocks.remove(key).unwrap_or_default(), group));
    }
    let fusion = BlockFusion::new(obs, config, classes);
    let new_voxels: usize = work
        .par_iter_mut()
        .map(|(block, cells)| {
            cells.sort_unstable_by_key(|p| p.order);
            fusion.fuse(block, cells)
        })
        .sum();
    for (key, (block, _)) in keys.iter().zip(work) {
        blocks.insert(*key, block);
    }
    IntegrationStats {
        cells: obs.len(),
        pixels: obs.pixels.iter().map(|&p| p as usize).sum(),
        new_voxels,
    }
}

/// The slot of `local` in a block of occupancy `mask` whose words below each word hold
/// `below[word]` voxels.
#[inline(always)]
fn slot_of(mask: &[u64; 8], below: &[u32; 8], local: usize) -> usize {
    let (word, bit) = (local / 64, local % 64);
    let partial = (mask[word] & ((1u64 << bit) - 1)).count_ones();
    (below[word] + partial) as usize
}

/// Voxels in the words below each word of `mask`.
fn words_below(mask: &[u64; 8]) -> [u32; 8] {
    let mut below = [0u32; 8];
    for w in 1..8 {
        below[w] = below[w - 1] + mask[w - 1].count_ones();
    }
    below
}

/// Grows `block` to hold the voxels of `mask` (a superset of its own): old voxels keep their
/// state, new ones start unobserved (uniform labels).
///
/// In place: each vector grows at exact capacity, then slots move up to their new ranks from
/// the top down, stopping at the lowest new voxel (slots below it do not move).
fn grow_block(block: &mut Block, mask: [u64; 8], classes: usize, storage: LabelStorage) {
    let old_len = block.geometry.len();
    let new_len: usize = mask.iter().map(|m| m.count_ones() as usize).sum();
    let added = new_len - old_len;
    let mut uniform_topk = [TopKEntry::default(); fusion::MAX_TOPK];
    let mut uniform_residual = 0;
    block.geometry.reserve_exact(added);
    block.geometry.resize(new_len, VoxelGeometry::default());
    match storage {
        LabelStorage::Full => {
            block.full.reserve_exact(added * classes);
            block.full.resize(new_len * classes, 0.0);
        }
        LabelStorage::TopK(k) => {
            block.topk.reserve_exact(added * k);
            block.topk.resize(new_len * k, TopKEntry::default());
            block.residual.reserve_exact(added);
            block.residual.resize(new_len, 0);
            uniform_residual = fusion::uniform_topk(k, classes, &mut uniform_topk[..k]);
        }
    }
    let uniform_full = -(classes as f32).ln();
    // Walk the new mask's voxels from the top: `old` counts the old voxels not yet moved.
    let mut old = old_len;
    let mut slot = new_len;
    'words: for word in (0..8).rev() {
        let mut rest = mask[word];
        while rest != 0 {
            if old == slot {
                // Every voxel below is old and already in place.
                break 'words;
            }
            let bit = 63 - rest.leading_zeros();
            rest &= !(1u64 << bit);
            slot -= 1;
            if block.mask[word] >> bit & 1 == 1 {
                old -= 1;
                block.geometry[slot] = block.geometry[old];
                match storage {
                    LabelStorage::Full => block
                        .full
                        .copy_within(old * classes..(old + 1) * classes, slot * classes),
                    LabelStorage::TopK(k) => {
                        block.topk.copy_within(old * k..(old + 1) * k, slot * k);
                        block.residual[slot] = block.residual[old];
                    }
                }
            } else {
                block.geometry[slot] = VoxelGeometry::default();
                match storage {
                    LabelStorage::Full => {
                        block.full[slot * classes..(slot + 1) * classes].fill(uniform_full)
                    }
                    LabelStorage::TopK(k) => {
                        block.topk[slot * k..(slot + 1) * k].copy_from_slice(&uniform_topk[..k]);
                        block.residual[slot] = uniform_residual;
                    }
                }
            }
        }
    }
    block.mask = mask;
}

/// What every block of one frame's fusion reads, worked out once a frame.
struct BlockFusion<'a> {
    obs: &'a Observation,
    classes: usize,
    storage: LabelStorage,
    /// The likelihood floor and the TopK update's per-map constants.
    topk: fusion::TopKConstants,
    /// Whether this CPU runs the AVX2 build ([`crate::simd`]).
    avx2: bool,
}

impl<'a> BlockFusion<'a> {
    fn new(obs: &'a Observation, config: &MapConfig, classes: usize) -> Self {
        let k = match config.storage {
            LabelStorage::TopK(k) => k,
            LabelStorage::Full => classes,
        };
        Self {
            obs,
            classes,
            storage: config.storage,
            topk: fusion::TopKConstants::new(k, classes, config.likelihood_floor),
            avx2: crate::simd::has_avx2(),
        }
    }

    /// Fuses a block's cells, sorted by (voxel, cell); returns the voxels created. On the
    /// widest vector instructions this CPU has (the same arithmetic on every path).
    fn fuse(&self, block: &mut Block, cells: &[Placed]) -> usize {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            #[allow(unsafe_code)]
            // SAFETY: `avx2` is set only where `has_avx2` found AVX2 at run time.
            return unsafe { self.fuse_avx2(block, cells) };
        }
        self.fuse_portable::<false>(block, cells)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn fuse_avx2(&self, block: &mut Block, cells: &[Placed]) -> usize {
        self.fuse_portable::<true>(block, cells)
    }

    /// The block's fusion; `AVX2` only from `fuse_avx2`.
    #[inline(always)]
    fn fuse_portable<const AVX2: bool>(&self, block: &mut Block, cells: &[Placed]) -> usize {
        let (obs, classes) = (self.obs, self.classes);
        let before = block.geometry.len();
        let mut mask = block.mask;
        for p in cells {
            let local = p.local();
            mask[local / 64] |= 1 << (local % 64);
        }
        if mask != block.mask {
            grow_block(block, mask, classes, self.storage);
        }
        let below = words_below(&block.mask);
        for p in cells {
            let (local, cell) = (p.local(), p.cell());
            let slot = slot_of(&block.mask, &below, local);
            let g = &mut block.geometry[slot];
            let (n, wgt) = (f32::from(g.count), 1.0f32);
            let blend = wgt / (n + wgt);
            for k in 0..3 {
                let o = f32::from(g.offset[k]);
                g.offset[k] = (o + (f32::from(p.offset[k]) - o) * blend + 0.5) as u16;
                let c = f32::from(g.color[k]);
                g.color[k] = (c + (f32::from(obs.colors[cell][k]) - c) * blend + 0.5)
                    .clamp(0.0, 255.0) as u8;
            }
            g.count = g.count.saturating_add(1);
            let counts = &obs.probabilities[cell * classes..(cell + 1) * classes];
            match self.storage {
                LabelStorage::Full => {
                    let posterior = &mut block.full[slot * classes..(slot + 1) * classes];
                    #[cfg(target_arch = "x86_64")]
                    if AVX2 {
                        #[allow(unsafe_code)]
                        // SAFETY: `AVX2` is true only in `fuse_avx2`, run where `has_avx2`
                        // holds.
                        unsafe {
                            fusion::update_full_counts_avx2(posterior, counts, self.topk.floor)
                        };
                        continue;
                    }
                    fusion::update_full_counts_portable(posterior, counts, self.topk.floor)
                }
                LabelStorage::TopK(k) => fusion::update_topk_counts_with(
                    &mut block.topk[slot * k..(slot + 1) * k],
                    &mut block.residual[slot],
                    counts,
                    self.topk,
                ),
            }
        }
        block.geometry.len() - before
    }
}

#[cfg(test)]
mod tests {
    use crate::{KeyframeId, LabelStorage, MapConfig, SemanticVoxelMap};
    use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame, Se3};
    use pvmap_semantics::ProbabilityImage;

    /// The buffers a map keeps between frames change no value: a map whose buffers were
    /// released, or that was cloned (empty buffers) between frames, equals one that kept them;
    /// `buffer_bytes` reports them and `release_buffers` frees them.
    #[test]
    fn kept_buffers_change_no_value() {
        let camera = CameraPreset::PrimeSense
            .camera()
            .scaled_to(160, 120)
            .unwrap();
        let frames: Vec<(RgbdFrame, ProbabilityImage, Se3)> = (0..3)
            .map(|k| {
                let depth: Vec<f32> = (0..160 * 120)
                    .map(|i| 1.0 + 0.004 * (i % 160) as f32 + 0.1 * k as f32)
                    .collect();
                let frame = RgbdFrame::new(
                    k as f64,
                    RgbImage::filled(160, 120, [10 * k as u8, 100, 200]),
                    DepthImage::from_vec(160, 120, depth).unwrap(),
                )
                .unwrap();
                let probs: Vec<f32> = (0..160 * 120 * 4)
                    .map(|i| if i % 4 == k % 4 { 0.7 } else { 0.1 })
                    .collect();
                let probabilities = ProbabilityImage::new(160, 120, 4, probs).unwrap();
                let pose = Se3::translation(0.03 * k as f64, 0.0, 0.0);
                (frame, probabilities, pose)
            })
            .collect();
        for storage in [LabelStorage::Full, LabelStorage::TopK(2)] {
            let config = MapConfig {
                storage,
                ..MapConfig::default()
            };
            let integrate = |map: &mut SemanticVoxelMap, k: usize| {
                let (frame, probabilities, pose) = &frames[k];
                map.integrate(KeyframeId(k as u64), pose, frame, &camera, probabilities)
                    .unwrap();
            };
            let mut kept = SemanticVoxelMap::new(config, 4).unwrap();
            for k in 0..3 {
                integrate(&mut kept, k);
            }
            assert!(kept.buffer_bytes() > 0);
            let mut released = SemanticVoxelMap::new(config, 4).unwrap();
            integrate(&mut released, 0);
            released.release_buffers();
            assert_eq!(released.buffer_bytes(), 0);
            integrate(&mut released, 1);
            let mut cloned = released.clone();
            assert_eq!(cloned.buffer_bytes(), 0);
            integrate(&mut cloned, 2);
            assert!(kept.voxel_count() > 1000);
            assert!(kept == cloned, "{storage:?}");
            assert_eq!(kept.voxels(), cloned.voxels(), "{storage:?}");
        }
    }
}
