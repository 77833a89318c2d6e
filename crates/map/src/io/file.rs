//! The native map file (the format is described in [`super`]): encoding and decoding of every
//! version, and the atomic save.

use std::path::Path;

use pvmap_core::se3::{pose_from_tum, tum_from_pose};

use super::codec::{
    deflate, inflate, read_blocks, read_grid_points, write_blocks, write_grid_points, Reader,
    STREAMS,
};
use super::FORMAT_VERSION;
use crate::error::{MapError, Result};
use crate::map::{Kept, LabelStorage, MapConfig, ObservationId, SemanticVoxelMap};
use crate::observation::{grid_point, Observation};

const MAGIC: &[u8; 8] = b"PVMAPVOX";

impl SemanticVoxelMap {
    /// The native encoding of the map (see the module documentation), version 5.
    pub fn to_bytes(&self) -> Vec<u8> {
        self.encode(FORMAT_VERSION)
    }

    /// The encoding of `version` 2 (uncompressed, rows), 3 (deflated) or 4 (streams).
    pub(crate) fn encode(&self, version: u32) -> Vec<u8> {
        let mut w = Vec::with_capacity(64 + self.voxel_memory_bytes() + self.observation_bytes());
        w.extend_from_slice(MAGIC);
        w.extend_from_slice(&version.to_le_bytes());
        let c = &self.config;
        for f in [
            c.voxel_size_m,
            c.min_depth_m,
            c.max_depth_m,
            c.likelihood_floor,
        ] {
            w.extend_from_slice(&f.to_le_bytes());
        }
        w.extend_from_slice(&(c.pixel_stride as u32).to_le_bytes());
        w.extend_from_slice(&(self.classes as u32).to_le_bytes());
        let (kind, k) = match c.storage {
            LabelStorage::Full => (0u8, 0u32),
            LabelStorage::TopK(k) => (1, k as u32),
        };
        w.push(kind);
        w.extend_from_slice(&k.to_le_bytes());
        let compressed = version >= 3;
        let header = w.len();
        // Version 4: the keyframes' points, colours, pixel counts and probabilities each in a
        // stream of their own (deflate's window then sees like beside like).
        let mut streams: [Vec<u8>; 4] = Default::default();
        write_blocks(&mut w, &self.blocks);
        w.extend_from_slice(&(self.observations.len() as u64).to_le_bytes());
        for (id, kept) in &self.observations {
            let (pose, obs) = (&kept.world_from_camera, &kept.observation);
            w.extend_from_slice(&id.0.to_le_bytes());
            for v in tum_from_pose(pose) {
                w.extend_from_slice(&v.to_le_bytes());
            }
            w.extend_from_slice(&(obs.len() as u64).to_le_bytes());
            if version >= 4 {
                write_grid_points(&mut streams[0], &obs.points_in_camera);
                streams[1].extend(obs.colors.iter().flatten());
                streams[2].extend(obs.pixels.iter().flat_map(|p| p.to_le_bytes()));
                streams[3].extend_from_slice(&obs.probabilities);
                continue;
            }
            let points: Vec<u8> = obs
                .points_in_camera
                .iter()
                .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
                .collect();
            let colors: Vec<u8> = obs.colors.iter().flatten().copied().collect();
            let pixels: Vec<u8> = obs.pixels.iter().flat_map(|p| p.to_le_bytes()).collect();
            w.extend_from_slice(&points);
            w.extend_from_slice(&colors);
            w.extend_from_slice(&pixels);
            w.extend_from_slice(&obs.probabilities);
        }
        w.extend_from_slice(&(c.max_kept_keyframes.map_or(0, |n| n.get()) as u32).to_le_bytes());
        w.extend_from_slice(&(self.frozen_ids.len() as u64).to_le_bytes());
        for id in &self.frozen_ids {
            w.extend_from_slice(&id.0.to_le_bytes());
        }
        if self.frozen_ids.is_empty() {
            w.extend_from_slice(&0u64.to_le_bytes());
        } else {
            write_blocks(&mut w, &self.frozen);
        }
        if version >= 5 {
            w.extend_from_slice(&c.truncation_voxels.to_le_bytes());
            match &self.frozen_tsdf {
                Some(tsdf) => tsdf.write_blocks(&mut w),
                None => w.extend_from_slice(&0u64.to_le_bytes()),
            }
        }
        if version >= 4 {
            let payload = w.split_off(header);
            let packed: Vec<(usize, Vec<u8>)> = std::iter::once(payload)
                .chain(streams)
                .map(|s| (s.len(), deflate(&s)))
                .collect();
            for (raw, z) in &packed {
                w.extend_from_slice(&(*raw as u64).to_le_bytes());
                w.extend_from_slice(&(z.len() as u64).to_le_bytes());
            }
            for (_, z) in &packed {
                w.extend_from_slice(z);
            }
        } else if compressed {
            let payload = w.split_off(header);
            w.extend_from_slice(&(payload.len() as u64).to_le_bytes());
            w.extend_from_slice(&deflate(&payload));
        }
        let crc = crc32fast::hash(&w);
        w.extend_from_slice(&crc.to_le_bytes());
        w
    }

    /// Saves the map atomically.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        pvmap_core::io::write_atomic(path.as_ref(), &self.to_bytes())?;
        Ok(())
    }

    /// Loads a map saved by [`SemanticVoxelMap::save`].
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| pvmap_core::Error::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Decodes the native encoding; `path` names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        let err = |message: String| MapError::File {
            path: path.to_path_buf(),
            message,
        };
        if bytes.len() < MAGIC.len() + 8 || &bytes[..8] != MAGIC {
            return Err(err("not a pvmap map file (bad magic)".into()));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 4);
        let stored = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
        let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        if !(1..=FORMAT_VERSION).contains(&version) {
            return Err(err(format!(
                "format version {version}; this pvmap reads versions 1 to {FORMAT_VERSION}"
            )));
        }
        if crc32fast::hash(body) != stored {
            return Err(err(
                "checksum mismatch: the file is corrupt or truncated".into()
            ));
        }
        let mut r = Reader {
            bytes: body,
            pos: 12,
            path,
        };
        let inflated;
        let voxel_size_m = r.f32()?;
        let min_depth_m = r.f32()?;
        let max_depth_m = r.f32()?;
        let likelihood_floor = r.f32()?;
        let pixel_stride = r.u32()? as usize;
        let classes = r.u32()? as usize;
        let storage = match (r.u8()?, r.u32()? as usize) {
            (0, _) => LabelStorage::Full,
            (1, k) => LabelStorage::TopK(k),
            (other, _) => return Err(err(format!("unknown label storage {other}"))),
        };
        let config = MapConfig {
            voxel_size_m,
            storage,
            min_depth_m,
            max_depth_m,
            likelihood_floor,
            pixel_stride,
            ..MapConfig::default()
        };
        let mut map = SemanticVoxelMap::new(config, classes).map_err(|e| err(e.to_string()))?;
        let storage = map.config.storage;
        // Version 4's streams: the structure, then points, colours, pixels, probabilities.
        let mut streams: Vec<Vec<u8>> = Vec::new();
        if version >= 4 {
            let mut sizes = Vec::with_capacity(STREAMS);
            for _ in 0..STREAMS {
                sizes.push((r.u64()?, r.u64()?));
            }
            for (raw, packed) in sizes {
                let packed = usize::try_from(packed)
                    .ok()
                    .filter(|&n| n <= body.len() - r.pos)
                    .ok_or_else(|| err(format!("a stream claims {packed} compressed bytes")))?;
                let bytes = &body[r.pos..r.pos + packed];
                r.pos += packed;
                streams.push(inflate(bytes, raw).map_err(err)?);
            }
            if r.pos != body.len() {
                return Err(err(format!(
                    "{} unexpected bytes after the streams",
                    body.len() - r.pos
                )));
            }
            inflated = streams.remove(0);
            r = Reader {
                bytes: &inflated,
                pos: 0,
                path,
            };
        } else if version == 3 {
            let payload = r.u64()?;
            let packed = &body[r.pos..];
            // Deflate expands at most ~1032×; a larger claim is a forged or corrupt header.
            if payload > (packed.len() as u64).saturating_mul(1100) {
                return Err(err(format!(
                    "the payload claims {payload} bytes from {} compressed ones",
                    packed.len()
                )));
            }
            let mut out = Vec::with_capacity(payload as usize);
            let mut z = flate2::read::DeflateDecoder::new(packed);
            std::io::Read::read_to_end(&mut z, &mut out)
                .map_err(|e| err(format!("the compressed payload is corrupt: {e}")))?;
            if out.len() as u64 != payload {
                return Err(err(format!(
                    "the payload holds {} bytes, not the {payload} its header says",
                    out.len()
                )));
            }
            inflated = out;
            r = Reader {
                bytes: &inflated,
                pos: 0,
                path,
            };
        }
        let mut arrays: Vec<Reader<'_>> = streams
            .iter()
            .map(|s| Reader {
                bytes: s,
                pos: 0,
                path,
            })
            .collect();
        let body_len = r.bytes.len();
        map.blocks = read_blocks(&mut r, storage, classes)?;
        let keyframes = r.count(8 + 56 + 8)?;
        for _ in 0..keyframes {
            let id = ObservationId(r.u64()?);
            let mut v = [0.0f64; 7];
            for x in &mut v {
                *x = r.f64()?;
            }
            let pose = pose_from_tum(v).map_err(|m| err(format!("keyframe {id}: {m}")))?;
            let mut obs = Observation {
                classes,
                ..Observation::default()
            };
            if let [points, colors, pixels, probabilities] = arrays.as_mut_slice() {
                let cells = r.u64()?;
                let cells = usize::try_from(cells)
                    .ok()
                    .filter(|&n| n <= pixels.bytes.len() / 4)
                    .ok_or_else(|| err(format!("keyframe {id}: {cells} cells")))?;
                obs.points_in_camera = read_grid_points(points, cells)?;
                for _ in 0..cells {
                    obs.colors.push([colors.u8()?, colors.u8()?, colors.u8()?]);
                }
                for _ in 0..cells {
                    obs.pixels.push(pixels.u32()?);
                }
                probabilities.need(cells * classes)?;
                for _ in 0..cells * classes {
                    obs.probabilities.push(probabilities.u8()?);
                }
            } else {
                let cells = r.count(12 + 3 + 4 + classes)?;
                for _ in 0..cells {
                    obs.points_in_camera.push([r.f32()?, r.f32()?, r.f32()?]);
                }
                for _ in 0..cells {
                    obs.colors.push([r.u8()?, r.u8()?, r.u8()?]);
                }
                for _ in 0..cells {
                    obs.pixels.push(r.u32()?);
                }
                for _ in 0..cells * classes {
                    obs.probabilities.push(r.u8()?);
                }
                // Maps of versions 1–3 kept points unrounded: onto the grid the map fuses.
                for p in &mut obs.points_in_camera {
                    *p = p.map(grid_point);
                }
            }
            let kept = Kept {
                world_from_camera: pose,
                anchor: None,
                observation: obs,
            };
            if map.observations.insert(id, kept).is_some() {
                return Err(err(format!("keyframe {id} appears twice")));
            }
        }
        if version >= 2 {
            map.config.max_kept_keyframes = std::num::NonZeroUsize::new(r.u32()? as usize);
            let frozen = r.count(8)?;
            for _ in 0..frozen {
                let id = ObservationId(r.u64()?);
                if map.observations.contains_key(&id) || !map.frozen_ids.insert(id) {
                    return Err(err(format!("frozen keyframe {id} appears twice")));
                }
            }
            map.frozen = read_blocks(&mut r, storage, classes)?;
        }
        if version >= 5 {
            map.config.truncation_voxels = r.f32()?;
            // The same check as a new map's.
            let tsdf_config = map.tsdf_config();
            tsdf_config.validate().map_err(|e| err(e.to_string()))?;
            let blocks = r.count(12 + 8 * crate::map::BLOCK_VOXELS)?;
            if blocks > 0 {
                let mut tsdf = crate::tsdf::TsdfVolume::unchecked(tsdf_config);
                let mut values = vec![0.0f32; 2 * crate::map::BLOCK_VOXELS];
                for _ in 0..blocks {
                    let key = [r.i32()?, r.i32()?, r.i32()?];
                    for v in &mut values {
                        *v = r.f32()?;
                    }
                    let (sdf, weight) = values.split_at(crate::map::BLOCK_VOXELS);
                    if !tsdf.insert_block(key, sdf, weight) {
                        return Err(err(format!(
                            "signed distance block {key:?} appears twice or holds a value that \
                             is not finite or a negative weight"
                        )));
                    }
                }
                map.frozen_tsdf = Some(tsdf);
            }
        }
        if r.pos != body_len {
            return Err(err(format!(
                "{} unexpected bytes after the keyframes",
                body_len - r.pos
            )));
        }
        if let Some(a) = arrays.iter().find(|a| a.pos != a.bytes.len()) {
            return Err(err(format!(
                "{} unexpected bytes after the keyframes' arrays",
                a.bytes.len() - a.pos
            )));
        }
        Ok(map)
    }
}
