//! The pieces of the native map file: deflate streams, points on the observation grid, voxel
//! blocks, and a reader that checks every count against the bytes left.

use std::path::Path;

use crate::error::{MapError, Result};
use crate::fusion::TopKEntry;
use crate::map::{Block, LabelStorage, VoxelGeometry};
use crate::observation::POINT_STEPS_PER_M;

/// The deflate level of version-3 payloads. On the built-in living room's map (185.6 MB as
/// version 2, 485 k voxels, 38 classes) levels 1 / 3 / 6 give 48.5 / 39.4 / 37.2 MB, and the
/// whole of `pvmap map`'s writing took 2.4 / 3.1 / 3.3 s (Intel Xeon 6/167): 3 is most of the
/// gain for little time.
const DEFLATE_LEVEL: u32 = 3;

/// Streams of a version-4 payload.
pub(super) const STREAMS: usize = 5;

/// `bytes` deflated.
pub(super) fn deflate(bytes: &[u8]) -> Vec<u8> {
    let mut z = flate2::write::DeflateEncoder::new(
        Vec::with_capacity(bytes.len() / 4),
        flate2::Compression::new(DEFLATE_LEVEL),
    );
    // Writing into a Vec cannot fail.
    let _ = std::io::Write::write_all(&mut z, bytes);
    z.finish().unwrap_or_default()
}

/// `packed` inflated, which must give `raw` bytes.
pub(super) fn inflate(packed: &[u8], raw: u64) -> std::result::Result<Vec<u8>, String> {
    // Deflate expands at most ~1032×; a larger claim is a forged or corrupt header.
    if raw > (packed.len() as u64).saturating_mul(1100) {
        return Err(format!(
            "a stream claims {raw} bytes from {} compressed ones",
            packed.len()
        ));
    }
    let mut out = Vec::with_capacity(raw as usize);
    std::io::Read::read_to_end(&mut flate2::read::DeflateDecoder::new(packed), &mut out)
        .map_err(|e| format!("a compressed stream is corrupt: {e}"))?;
    if out.len() as u64 != raw {
        return Err(format!(
            "a stream holds {} bytes, not the {raw} its header says",
            out.len()
        ));
    }
    Ok(out)
}

/// Points on the grid of [`POINT_STEPS_PER_M`] as integers: per axis, the first value and then
/// the difference to the one before (cells are in image order, so neighbours are close),
/// zigzag-coded into a u32, each axis's bytes split into four planes (least significant first).
pub(super) fn write_grid_points(w: &mut Vec<u8>, points: &[[f32; 3]]) {
    for axis in 0..3 {
        let mut previous = 0i32;
        let deltas: Vec<[u8; 4]> = points
            .iter()
            .map(|p| {
                // On the grid by construction (`grid_point`): the product is an integer.
                let q = (p[axis] * POINT_STEPS_PER_M) as i32;
                let d = q.wrapping_sub(previous);
                previous = q;
                // Zigzag: small differences of either sign have zero high bytes.
                (((d << 1) ^ (d >> 31)) as u32).to_le_bytes()
            })
            .collect();
        for plane in 0..4 {
            w.extend(deltas.iter().map(|d| d[plane]));
        }
    }
}

/// Reads `cells` points written by [`write_grid_points`].
pub(super) fn read_grid_points(r: &mut Reader<'_>, cells: usize) -> Result<Vec<[f32; 3]>> {
    r.need(cells * 12)?;
    let mut points = vec![[0.0f32; 3]; cells];
    for axis in 0..3 {
        let planes = &r.bytes[r.pos..r.pos + 4 * cells];
        let mut q = 0i32;
        for (i, p) in points.iter_mut().enumerate() {
            let z = u32::from_le_bytes([
                planes[i],
                planes[cells + i],
                planes[2 * cells + i],
                planes[3 * cells + i],
            ]);
            let d = (z >> 1) as i32 ^ -((z & 1) as i32);
            q = q.wrapping_add(d);
            p[axis] = q as f32 / POINT_STEPS_PER_M;
        }
        r.pos += 4 * cells;
    }
    Ok(points)
}

/// Blocks in the native encoding, sorted by key (deterministic files).
pub(super) fn write_blocks(w: &mut Vec<u8>, blocks: &rustc_hash::FxHashMap<[i32; 3], Block>) {
    let mut keys: Vec<&[i32; 3]> = blocks.keys().collect();
    keys.sort();
    w.extend_from_slice(&(keys.len() as u64).to_le_bytes());
    for key in keys {
        let b = &blocks[key];
        for v in key {
            w.extend_from_slice(&v.to_le_bytes());
        }
        for m in &b.mask {
            w.extend_from_slice(&m.to_le_bytes());
        }
        for g in &b.geometry {
            for o in g.offset {
                w.extend_from_slice(&o.to_le_bytes());
            }
            w.extend_from_slice(&g.color);
            w.extend_from_slice(&g.count.to_le_bytes());
        }
        for f in &b.full {
            w.extend_from_slice(&f.to_le_bytes());
        }
        for e in &b.topk {
            w.extend_from_slice(&e.label.to_le_bytes());
            w.extend_from_slice(&e.log_prob.to_le_bytes());
        }
        for r in &b.residual {
            w.extend_from_slice(&r.to_le_bytes());
        }
    }
}

/// Reads blocks written by [`write_blocks`].
pub(super) fn read_blocks(
    r: &mut Reader<'_>,
    storage: LabelStorage,
    classes: usize,
) -> Result<rustc_hash::FxHashMap<[i32; 3], Block>> {
    let label_bytes = match storage {
        LabelStorage::Full => 4 * classes,
        LabelStorage::TopK(k) => 4 * k + 2,
    };
    let mut blocks = rustc_hash::FxHashMap::default();
    let count = r.count(12 + 64)?;
    for _ in 0..count {
        let key = [r.i32()?, r.i32()?, r.i32()?];
        let mut mask = [0u64; 8];
        for m in &mut mask {
            *m = r.u64()?;
        }
        let n = mask.iter().map(|m| m.count_ones() as usize).sum::<usize>();
        r.need(n * (10 + label_bytes))?;
        let mut block = Block {
            mask,
            ..Block::default()
        };
        for _ in 0..n {
            let offset = [r.u16()?, r.u16()?, r.u16()?];
            let color = [r.u8()?, r.u8()?, r.u8()?];
            block.geometry.push(VoxelGeometry {
                offset,
                color,
                count: r.u16()?,
            });
        }
        match storage {
            LabelStorage::Full => {
                for _ in 0..n * classes {
                    block.full.push(r.f32()?);
                }
            }
            LabelStorage::TopK(k) => {
                for _ in 0..n * k {
                    block.topk.push(TopKEntry {
                        label: r.u16()?,
                        log_prob: r.i16()?,
                    });
                }
                for _ in 0..n {
                    block.residual.push(r.i16()?);
                }
            }
        }
        if blocks.insert(key, block).is_some() {
            return Err(MapError::File {
                path: r.path.to_path_buf(),
                message: format!("block {key:?} appears twice"),
            });
        }
    }
    Ok(blocks)
}

pub(super) struct Reader<'a> {
    pub(super) bytes: &'a [u8],
    pub(super) pos: usize,
    pub(super) path: &'a Path,
}

impl Reader<'_> {
    pub(super) fn need(&self, n: usize) -> Result<()> {
        if self.bytes.len().saturating_sub(self.pos) < n {
            return Err(MapError::File {
                path: self.path.to_path_buf(),
                message: format!("truncated: {n} more bytes needed at offset {}", self.pos),
            });
        }
        Ok(())
    }

    /// A count of items of at least `item_bytes` each, checked against the remaining bytes.
    pub(super) fn count(&mut self, item_bytes: usize) -> Result<usize> {
        let n = self.u64()?;
        let remaining = self.bytes.len() - self.pos;
        if n as u128 * item_bytes as u128 > remaining as u128 {
            return Err(MapError::File {
                path: self.path.to_path_buf(),
                message: format!(
                    "claims {n} items of ≥ {item_bytes} bytes but only {remaining} bytes remain"
                ),
            });
        }
        Ok(n as usize)
    }

    pub(super) fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.need(N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(&self.bytes[self.pos..self.pos + N]);
        self.pos += N;
        Ok(out)
    }

    pub(super) fn u8(&mut self) -> Result<u8> {
        Ok(self.take::<1>()?[0])
    }
    pub(super) fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.take()?))
    }
    pub(super) fn i16(&mut self) -> Result<i16> {
        Ok(i16::from_le_bytes(self.take()?))
    }
    pub(super) fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    pub(super) fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take()?))
    }
    pub(super) fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    pub(super) fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(self.take()?))
    }
    pub(super) fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take()?))
    }
}
