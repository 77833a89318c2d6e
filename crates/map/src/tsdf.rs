//! A truncated signed distance field (TSDF) in hashed 8³ voxel blocks, for meshing.
//!
//! Conventions: the field is sampled at voxel centres (`(v + ½) · voxel_size_m`, as in
//! [`crate::mesh`]); a value is the distance along the viewing ray from the voxel to the
//! observed surface, positive in front of it (towards the camera), negative behind, clipped to
//! ± the truncation distance. It is fused as a weighted mean (KinectFusion, Curless–Levoy).
//!
//! It is integrated from a keyframe's [`Observation`], not its depth image: each of the
//! observation's cells (the mean point of the pixels that fell into one voxel-sized cell, with
//! their count) casts a ray from the camera centre, and every voxel the ray crosses within the
//! truncation band of the point (a 3D DDA, Amanatides–Woo) takes the ray's distance to the
//! point, weighted by the cell's pixel count, as Voxblox's merged integrator does. Behind the
//! surface the weight falls off linearly to zero at the truncation distance (Voxblox), so the
//! thin far side of an object is not carved by rays that passed it. Because the field is a
//! function of the stored observations and their poses, a map re-anchored after a loop closure
//! meshes at its corrected poses, and a saved map can be meshed again at another resolution.
//!
//! Cells are integrated one after the other in the observation's order, so a field does not
//! depend on the thread count. A map's field is built from fixed groups of keyframes in
//! parallel, each group's field merged into the whole in keyframe order
//! ([`TsdfVolume::merge`]): the same on any number of threads.

use rustc_hash::FxHashMap as HashMap;

use pvmap_core::Se3;

use crate::error::{MapError, Result};
use crate::map::{BLOCK_EDGE, BLOCK_VOXELS};
use crate::mesh::{marching_cubes, Mesh};
use crate::observation::Observation;

/// Settings of a TSDF.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TsdfConfig {
    /// Voxel edge, metres (default 0.02, the map's default).
    pub voxel_size_m: f32,
    /// Truncation distance in voxels (default 4: 8 cm at 2 cm voxels; Voxblox uses 2–4
    /// voxels, Open3D's examples 4 to 5).
    pub truncation_voxels: f32,
    /// Smallest fused weight (pixels) at which a voxel counts as observed for meshing
    /// (default 1).
    pub min_weight: f32,
}

impl Default for TsdfConfig {
    fn default() -> Self {
        Self {
            voxel_size_m: 0.02,
            truncation_voxels: 4.0,
            min_weight: 1.0,
        }
    }
}

impl TsdfConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        if !(self.voxel_size_m.is_finite() && self.voxel_size_m > 0.0) {
            return Err(MapError::Config(format!(
                "mesh voxel size {} m must be positive",
                self.voxel_size_m
            )));
        }
        if !(self.truncation_voxels.is_finite() && self.truncation_voxels >= 1.0) {
            return Err(MapError::Config(format!(
                "truncation of {} voxels: need at least 1",
                self.truncation_voxels
            )));
        }
        if !(self.min_weight.is_finite() && self.min_weight > 0.0) {
            return Err(MapError::Config(format!(
                "minimum weight {} must be positive",
                self.min_weight
            )));
        }
        Ok(())
    }

    /// The truncation distance, metres.
    pub fn truncation_m(&self) -> f32 {
        self.truncation_voxels * self.voxel_size_m
    }
}

/// The block of voxel `v` and the voxel within it, in [`crate::map`]'s order: 8³ blocks, so
/// the coordinates shifted by 3 (flooring, also below zero) and their low 3 bits.
#[inline]
fn block_of(v: [i32; 3]) -> ([i32; 3], usize) {
    (
        v.map(|x| x >> 3),
        (v[0] & 7 | (v[1] & 7) << 3 | (v[2] & 7) << 6) as usize,
    )
}

/// One voxel's update along a ray: block key, voxel within the block, distance, weight.
type RayUpdate = ([i32; 3], usize, f32, f32);

/// One 8³ block: distances and weights, in the voxel order of [`crate::map`].
#[derive(Debug, Clone, PartialEq)]
struct TsdfBlock {
    sdf: Box<[f32; BLOCK_VOXELS]>,
    weight: Box<[f32; BLOCK_VOXELS]>,
}

impl Default for TsdfBlock {
    fn default() -> Self {
        Self {
            sdf: Box::new([0.0; BLOCK_VOXELS]),
            weight: Box::new([0.0; BLOCK_VOXELS]),
        }
    }
}

/// A truncated signed distance field (see the module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct TsdfVolume {
    config: TsdfConfig,
    blocks: HashMap<[i32; 3], TsdfBlock>,
}

impl TsdfVolume {
    /// An empty field.
    pub fn new(config: TsdfConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            blocks: HashMap::default(),
        })
    }

    /// An empty field of settings already validated.
    pub(crate) fn unchecked(config: TsdfConfig) -> Self {
        Self {
            config,
            blocks: HashMap::default(),
        }
    }

    /// Writes the blocks (for the native map file): u64 blocks, then per block in key order
    /// 3 × i32 key, 512 × f32 distance, 512 × f32 weight.
    pub(crate) fn write_blocks(&self, w: &mut Vec<u8>) {
        let mut keys: Vec<&[i32; 3]> = self.blocks.keys().collect();
        keys.sort_unstable();
        w.extend_from_slice(&(keys.len() as u64).to_le_bytes());
        for key in keys {
            let block = &self.blocks[key];
            for v in key {
                w.extend_from_slice(&v.to_le_bytes());
            }
            for v in block.sdf.iter().chain(block.weight.iter()) {
                w.extend_from_slice(&v.to_le_bytes());
            }
        }
    }

    /// Adds a block read back from a file; `false` if the key is already there or a value is
    /// not finite or a weight negative.
    pub(crate) fn insert_block(&mut self, key: [i32; 3], sdf: &[f32], weight: &[f32]) -> bool {
        if sdf.len() != BLOCK_VOXELS
            || weight.len() != BLOCK_VOXELS
            || self.blocks.contains_key(&key)
            || !sdf.iter().all(|v| v.is_finite())
            || !weight.iter().all(|w| w.is_finite() && *w >= 0.0)
        {
            return false;
        }
        let mut block = TsdfBlock::default();
        block.sdf.copy_from_slice(sdf);
        block.weight.copy_from_slice(weight);
        self.blocks.insert(key, block);
        true
    }

    /// The first allocated block's distances and weights (for tests that forge files).
    #[cfg(test)]
    pub(crate) fn first_block_mut(&mut self) -> Option<(&mut [f32], &mut [f32])> {
        self.blocks
            .values_mut()
            .next()
            .map(|b| (&mut b.sdf[..], &mut b.weight[..]))
    }

    /// Fuses `other` (a field of the same settings integrated from other observations) into
    /// this one: each voxel's weighted mean of the two, as if `other`'s observations had been
    /// integrated here after this field's (equal up to rounding).
    pub fn merge(&mut self, other: &TsdfVolume) {
        for (key, theirs) in &other.blocks {
            let ours = self.blocks.entry(*key).or_default();
            for local in 0..BLOCK_VOXELS {
                let w = theirs.weight[local];
                if w > 0.0 {
                    let total = ours.weight[local] + w;
                    ours.sdf[local] += (theirs.sdf[local] - ours.sdf[local]) * (w / total);
                    ours.weight[local] = total;
                }
            }
        }
    }

    /// A copy that meshes at another [`TsdfConfig::min_weight`].
    pub fn with_min_weight(&self, min_weight: f32) -> Self {
        let mut copy = self.clone();
        copy.config.min_weight = min_weight;
        copy
    }

    /// The settings.
    pub fn config(&self) -> &TsdfConfig {
        &self.config
    }

    /// Number of allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Number of voxels with a weight.
    pub fn voxel_count(&self) -> usize {
        self.blocks
            .values()
            .map(|b| b.weight.iter().filter(|&&w| w > 0.0).count())
            .sum()
    }

    /// Heap bytes held (blocks and the block table).
    pub fn memory_bytes(&self) -> usize {
        self.blocks.capacity() * (12 + std::mem::size_of::<TsdfBlock>() + 1)
            + self.blocks.len() * 2 * 4 * BLOCK_VOXELS
    }

    /// Every voxel with a weight: its coordinates, fused distance and weight, in a
    /// deterministic order (by block key, then voxel).
    pub fn voxels(&self) -> Vec<([i32; 3], f32, f32)> {
        let e = BLOCK_EDGE;
        let mut keys: Vec<&[i32; 3]> = self.blocks.keys().collect();
        keys.sort_unstable();
        let mut out = Vec::new();
        for key in keys {
            let block = &self.blocks[key];
            for local in 0..BLOCK_VOXELS {
                if block.weight[local] > 0.0 {
                    let l = local as i32;
                    let v = [
                        key[0] * e + l % e,
                        key[1] * e + (l / e) % e,
                        key[2] * e + l / (e * e),
                    ];
                    out.push((v, block.sdf[local], block.weight[local]));
                }
            }
        }
        out
    }

    /// The fused distance and weight at voxel `voxel`, if it has a weight.
    pub fn voxel(&self, voxel: [i32; 3]) -> Option<(f32, f32)> {
        let (key, local) = block_of(voxel);
        let block = self.blocks.get(&key)?;
        let w = block.weight[local];
        (w > 0.0).then(|| (block.sdf[local], w))
    }

    /// The distance at `voxel` where its weight reaches [`TsdfConfig::min_weight`].
    pub fn sample(&self, voxel: [i32; 3]) -> Option<f32> {
        self.voxel(voxel)
            .filter(|&(_, w)| w >= self.config.min_weight)
            .map(|(d, _)| d)
    }

    /// Integrates a keyframe's observation seen from `world_from_camera`.
    pub fn integrate(&mut self, observation: &Observation, world_from_camera: &Se3) {
        self.integrate_points(
            world_from_camera,
            &observation.points_in_camera,
            &observation.pixels,
        );
    }

    /// Integrates points seen from `world_from_camera` (camera frame, metres), each with a
    /// weight (`pixels`: the pixels it stands for). Points at the camera centre or not finite
    /// are skipped.
    pub fn integrate_points(
        &mut self,
        world_from_camera: &Se3,
        points_in_camera: &[[f32; 3]],
        pixels: &[u32],
    ) {
        let origin = world_from_camera.translation.vector.cast::<f32>();
        let rotation = world_from_camera
            .rotation
            .to_rotation_matrix()
            .matrix()
            .cast::<f32>();
        let mut updates = Vec::new();
        for (p, &w) in points_in_camera.iter().zip(pixels) {
            let ray = rotation * nalgebra::Vector3::new(p[0], p[1], p[2]);
            // One ray a cell. Four more through points half a voxel to its sides were tried
            // (`bench/compare_mesh.py`, the built-in room, 26 keyframes): F-score at 2 cm 0.912
            // against 0.907, for 5× the time (62 against 16 ms a keyframe).
            self.cast(&origin, &ray, w as f32, &mut updates);
        }
    }

    /// Updates the voxels that the ray from `origin` to `origin + ray` (world frame) crosses
    /// within the truncation band of its end, with `weight`.
    fn cast(
        &mut self,
        origin: &nalgebra::Vector3<f32>,
        ray: &nalgebra::Vector3<f32>,
        weight: f32,
        updates: &mut Vec<RayUpdate>,
    ) {
        let voxel = self.config.voxel_size_m;
        let inv = 1.0 / voxel;
        let trunc = self.config.truncation_m();
        let depth = ray.norm();
        if !(depth.is_finite() && depth > 0.0) {
            return;
        }
        let dir = ray / depth;
        let t0 = (depth - trunc).max(0.0);
        let t1 = depth + trunc;
        let start = origin + dir * t0;
        // The DDA: the voxel holding `start`, then each voxel boundary crossed in turn.
        let mut v = [0i32; 3];
        let mut step = [0i32; 3];
        let mut t_max = [f32::INFINITY; 3];
        let mut t_delta = [f32::INFINITY; 3];
        for k in 0..3 {
            let s = start[k] * inv;
            v[k] = crate::observation::floor_i32(s);
            if dir[k] > 0.0 {
                step[k] = 1;
                t_max[k] = ((v[k] + 1) as f32 - s) * voxel / dir[k];
                t_delta[k] = voxel / dir[k];
            } else if dir[k] < 0.0 {
                step[k] = -1;
                t_max[k] = (v[k] as f32 - s) * voxel / dir[k];
                t_delta[k] = -voxel / dir[k];
            }
        }
        let length = t1 - t0;
        // A ray crosses at most this many voxels (one per boundary, plus the first).
        let most = (length * inv * 3.0) as usize + 4;
        updates.clear();
        for _ in 0..most {
            let centre = nalgebra::Vector3::new(
                (v[0] as f32 + 0.5) * voxel,
                (v[1] as f32 + 0.5) * voxel,
                (v[2] as f32 + 0.5) * voxel,
            );
            let sdf = depth - (centre - origin).dot(&dir);
            if sdf > -trunc {
                let sdf = sdf.min(trunc);
                let mut w = weight;
                if sdf < -voxel {
                    w *= (trunc + sdf) / (trunc - voxel);
                }
                if w > 0.0 {
                    let (key, local) = block_of(v);
                    updates.push((key, local, sdf, w));
                }
            }
            let k = if t_max[0] < t_max[1] {
                if t_max[0] < t_max[2] {
                    0
                } else {
                    2
                }
            } else if t_max[1] < t_max[2] {
                1
            } else {
                2
            };
            if t_max[k] > length {
                break;
            }
            v[k] += step[k];
            t_max[k] += t_delta[k];
        }
        // Consecutive voxels of a ray mostly share a block: one lookup a run of them.
        let mut i = 0;
        while i < updates.len() {
            let key = updates[i].0;
            let block = self.blocks.entry(key).or_default();
            while let Some(&(_, local, sdf, w)) = updates.get(i).filter(|u| u.0 == key) {
                let total = block.weight[local] + w;
                block.sdf[local] += (sdf - block.sdf[local]) * (w / total);
                block.weight[local] = total;
                i += 1;
            }
        }
    }

    /// The zero level set by marching cubes over every observed voxel (see [`crate::mesh`]).
    pub fn mesh(&self) -> Mesh {
        let e = BLOCK_EDGE;
        let mut corners = Vec::new();
        let mut keys: Vec<&[i32; 3]> = self.blocks.keys().collect();
        keys.sort_unstable();
        for key in keys {
            let block = &self.blocks[key];
            for local in 0..BLOCK_VOXELS {
                if block.weight[local] >= self.config.min_weight {
                    let l = local as i32;
                    corners.push([
                        key[0] * e + l % e,
                        key[1] * e + (l / e) % e,
                        key[2] * e + l / (e * e),
                    ]);
                }
            }
        }
        marching_cubes(&corners, self.config.voxel_size_m, |v| self.sample(v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// Points of the plane z = `depth_m` seen from the origin, one per 1 cm.
    fn wall(depth_m: f32) -> Vec<[f32; 3]> {
        let mut points = Vec::new();
        for i in -40..=40 {
            for j in -30..=30 {
                points.push([i as f32 * 0.01, j as f32 * 0.01, depth_m]);
            }
        }
        points
    }

    /// A wall seen head-on: the distance at a voxel centre straight ahead is the depth minus
    /// the centre's, in front and behind, clipped at the truncation.
    #[test]
    fn distances_along_the_axis_are_depth_differences() {
        let config = TsdfConfig {
            voxel_size_m: 0.02,
            ..TsdfConfig::default()
        };
        let mut tsdf = TsdfVolume::new(config).unwrap();
        let points = wall(1.013);
        tsdf.integrate_points(&Se3::identity(), &points, &vec![1; points.len()]);
        // Voxel (0, 0, k) has centre (0.01, 0.01, (k + ½) · 0.02); rays near it are within a
        // degree of the axis, so their distance along the ray is within 1e-4 m of 1.013 − z.
        for k in 47..53 {
            let z = (k as f32 + 0.5) * 0.02;
            let (d, _) = tsdf.voxel([0, 0, k]).unwrap();
            assert!(
                (d - (1.013 - z)).abs() < 2e-4,
                "voxel {k}: {d} vs {}",
                1.013 - z
            );
        }
        // Far in front: nothing integrated (the band is 8 cm).
        assert!(tsdf.voxel([0, 0, 40]).is_none());
    }

    /// A wall meshed from two poses of the camera is flat at its depth within a tenth of a
    /// voxel, normals towards the cameras.
    #[test]
    fn a_wall_meshes_flat_at_its_depth() {
        let mut tsdf = TsdfVolume::new(TsdfConfig::default()).unwrap();
        let points = wall(1.5);
        tsdf.integrate_points(&Se3::identity(), &points, &vec![4; points.len()]);
        // The same wall from 10 cm to the side and 20 cm nearer, turned by 5°.
        let moved = Se3::from_parts(
            Translation3::new(0.1, 0.0, 0.2),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 5f64.to_radians()),
        );
        let wall_in_moved: Vec<[f32; 3]> = points
            .iter()
            .map(|p| {
                let q = moved.inverse() * nalgebra::Point3::new(p[0] as f64, p[1] as f64, 1.5);
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        tsdf.integrate_points(&moved, &wall_in_moved, &vec![4; points.len()]);
        let mesh = tsdf.mesh();
        assert!(
            mesh.triangle_count() > 1000,
            "{} triangles",
            mesh.triangle_count()
        );
        let inner = mesh
            .positions
            .iter()
            .zip(&mesh.normals)
            .filter(|(p, _)| p[0].abs() < 0.3 && p[1].abs() < 0.2);
        let mut checked = 0;
        for (p, n) in inner {
            assert!((p[2] - 1.5).abs() < 0.002, "vertex {p:?}");
            assert!(n[2] < -0.99, "normal {n:?}");
            checked += 1;
        }
        assert!(checked > 500);
    }

    /// The shifts give the map's block and voxel (`split_key`'s floor division), also below zero.
    #[test]
    fn blocks_by_shifts_are_the_maps() {
        for x in -17..17 {
            for (y, z) in [(-9, 5), (0, -1), (8, 15)] {
                let v = [x, y, z];
                assert_eq!(
                    block_of(v),
                    crate::map::split_key(v.map(i64::from)),
                    "{v:?}"
                );
            }
        }
    }

    #[test]
    fn bad_settings_are_refused() {
        for config in [
            TsdfConfig {
                voxel_size_m: 0.0,
                ..TsdfConfig::default()
            },
            TsdfConfig {
                truncation_voxels: 0.5,
                ..TsdfConfig::default()
            },
            TsdfConfig {
                min_weight: f32::NAN,
                ..TsdfConfig::default()
            },
        ] {
            assert!(matches!(TsdfVolume::new(config), Err(MapError::Config(_))));
        }
    }
}
