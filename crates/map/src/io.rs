//! Export to PLY and the native map file.
//!
//! Native file, version 5, little-endian. Versions 4, 3, 2 and 1 (1 without the frozen
//! section) are read too; version 5 is version 4 with the signed distance field of the frozen
//! keyframes at the end of stream 0, version 4 splits version 3's payload into five deflate
//! streams, and version 3 is version 2 with everything after the header deflated (all below).
//! Values are unchanged, so a loaded map equals the saved one exactly. (Storing each keyframe's arrays
//! column by column was tried: with deflate it made the built-in living room's file 4–45 %
//! larger, not smaller.)
//!
//! ```text
//! version 5: version 4 with "u32 5", and stream 0 ending in f32 truncation_voxels, then the
//!   frozen keyframes' signed distance field (none until a keyframe freezes): u64 blocks, then
//!   per block 3 × i32 key, 512 × f32 distance, 512 × f32 weight (see `crate::tsdf`).
//!
//! version 4: "PVMAPVOX" u32 4, the header below (up to u32 k), then for each of 5 streams
//!   u64 raw bytes and u64 deflated bytes, then the 5 deflated streams, u32 CRC-32 of everything
//!   before it. Stream 0 is version 2's payload from "u64 blocks" to the frozen base without the
//!   keyframes' arrays (each keyframe keeps u64 id, pose, u64 cells); streams 1–4 hold those
//!   arrays, keyframe after keyframe: 1 the points as integers on the grid of 1/8192 m (per
//!   keyframe and axis, the first value and then differences, zigzag u32, as four byte planes), 2 the
//!   colours (3 × u8), 3 the pixel counts (u32), 4 the probabilities (C × u8).
//!
//! version 3: "PVMAPVOX" u32 3, the header below (up to u32 k), u64 payload bytes,
//!   deflate(payload), u32 CRC-32 of everything before it; the payload is version 2's from
//!   "u64 blocks" to the frozen base.
//!
//! version 2:
//! "PVMAPVOX" u32 version
//! f32 voxel_size_m, f32 min_depth_m, f32 max_depth_m, f32 likelihood_floor, u32 pixel_stride
//! u32 classes, u8 storage (0 Full, 1 TopK), u32 k
//! u64 blocks, then per block: 3 × i32 key, 8 × u64 mask, then for its n = popcount(mask)
//!   voxels: n × (3 × u16 offset, 3 × u8 colour, u16 count), then the labels
//!   (Full: n × C f32; TopK: n × k × (u16 class, i16 log-probability), n × i16 residual)
//! u64 keyframes, then per keyframe: u64 id, 7 × f64 pose (tx ty tz qx qy qz qw), u64 cells,
//!   cells × 3 f32 point, cells × 3 u8 colour, cells × u32 pixels, cells × C u8 probabilities
//!   (quantised to 1/255)
//! u32 max_kept_keyframes, u64 frozen keyframes, then their u64 ids, then the frozen base:
//!   u64 blocks in the block encoding above
//! u32 CRC-32 of everything before it
//! ```
//!
//! Saving writes a temporary file, syncs it and renames it over the target, so a crash never
//! leaves a half-written map. Loading checks the magic, version and checksum before parsing,
//! and every count against the bytes that remain before allocating.

use std::path::Path;

use pvmap_core::se3::{pose_from_tum, tum_from_pose};
use pvmap_core::{PointCloud, PointProperty, ScalarKind};
use pvmap_semantics::LabelSet;

use crate::error::{MapError, Result};
use crate::fusion::TopKEntry;
use crate::map::{Block, KeyframeId, LabelStorage, MapConfig, SemanticVoxelMap, VoxelGeometry};
use crate::observation::Observation;
use crate::observation::{grid_point, POINT_STEPS_PER_M};

const MAGIC: &[u8; 8] = b"PVMAPVOX";
/// The native format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 5;

/// The deflate level of version-3 payloads. On the built-in living room's map (185.6 MB as
/// version 2, 485 k voxels, 38 classes) levels 1 / 3 / 6 give 48.5 / 39.4 / 37.2 MB, and the
/// whole of `pvmap map`'s writing took 2.4 / 3.1 / 3.3 s (Intel Xeon 6/167): 3 is most of the
/// gain for little time.
const DEFLATE_LEVEL: u32 = 3;

/// How exported points are coloured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointColors {
    /// The colour of the most probable class.
    Label,
    /// The mean observed colour.
    Observed,
}

impl SemanticVoxelMap {
    /// The map as a point cloud: one point per voxel at its mean position, coloured by label
    /// or observed colour, with `label` (ushort) and `confidence` (float) properties.
    pub fn to_point_cloud(&self, labels: &LabelSet, colors: PointColors) -> PointCloud {
        let voxels = self.voxels();
        let color = |v: &crate::map::VoxelInfo| match colors {
            PointColors::Observed => v.color,
            PointColors::Label => labels.class(v.label).map_or([0, 0, 0], |c| c.color),
        };
        PointCloud {
            positions: voxels.iter().map(|v| v.position).collect(),
            colors: Some(voxels.iter().map(color).collect()),
            properties: vec![
                PointProperty {
                    name: "label".into(),
                    kind: ScalarKind::U16,
                    values: voxels.iter().map(|v| f64::from(v.label)).collect(),
                },
                PointProperty {
                    name: "confidence".into(),
                    kind: ScalarKind::F32,
                    values: voxels.iter().map(|v| f64::from(v.confidence)).collect(),
                },
            ],
        }
    }

    /// A downsampled labelled cloud: voxels merged into cubes of `cell_m` (≥ the voxel size),
    /// one point per cube at the mean position, with the label most voxels in it carry (ties:
    /// higher summed confidence) and that label's mean confidence.
    pub fn to_point_cloud_downsampled(
        &self,
        labels: &LabelSet,
        colors: PointColors,
        cell_m: f32,
    ) -> PointCloud {
        use std::collections::BTreeMap;
        let inv = 1.0 / cell_m.max(self.config.voxel_size_m);
        // cube → (position sum, colour sum, count, per-label (votes, confidence sum))
        type Cube = (
            nalgebra::Vector3<f32>,
            [u32; 3],
            u32,
            BTreeMap<u16, (u32, f32)>,
        );
        let mut cubes: BTreeMap<[i64; 3], Cube> = BTreeMap::new();
        for v in self.voxels() {
            let key = [
                (v.position.x * inv).floor() as i64,
                (v.position.y * inv).floor() as i64,
                (v.position.z * inv).floor() as i64,
            ];
            let c = cubes
                .entry(key)
                .or_insert_with(|| (nalgebra::Vector3::zeros(), [0; 3], 0, BTreeMap::new()));
            c.0 += v.position.coords;
            for k in 0..3 {
                c.1[k] += u32::from(v.color[k]);
            }
            c.2 += 1;
            let vote = c.3.entry(v.label).or_insert((0, 0.0));
            vote.0 += 1;
            vote.1 += v.confidence;
        }
        let mut cloud = PointCloud {
            colors: Some(Vec::new()),
            ..PointCloud::default()
        };
        let (mut label_values, mut confidence_values) = (Vec::new(), Vec::new());
        for (position, color, n, votes) in cubes.into_values() {
            let Some((&label, &(count, confidence))) = votes
                .iter()
                .max_by(|a, b| a.1 .0.cmp(&b.1 .0).then(a.1 .1.total_cmp(&b.1 .1)))
            else {
                continue;
            };
            cloud
                .positions
                .push(nalgebra::Point3::from(position / n as f32));
            let rgb = match colors {
                PointColors::Observed => [
                    (color[0] / n) as u8,
                    (color[1] / n) as u8,
                    (color[2] / n) as u8,
                ],
                PointColors::Label => labels.class(label).map_or([0, 0, 0], |c| c.color),
            };
            if let Some(c) = cloud.colors.as_mut() {
                c.push(rgb);
            }
            label_values.push(f64::from(label));
            confidence_values.push(f64::from(confidence / count as f32));
        }
        cloud.properties = vec![
            PointProperty {
                name: "label".into(),
                kind: ScalarKind::U16,
                values: label_values,
            },
            PointProperty {
                name: "confidence".into(),
                kind: ScalarKind::F32,
                values: confidence_values,
            },
        ];
        cloud
    }

    /// Writes the map as a binary PLY (readable by Open3D, MeshLab, CloudCompare).
    pub fn write_ply(
        &self,
        path: impl AsRef<Path>,
        labels: &LabelSet,
        colors: PointColors,
    ) -> Result<()> {
        pvmap_core::write_ply(
            path,
            &self.to_point_cloud(labels, colors),
            pvmap_core::PlyEncoding::BinaryLittleEndian,
        )?;
        Ok(())
    }

    /// The native encoding of the map (see the module documentation), version 5.
    pub fn to_bytes(&self) -> Vec<u8> {
        self.encode(FORMAT_VERSION)
    }

    /// The encoding of `version` 2 (uncompressed, rows), 3 (deflated) or 4 (streams).
    fn encode(&self, version: u32) -> Vec<u8> {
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
        w.extend_from_slice(&(self.keyframes.len() as u64).to_le_bytes());
        for (id, (pose, obs)) in &self.keyframes {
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
            let id = KeyframeId(r.u64()?);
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
            if map.keyframes.insert(id, (pose, obs)).is_some() {
                return Err(err(format!("keyframe {id} appears twice")));
            }
        }
        if version >= 2 {
            map.config.max_kept_keyframes = std::num::NonZeroUsize::new(r.u32()? as usize);
            let frozen = r.count(8)?;
            for _ in 0..frozen {
                let id = KeyframeId(r.u64()?);
                if map.keyframes.contains_key(&id) || !map.frozen_ids.insert(id) {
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

/// Streams of a version-4 payload.
const STREAMS: usize = 5;

/// `bytes` deflated.
fn deflate(bytes: &[u8]) -> Vec<u8> {
    let mut z = flate2::write::DeflateEncoder::new(
        Vec::with_capacity(bytes.len() / 4),
        flate2::Compression::new(DEFLATE_LEVEL),
    );
    // Writing into a Vec cannot fail.
    let _ = std::io::Write::write_all(&mut z, bytes);
    z.finish().unwrap_or_default()
}

/// `packed` inflated, which must give `raw` bytes.
fn inflate(packed: &[u8], raw: u64) -> std::result::Result<Vec<u8>, String> {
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
fn write_grid_points(w: &mut Vec<u8>, points: &[[f32; 3]]) {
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
fn read_grid_points(r: &mut Reader<'_>, cells: usize) -> Result<Vec<[f32; 3]>> {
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
fn write_blocks(w: &mut Vec<u8>, blocks: &rustc_hash::FxHashMap<[i32; 3], Block>) {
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
fn read_blocks(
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

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl Reader<'_> {
    fn need(&self, n: usize) -> Result<()> {
        if self.bytes.len().saturating_sub(self.pos) < n {
            return Err(MapError::File {
                path: self.path.to_path_buf(),
                message: format!("truncated: {n} more bytes needed at offset {}", self.pos),
            });
        }
        Ok(())
    }

    /// A count of items of at least `item_bytes` each, checked against the remaining bytes.
    fn count(&mut self, item_bytes: usize) -> Result<usize> {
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

    fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.need(N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(&self.bytes[self.pos..self.pos + N]);
        self.pos += N;
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.take()?))
    }
    fn i16(&mut self) -> Result<i16> {
        Ok(i16::from_le_bytes(self.take()?))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take()?))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(self.take()?))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take()?))
    }
}

#[cfg(test)]
mod version_tests {
    use super::*;
    use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame, Se3};
    use pvmap_semantics::ProbabilityImage;

    /// A small map with kept observations: a tilted plane seen from two poses.
    fn small_map(storage: LabelStorage) -> SemanticVoxelMap {
        let camera = CameraPreset::PrimeSense.camera().scaled_to(64, 48).unwrap();
        let config = MapConfig {
            storage,
            ..MapConfig::default()
        };
        let mut map = SemanticVoxelMap::new(config, 5).unwrap();
        let frame = RgbdFrame::new(
            0.0,
            RgbImage::from_fn(64, 48, |x, y| [x as u8 * 3, y as u8 * 5, 7]),
            DepthImage::from_fn(64, 48, |x, y| 1.0 + 0.01 * x as f32 + 0.005 * y as f32),
        )
        .unwrap();
        let data: Vec<f32> = (0..64 * 48)
            .flat_map(|i| {
                let top = i % 5;
                (0..5).map(move |c| if c == top { 0.6 } else { 0.1 })
            })
            .collect();
        let p = ProbabilityImage::new(64, 48, 5, data).unwrap();
        let moved = Se3::translation(0.05, 0.0, 0.0);
        map.integrate(KeyframeId(0), &Se3::identity(), &frame, &camera, &p)
            .unwrap();
        map.integrate(KeyframeId(1), &moved, &frame, &camera, &p)
            .unwrap();
        map
    }

    /// Files of versions 2 (uncompressed), 3 (one deflate stream) and 4 (five) still load,
    /// into the same map version 5 holds; each reads back exactly and re-anchors as the map in
    /// memory does.
    #[test]
    fn older_versions_still_load() {
        for storage in [LabelStorage::Full, LabelStorage::TopK(3)] {
            let map = small_map(storage);
            assert!(map.observation_bytes() > 0);
            let files = [map.encode(2), map.encode(3), map.encode(4), map.to_bytes()];
            for (file, version) in files.iter().zip([2u32, 3, 4, 5]) {
                assert_eq!(
                    u32::from_le_bytes([file[8], file[9], file[10], file[11]]),
                    version
                );
            }
            assert!(files[1].len() < files[0].len());
            let loaded: Vec<SemanticVoxelMap> = files
                .iter()
                .map(|f| SemanticVoxelMap::from_bytes(f, Path::new("m.pvmap")).unwrap())
                .collect();
            for m in &loaded {
                assert_eq!(m, &map);
            }
            // Re-anchoring the loaded maps gives what re-anchoring the map in memory gives.
            let poses = std::collections::BTreeMap::from([
                (KeyframeId(0), Se3::translation(0.0, 0.01, 0.0)),
                (KeyframeId(1), Se3::translation(0.04, 0.0, 0.02)),
            ]);
            let mut mem = map.clone();
            mem.reanchor(&poses).unwrap();
            for mut m in loaded {
                m.reanchor(&poses).unwrap();
                assert_eq!(m, mem);
            }
            assert_ne!(mem, map, "the poses moved the map");
        }
    }

    /// Points are kept on the grid the file stores exactly: a version-3 file written before the
    /// grid (points off it) loads with its points moved onto the grid, by at most half a step.
    #[test]
    fn points_are_on_the_grid() {
        let map = small_map(LabelStorage::TopK(3));
        for (_, obs) in map.keyframes.values() {
            for p in &obs.points_in_camera {
                for v in p {
                    assert_eq!(grid_point(*v), *v);
                }
            }
        }
        let mut off_grid = map.clone();
        for (_, obs) in off_grid.keyframes.values_mut() {
            for p in &mut obs.points_in_camera {
                p[0] += 0.3 / POINT_STEPS_PER_M;
            }
        }
        let loaded =
            SemanticVoxelMap::from_bytes(&off_grid.encode(3), Path::new("old.pvmap")).unwrap();
        assert_eq!(loaded, map);
    }

    /// A map that froze keyframes keeps its frozen signed distance field through its file
    /// (version 5); a field with a value that is not finite or a negative weight is refused,
    /// naming the file, and a version-4 file of the same map loads without the field.
    #[test]
    fn the_frozen_distance_field_survives_the_file_and_forgeries_are_refused() {
        let mut map = small_map(LabelStorage::TopK(3));
        map.config.max_kept_keyframes = std::num::NonZeroUsize::new(1);
        map.enforce_budget_for_tests();
        assert!(map.frozen_tsdf.is_some() && map.frozen_ids.len() == 1);
        let loaded = SemanticVoxelMap::from_bytes(&map.to_bytes(), Path::new("m.pvmap")).unwrap();
        assert_eq!(loaded, map);
        let old = SemanticVoxelMap::from_bytes(&map.encode(4), Path::new("old.pvmap")).unwrap();
        assert!(old.frozen_tsdf.is_none());
        let e = old.tsdf(&old.tsdf_config()).unwrap_err().to_string();
        assert!(e.contains("version 4 or older"), "{e}");
        for (value, weight) in [(f32::NAN, 1.0), (0.0, -1.0), (f32::INFINITY, 1.0)] {
            let mut forged = map.clone();
            let tsdf = forged.frozen_tsdf.as_mut().unwrap();
            let (sdf, weights) = tsdf.first_block_mut().unwrap();
            sdf[3] = value;
            weights[3] = weight;
            let e = SemanticVoxelMap::from_bytes(&forged.to_bytes(), Path::new("forged.pvmap"))
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("forged.pvmap: ") && e.contains("signed distance"),
                "{e}"
            );
        }
    }

    /// A version-3 or -4 payload whose claimed size is absurd, or whose deflate stream is cut, is
    /// refused with the file named (checksums fixed up so only the payload is wrong).
    #[test]
    fn forged_payloads_are_refused() {
        let map = small_map(LabelStorage::TopK(3));
        for v3 in [map.encode(3), map.to_bytes()] {
            let header = 8 + 4 + 4 * 4 + 4 + 4 + 1 + 4;
            let seal = |mut b: Vec<u8>| {
                let crc = crc32fast::hash(&b);
                b.extend_from_slice(&crc.to_le_bytes());
                b
            };
            let mut huge = v3[..v3.len() - 4].to_vec();
            huge[header..header + 8].copy_from_slice(&u64::MAX.to_le_bytes());
            let e = SemanticVoxelMap::from_bytes(&seal(huge), Path::new("huge.pvmap")).unwrap_err();
            assert!(
                e.to_string().contains("huge.pvmap") && e.to_string().contains("claims"),
                "{e}"
            );
            let cut = v3[..header + 8 + 10].to_vec();
            let e = SemanticVoxelMap::from_bytes(&seal(cut), Path::new("cut.pvmap")).unwrap_err();
            assert!(e.to_string().contains("cut.pvmap"), "{e}");
        }
    }
}
