//! The map's semantic mesh: the signed distance field of its keyframes meshed by marching
//! cubes ([`crate::tsdf`], [`crate::mesh`]), each vertex labelled from the voxel map.
//!
//! A vertex takes the label distribution's most probable class, its probability and the mean
//! observed colour of the voxel that holds it, or, where that voxel holds no labelled point
//! (a vertex on a face of the band between two observed voxels), of the nearest labelled voxel
//! among its 26 neighbours by mean position. A vertex with none within one voxel is
//! [`UNLABELLED`].

use std::path::Path;

use nalgebra::Point3;
use pvmap_core::{PointCloud, PointProperty, ScalarKind};
use pvmap_semantics::LabelSet;
use rayon::prelude::*;

use crate::error::{MapError, Result};
use crate::io::PointColors;
use crate::map::{Found, SemanticVoxelMap};
use crate::mesh::Mesh;
use crate::tsdf::{TsdfConfig, TsdfVolume};

/// The label of a mesh vertex with no labelled voxel within one voxel.
pub const UNLABELLED: u16 = u16::MAX;

/// Keyframes a group when a map's field is integrated in parallel.
const KEYFRAMES_A_GROUP: usize = 4;

/// Colour of an unlabelled vertex in a label-coloured mesh.
const UNLABELLED_COLOR: [u8; 3] = [128, 128, 128];

/// A triangle mesh whose vertices carry the map's labels.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SemanticMesh {
    /// The geometry.
    pub mesh: Mesh,
    /// Each vertex's most probable class ([`UNLABELLED`] where no voxel is near).
    pub labels: Vec<u16>,
    /// That class's fused probability (0 where unlabelled).
    pub confidences: Vec<f32>,
    /// The mean observed colour of the vertex's voxel (grey where unlabelled).
    pub colors: Vec<[u8; 3]>,
}

impl SemanticMesh {
    /// The vertices as a cloud: coloured by label or observed colour, with the normals
    /// (`nx ny nz`), `label` (ushort) and `confidence` (float), and the other colour as
    /// `image_red …` (label colouring) or `label_red …` (observed colouring).
    pub fn to_point_cloud(&self, labels: &LabelSet, colors: PointColors) -> PointCloud {
        let label_color = |l: u16| labels.class(l).map_or(UNLABELLED_COLOR, |c| c.color);
        let by_label: Vec<[u8; 3]> = self.labels.iter().map(|&l| label_color(l)).collect();
        let (main, other, prefix) = match colors {
            PointColors::Label => (by_label, self.colors.clone(), "image"),
            PointColors::Observed => (self.colors.clone(), by_label, "label"),
        };
        let scalar =
            |name: String, kind: ScalarKind, values: Vec<f64>| PointProperty { name, kind, values };
        let mut properties = Vec::new();
        for (k, axis) in ["nx", "ny", "nz"].iter().enumerate() {
            let values = self.mesh.normals.iter().map(|n| f64::from(n[k])).collect();
            properties.push(scalar((*axis).into(), ScalarKind::F32, values));
        }
        properties.push(scalar(
            "label".into(),
            ScalarKind::U16,
            self.labels.iter().map(|&l| f64::from(l)).collect(),
        ));
        properties.push(scalar(
            "confidence".into(),
            ScalarKind::F32,
            self.confidences.iter().map(|&c| f64::from(c)).collect(),
        ));
        for (k, channel) in ["red", "green", "blue"].iter().enumerate() {
            let values = other.iter().map(|c| f64::from(c[k])).collect();
            properties.push(scalar(
                format!("{prefix}_{channel}"),
                ScalarKind::U8,
                values,
            ));
        }
        PointCloud {
            positions: self
                .mesh
                .positions
                .iter()
                .map(|p| Point3::new(p[0], p[1], p[2]))
                .collect(),
            colors: Some(main),
            properties,
        }
    }

    /// Writes the mesh as a binary PLY (Open3D, MeshLab and Blender read it).
    pub fn write_ply(
        &self,
        path: impl AsRef<Path>,
        labels: &LabelSet,
        colors: PointColors,
    ) -> Result<()> {
        pvmap_core::write_mesh_ply(
            path,
            &self.to_point_cloud(labels, colors),
            &self.mesh.triangles,
            pvmap_core::PlyEncoding::BinaryLittleEndian,
        )?;
        Ok(())
    }
}

impl SemanticVoxelMap {
    /// The settings of the map's own signed distance field: its voxel size and
    /// [`crate::MapConfig::truncation_voxels`].
    pub fn tsdf_config(&self) -> TsdfConfig {
        TsdfConfig {
            voxel_size_m: self.config.voxel_size_m,
            truncation_voxels: self.config.truncation_voxels,
            ..TsdfConfig::default()
        }
    }

    /// The signed distance field of the map's keyframes at their current poses, with
    /// `config`'s voxel size and truncation: the kept keyframes' observations integrated in id
    /// order, on top of the frozen keyframes' field. Frozen keyframes dropped their
    /// observations, so a map that has any meshes only at its own settings
    /// ([`SemanticVoxelMap::tsdf_config`], with any `min_weight`), and a map loaded from a
    /// version-4 file that has any does not mesh at all.
    pub fn tsdf(&self, config: &TsdfConfig) -> Result<TsdfVolume> {
        config.validate()?;
        let own = self.tsdf_config();
        let mut tsdf = if self.frozen_ids.is_empty() {
            TsdfVolume::new(*config)?
        } else {
            let same = config.voxel_size_m == own.voxel_size_m
                && config.truncation_voxels == own.truncation_voxels;
            match (&self.frozen_tsdf, same) {
                (Some(base), true) => base.with_min_weight(config.min_weight),
                (Some(_), false) => {
                    return Err(MapError::Config(format!(
                        "{} keyframes are frozen (their observations were dropped, see \
                         max_kept_keyframes): the map meshes only at its own voxel size {} m and \
                         truncation {} voxels",
                        self.frozen_ids.len(),
                        own.voxel_size_m,
                        own.truncation_voxels
                    )))
                }
                (None, _) => {
                    return Err(MapError::Config(format!(
                        "{} keyframes are frozen and the map holds no signed distance field for \
                         them (a map file of version 4 or older): it cannot be meshed",
                        self.frozen_ids.len()
                    )))
                }
            }
        };
        // Fixed groups of keyframes, integrated in parallel and merged in keyframe order: the
        // same field on any number of threads. A thread's worth of groups at a time, so that
        // no more partial fields are held than there are threads.
        let kept: Vec<_> = self.observations.values().collect();
        let batch = KEYFRAMES_A_GROUP * rayon::current_num_threads().max(1);
        for keyframes in kept.chunks(batch) {
            let parts: Vec<TsdfVolume> = keyframes
                .par_chunks(KEYFRAMES_A_GROUP)
                .map(|group| {
                    let mut part = TsdfVolume::unchecked(*tsdf.config());
                    for kept in group {
                        part.integrate(&kept.observation, &kept.world_from_camera);
                    }
                    part
                })
                .collect();
            for part in &parts {
                tsdf.merge(part);
            }
        }
        Ok(tsdf)
    }

    /// The map's semantic mesh at `config` (see [`SemanticVoxelMap::tsdf`] and the module
    /// documentation).
    pub fn semantic_mesh(&self, config: &TsdfConfig) -> Result<SemanticMesh> {
        let mesh = self.tsdf(config)?.mesh();
        Ok(self.label_mesh(mesh))
    }

    /// Labels the vertices of `mesh` from the map (see the module documentation).
    pub fn label_mesh(&self, mesh: Mesh) -> SemanticMesh {
        let inv = 1.0 / self.config.voxel_size_m;
        let found: Vec<(u16, f32, [u8; 3])> = mesh
            .positions
            .par_iter()
            .map(|p| {
                let point = Point3::new(p[0], p[1], p[2]);
                let base = p.map(|x| (x * inv).floor() as i64);
                // The voxel holding the vertex, else the neighbour whose mean point is nearest
                // (positions only: one label distribution is read, the chosen voxel's).
                let found = self.find(base).or_else(|| {
                    let mut best: Option<(f32, Found<'_>)> = None;
                    for dz in -1..=1 {
                        for dy in -1..=1 {
                            for dx in -1..=1 {
                                let v = [base[0] + dx, base[1] + dy, base[2] + dz];
                                let Some(f @ (key, local, block, slot)) = self.find(v) else {
                                    continue;
                                };
                                let position = self.position_at(&key, local, block, slot);
                                let d = (position - point).norm_squared();
                                if best.is_none_or(|(b, _)| d < b) {
                                    best = Some((d, f));
                                }
                            }
                        }
                    }
                    best.map(|(_, f)| f)
                });
                found.map_or(
                    (UNLABELLED, 0.0, UNLABELLED_COLOR),
                    |(key, local, block, slot)| {
                        let info = self.info_at(&key, local, block, slot);
                        (info.label, info.confidence, info.color)
                    },
                )
            })
            .collect();
        SemanticMesh {
            labels: found.iter().map(|f| f.0).collect(),
            confidences: found.iter().map(|f| f.1).collect(),
            colors: found.iter().map(|f| f.2).collect(),
            mesh,
        }
    }
}
