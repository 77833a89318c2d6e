//! Export to PLY and the native map file.
//!
//! | file | owns |
//! |---|---|
//! | `mod.rs` | PLY export of the voxels; the format's description (below) and version |
//! | `file.rs` | the native file: encoding of versions 2 to 5, decoding of versions 1 to 5, atomic save |
//! | `codec.rs` | the pieces the file is made of: deflate streams, gridded points, voxel blocks, a bounds-checked reader |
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

mod codec;
mod file;
#[cfg(test)]
mod tests;

use std::path::Path;

use pvmap_core::{PointCloud, PointProperty, ScalarKind};
use pvmap_semantics::LabelSet;

use crate::error::Result;
use crate::map::SemanticVoxelMap;

/// The native format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 5;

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
}
