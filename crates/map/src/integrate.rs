//! Fusing an observation into the block table: the per-frame core of
//! [`SemanticVoxelMap::integrate`](crate::SemanticVoxelMap::integrate) and of every rebuild.
//!
//! 1. Cells are placed in the world (their block, their voxel within the block, their offset
//!    within the voxel) and grouped by block, in parallel chunks of the observation: each
//!    chunk lists its blocks in order of first cell and its cells block by block.
//! 2. The chunks' block lists are joined in chunk order, so blocks are numbered in order of
//!    their first cell whatever the chunking; each block learns which chunks hold its cells.
//! 3. Blocks run in parallel, each on its own: it gathers its cells from the chunks, sorts
//!    them by (voxel, cell), grows once to hold every voxel the frame adds (one copy of the
//!    old slots, at exact capacity), then fuses each cell into its voxel.
//!
//! A voxel's cells are fused in observation order whatever the grouping, and distinct voxels
//! do not interact, so the map does not depend on the number of threads.

use rustc_hash::FxHashMap as HashMap;

use nalgebra::Point3;
use pvmap_core::cpu::{Avx2, Portable, Simd};
use pvmap_core::Se3;
use rayon::prelude::*;

use crate::fusion::{self, TopKEntry};
use crate::map::{split_key, Block, IntegrationStats, LabelStorage, MapConfig, VoxelGeometry};
use crate::observation::{floor_i32, Observation};

/// Cells of the observation a chunk of [`fuse_into`]'s first step places and groups.
const GROUP_CHUNK: usize = 8192;

/// One chunk's cells, placed and grouped by block.
#[derive(Debug, Default)]
struct ChunkGroups {
    /// Its blocks, in order of their first cell in the chunk.
    keys: Vec<[i32; 3]>,
    /// Its cells block by block: those of `keys[g]` are `cells[starts[g]..starts[g + 1]]`.
    cells: Vec<Placed>,
    starts: Vec<u32>,
    /// Per cell, its block's index in `keys` (before the cells are grouped).
    group: Vec<u32>,
    placed: Vec<Placed>,
    table: HashMap<[i32; 3], u32>,
}

/// Buffers of [`fuse_into`] kept between frames (a map keeps one), so that a frame reuses
/// memory already mapped.
#[derive(Debug, Default)]
pub(crate) struct FuseScratch {
    chunks: Vec<ChunkGroups>,
    group_of: HashMap<[i32; 3], u32>,
    keys: Vec<[i32; 3]>,
    /// Each block's pieces (chunk, the block's index in that chunk), block by block: those
    /// of block `g` are `pieces[piece_starts[g]..piece_starts[g + 1]]`.
    pieces: Vec<(u32, u32)>,
    piece_starts: Vec<u32>,
    /// (block, chunk, index in the chunk) in chunk order, before `pieces` sorts them.
    joined: Vec<(u32, u32, u32)>,
}

impl FuseScratch {
    /// Heap bytes held (group tables at their capacity, ~ 17 bytes an entry).
    pub(crate) fn bytes(&self) -> usize {
        let chunk = |c: &ChunkGroups| {
            c.keys.capacity() * 12
                + (c.cells.capacity() + c.placed.capacity()) * std::mem::size_of::<Placed>()
                + (c.starts.capacity() + c.group.capacity()) * 4
                + c.table.capacity() * 17
        };
        self.chunks.iter().map(chunk).sum::<usize>()
            + self.group_of.capacity() * 17
            + self.keys.capacity() * 12
            + self.pieces.capacity() * 8
            + self.piece_starts.capacity() * 4
            + self.joined.capacity() * 12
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
        chunks,
        group_of,
        keys,
        pieces,
        piece_starts,
        joined,
    } = scratch;
    // 1. Place and group each chunk.
    let chunk_count = obs.len().div_ceil(GROUP_CHUNK);
    chunks.resize_with(chunk_count.max(chunks.len()), ChunkGroups::default);
    chunks[..chunk_count]
        .par_iter_mut()
        .enumerate()
        .for_each(|(c, chunk)| {
            let first = c * GROUP_CHUNK;
            let points = &obs.points_in_camera[first..(first + GROUP_CHUNK).min(obs.len())];
            let ChunkGroups {
                keys,
                cells,
                starts,
                group,
                placed,
                table,
            } = chunk;
            keys.clear();
            starts.clear();
            group.clear();
            placed.clear();
            table.clear();
            // Consecutive cells mostly share a block, so the table is asked once a run.
            let mut last: Option<([i32; 3], u32)> = None;
            for (j, p) in points.iter().enumerate() {
                let w = pose * Point3::new(p[0], p[1], p[2]);
                let scaled = [w.x * inv_voxel, w.y * inv_voxel, w.z * inv_voxel];
                // ⌊·⌋ without a libm call (exact for the ±2³¹ voxels an i32 holds).
                let voxel = scaled.map(|x| i64::from(floor_i32(x)));
                let offset = std::array::from_fn(|k| {
                    ((scaled[k] - voxel[k] as f32) * 65535.0).clamp(0.0, 65535.0) as u16
                });
                let (block, local) = split_key(voxel);
                let g = match last {
                    Some((key, g)) if key == block => g,
                    _ => {
                        let g = *table.entry(block).or_insert_with(|| {
                            keys.push(block);
                            starts.push(0);
                            (keys.len() - 1) as u32
                        });
                        last = Some((block, g));
                        g
                    }
                };
                starts[g as usize] += 1;
                group.push(g);
                placed.push(Placed {
                    order: (local as u64) << 32 | (first + j) as u64,
                    offset,
                });
            }
            // Counts to starts, then the cells block by block.
            let mut next = 0;
            for start in starts.iter_mut() {
                let count = *start;
                *start = next;
                next += count;
            }
            starts.push(next);
            let mut fill = starts.clone();
            cells.clear();
            cells.resize(placed.len(), Placed::default());
            for (p, &g) in placed.iter().zip(group.iter()) {
                cells[fill[g as usize] as usize] = *p;
                fill[g as usize] += 1;
            }
        });
    let chunks = &chunks[..chunk_count];
    // 2. Join the chunks' blocks in chunk order.
    group_of.clear();
    keys.clear();
    joined.clear();
    for (c, chunk) in chunks.iter().enumerate() {
        for (local, key) in chunk.keys.iter().enumerate() {
            let g = *group_of.entry(*key).or_insert_with(|| {
                keys.push(*key);
                (keys.len() - 1) as u32
            });
            joined.push((g, c as u32, local as u32));
        }
    }
    piece_starts.clear();
    piece_starts.resize(keys.len() + 1, 0);
    for &(g, _, _) in joined.iter() {
        piece_starts[g as usize + 1] += 1;
    }
    for g in 0..keys.len() {
        piece_starts[g + 1] += piece_starts[g];
    }
    pieces.clear();
    pieces.resize(joined.len(), (0, 0));
    let mut fill = piece_starts.clone();
    for &(g, c, local) in joined.iter() {
        pieces[fill[g as usize] as usize] = (c, local);
        fill[g as usize] += 1;
    }
    // 3. Each block on its own.
    let mut work: Vec<(Block, &[(u32, u32)])> = keys
        .iter()
        .enumerate()
        .map(|(g, key)| {
            let range = piece_starts[g] as usize..piece_starts[g + 1] as usize;
            (blocks.remove(key).unwrap_or_default(), &pieces[range])
        })
        .collect();
    let fusion = BlockFusion::new(obs, config, classes);
    let new_voxels: usize = work
        .par_iter_mut()
        .map_init(Vec::new, |cells: &mut Vec<Placed>, (block, pieces)| {
            cells.clear();
            for &(c, local) in pieces.iter() {
                let chunk = &chunks[c as usize];
                let (from, to) = (
                    chunk.starts[local as usize],
                    chunk.starts[local as usize + 1],
                );
                cells.extend_from_slice(&chunk.cells[from as usize..to as usize]);
            }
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
/// Into fresh vectors at exact capacity: each run of old voxels is copied once, straight to
/// its new place (growing in place copied most of a block twice, in the reallocation and
/// in moving slots up).
fn grow_block(block: &mut Block, mask: [u64; 8], classes: usize, storage: LabelStorage) {
    let new_len: usize = mask.iter().map(|m| m.count_ones() as usize).sum();
    let mut uniform_topk = [TopKEntry::default(); fusion::MAX_TOPK];
    let uniform_residual = match storage {
        LabelStorage::TopK(k) => fusion::uniform_topk(k, classes, &mut uniform_topk[..k]),
        LabelStorage::Full => 0,
    };
    let uniform_full = -(classes as f32).ln();
    let mut grown = Block {
        mask,
        geometry: Vec::with_capacity(new_len),
        full: Vec::new(),
        topk: Vec::new(),
        residual: Vec::new(),
    };
    match storage {
        LabelStorage::Full => grown.full.reserve_exact(new_len * classes),
        LabelStorage::TopK(k) => {
            grown.topk.reserve_exact(new_len * k);
            grown.residual.reserve_exact(new_len);
        }
    }
    // Copies old voxels `run..old` of `block` to the end of `grown`.
    let copy = |grown: &mut Block, run: usize, old: usize| {
        grown.geometry.extend_from_slice(&block.geometry[run..old]);
        match storage {
            LabelStorage::Full => grown
                .full
                .extend_from_slice(&block.full[run * classes..old * classes]),
            LabelStorage::TopK(k) => {
                grown.topk.extend_from_slice(&block.topk[run * k..old * k]);
                grown.residual.extend_from_slice(&block.residual[run..old]);
            }
        }
    };
    // Old voxels `run..old` wait to be copied.
    let (mut run, mut old) = (0, 0);
    for (&new_bits, &old_bits) in mask.iter().zip(&block.mask) {
        let mut added = new_bits & !old_bits;
        let mut kept = old_bits;
        while added != 0 {
            let below = (1u64 << added.trailing_zeros()) - 1;
            added &= added - 1;
            // This word's old voxels below the new one come first.
            old += (kept & below).count_ones() as usize;
            kept &= !below;
            copy(&mut grown, run, old);
            run = old;
            grown.geometry.push(VoxelGeometry::default());
            match storage {
                LabelStorage::Full => grown
                    .full
                    .extend(std::iter::repeat_n(uniform_full, classes)),
                LabelStorage::TopK(k) => {
                    grown.topk.extend_from_slice(&uniform_topk[..k]);
                    grown.residual.push(uniform_residual);
                }
            }
        }
        old += kept.count_ones() as usize;
    }
    copy(&mut grown, run, old);
    *block = grown;
}

/// What every block of one frame's fusion reads, worked out once a frame.
struct BlockFusion<'a> {
    obs: &'a Observation,
    classes: usize,
    storage: LabelStorage,
    /// The likelihood floor and the TopK update's per-map constants.
    topk: fusion::TopKConstants,
    /// The AVX2 token where this CPU runs the AVX2 build ([`crate::simd`]).
    avx2: Option<Avx2>,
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
            avx2: crate::simd::avx2(),
        }
    }

    /// Fuses a block's cells, sorted by (voxel, cell); returns the voxels created. On the
    /// widest vector instructions this CPU has (the same arithmetic on every path).
    fn fuse(&self, block: &mut Block, cells: &[Placed]) -> usize {
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = self.avx2 {
            #[allow(unsafe_code)]
            // SAFETY: an `Avx2` token exists only where detection found AVX2.
            return unsafe { self.fuse_avx2(avx2, block, cells) };
        }
        self.fuse_with(Portable, block, cells)
    }

    /// [`BlockFusion::fuse_with`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn fuse_avx2(&self, avx2: Avx2, block: &mut Block, cells: &[Placed]) -> usize {
        self.fuse_with(avx2, block, cells)
    }

    /// The block's fusion on the kernels `simd` proves this CPU runs.
    #[inline(always)]
    fn fuse_with<S: Simd>(&self, simd: S, block: &mut Block, cells: &[Placed]) -> usize {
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
                LabelStorage::Full => fusion::update_full_counts_on(
                    simd,
                    &mut block.full[slot * classes..(slot + 1) * classes],
                    counts,
                    self.topk.floor,
                ),
                LabelStorage::TopK(k) => fusion::update_topk_counts_with(
                    simd,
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
    /// Growing a block keeps each old voxel's state at its voxel and starts each new voxel
    /// unobserved, for random masks (Full and TopK(3)), checked voxel by voxel against a
    /// map from voxel index to state.
    #[test]
    fn grow_keeps_old_voxels_and_starts_new_ones_uniform() {
        use super::{grow_block, slot_of, words_below};
        use crate::fusion::{self, TopKEntry};
        use crate::map::{Block, VoxelGeometry};
        use crate::LabelStorage;
        let classes = 5;
        let mut rng = pvmap_core::rng::Rng::new(0xB10C);
        let mut random_mask = |density: f64| {
            let mut mask = [0u64; 8];
            for local in 0..512 {
                if rng.uniform() < density {
                    mask[local / 64] |= 1 << (local % 64);
                }
            }
            mask
        };
        for round in 0..40 {
            for storage in [LabelStorage::Full, LabelStorage::TopK(3)] {
                let old_mask = random_mask(0.2 * (round % 5) as f64);
                let extra = random_mask(0.1);
                let new_mask: [u64; 8] = std::array::from_fn(|w| old_mask[w] | extra[w]);
                // An old block whose voxel `local` holds values derived from `local`.
                let mut block = Block {
                    mask: old_mask,
                    ..Block::default()
                };
                let state = |local: usize| VoxelGeometry {
                    offset: [local as u16, 1, 2],
                    color: [3, 4, (local % 251) as u8],
                    count: local as u16 + 1,
                };
                for local in (0..512).filter(|l| old_mask[l / 64] >> (l % 64) & 1 == 1) {
                    block.geometry.push(state(local));
                    match storage {
                        LabelStorage::Full => block
                            .full
                            .extend((0..classes).map(|c| -(local as f32) - c as f32)),
                        LabelStorage::TopK(k) => {
                            block.topk.extend((0..k).map(|c| TopKEntry {
                                label: c as u16,
                                log_prob: -(local as i16),
                            }));
                            block.residual.push(local as i16);
                        }
                    }
                }
                grow_block(&mut block, new_mask, classes, storage);
                assert_eq!(block.mask, new_mask);
                let below = words_below(&block.mask);
                let mut uniform = [TopKEntry::default(); 3];
                let uniform_residual = fusion::uniform_topk(3, classes, &mut uniform);
                for local in (0..512).filter(|l| new_mask[l / 64] >> (l % 64) & 1 == 1) {
                    let slot = slot_of(&block.mask, &below, local);
                    let was_old = old_mask[local / 64] >> (local % 64) & 1 == 1;
                    let geometry = if was_old {
                        state(local)
                    } else {
                        VoxelGeometry::default()
                    };
                    assert_eq!(
                        block.geometry[slot], geometry,
                        "round {round} voxel {local}"
                    );
                    match storage {
                        LabelStorage::Full => {
                            let labels = &block.full[slot * classes..(slot + 1) * classes];
                            for (c, &v) in labels.iter().enumerate() {
                                let expected = if was_old {
                                    -(local as f32) - c as f32
                                } else {
                                    -(classes as f32).ln()
                                };
                                assert_eq!(v, expected, "round {round} voxel {local}");
                            }
                        }
                        LabelStorage::TopK(k) => {
                            let entries = &block.topk[slot * k..(slot + 1) * k];
                            if was_old {
                                assert!(entries.iter().all(|e| e.log_prob == -(local as i16)));
                                assert_eq!(block.residual[slot], local as i16);
                            } else {
                                assert_eq!(entries, &uniform[..]);
                                assert_eq!(block.residual[slot], uniform_residual);
                            }
                        }
                    }
                }
                let voxels: usize = new_mask.iter().map(|m| m.count_ones() as usize).sum();
                assert_eq!(block.geometry.len(), voxels);
            }
        }
    }

    use crate::{LabelStorage, MapConfig, ObservationId, SemanticVoxelMap};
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
                map.integrate(ObservationId(k as u64), pose, frame, &camera, probabilities)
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
