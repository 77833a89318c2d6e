//! A map's settings ([`MapConfig`], `[mapping]` in `pvmap map`'s config) and the check that
//! a map is made only from settings in range.

use std::num::NonZeroUsize;

use pvmap_core::config::{positive, InvalidSetting};

use crate::fusion;

/// How each voxel stores its label distribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelStorage {
    /// All C log-probabilities (f32).
    Full,
    /// The k most probable classes plus the residual mass (memory-bounded).
    TopK(usize),
}

/// Configuration of a map; `Default` gives the documented defaults. In TOML (as part of
/// `pvmap map`'s config, section `[mapping]`) the storage reads `storage = "full"` or
/// `storage = { top_k = 4 }`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// Voxel edge, metres (default 0.02).
    pub voxel_size_m: f32,
    /// Label storage (default `TopK(4)`).
    pub storage: LabelStorage,
    /// Nearest depth integrated, metres (default 0.1).
    pub min_depth_m: f32,
    /// Farthest depth integrated, metres (default 4.0; Kinect-class noise grows beyond).
    pub max_depth_m: f32,
    /// Likelihood floor ε: observations are mixed with ε of a uniform distribution (default 1e-3).
    pub likelihood_floor: f32,
    /// Integrate every `pixel_stride`-th pixel in each direction (default 2: a quarter of the
    /// pixels, which at 2 cm voxels and indoor depths still gives each surface voxel several;
    /// 1 integrates all).
    pub pixel_stride: usize,
    /// Keyframe observations kept for re-anchoring; past it the oldest keyframe is frozen
    /// (see the module documentation). `None` keeps all (default 100, about 200 MB at pixel
    /// stride 1: an observation is about 2 MB at 640×480 with 38 classes).
    #[serde(with = "pvmap_core::config::off")]
    pub max_kept_keyframes: Option<NonZeroUsize>,
    /// Truncation of the signed distance field the map is meshed from, in voxels (default 4;
    /// see [`crate::tsdf`]).
    pub truncation_voxels: f32,
}

impl MapConfig {
    /// Checks every knob, naming the first out of range by its TOML field; a map is made only
    /// from a config that passes ([`crate::SemanticVoxelMap::new`]).
    pub fn validate(&self) -> std::result::Result<(), InvalidSetting> {
        positive("voxel_size_m", f64::from(self.voxel_size_m))?;
        if let LabelStorage::TopK(k) = self.storage {
            if !(1..=fusion::MAX_TOPK).contains(&k) {
                return Err(InvalidSetting::new(
                    "storage",
                    format!("{{ top_k = {k} }}"),
                    format!(
                        "keeps 1 to {} classes (storage = \"full\" keeps every class)",
                        fusion::MAX_TOPK
                    ),
                ));
            }
        }
        let floor = self.likelihood_floor;
        if !(floor > 0.0 && floor < 1.0) {
            return Err(InvalidSetting::new(
                "likelihood_floor",
                floor,
                "must be in (0, 1)",
            ));
        }
        if self.min_depth_m.is_nan() || self.min_depth_m < 0.0 {
            return Err(InvalidSetting::new(
                "min_depth_m",
                self.min_depth_m,
                "must be at least 0",
            ));
        }
        if self.max_depth_m.is_nan() || self.max_depth_m <= self.min_depth_m {
            return Err(InvalidSetting::new(
                "max_depth_m",
                self.max_depth_m,
                format!("must exceed min_depth_m = {}", self.min_depth_m),
            ));
        }
        if self.pixel_stride == 0 {
            return Err(InvalidSetting::new("pixel_stride", 0, "must be at least 1"));
        }
        Ok(())
    }
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            voxel_size_m: 0.02,
            storage: LabelStorage::TopK(4),
            min_depth_m: 0.1,
            max_depth_m: 4.0,
            likelihood_floor: 1e-3,
            pixel_stride: 2,
            max_kept_keyframes: NonZeroUsize::new(100),
            truncation_voxels: 4.0,
        }
    }
}
