//! [`PipelineConfig`]: every setting of the pipeline, composed of the components' own configs.

use std::num::NonZeroUsize;

use pvmap_map::{LabelStorage, MapConfig};
use pvmap_slam::SlamConfig;
use serde::{Deserialize, Serialize};

use super::{PipelineError, Result};

/// Every setting of the pipeline: the SLAM system's [`SlamConfig`] as `[tracking]` (with its
/// sub-tables `[tracking.orb]`, `[tracking.keyframe]`, `[tracking.dense]`, …), the map's
/// [`MapConfig`] as `[mapping]`, and the pipeline's own knobs at the top. TOML; every struct
/// takes its defaults for what a file leaves out, and unknown fields are errors that name the
/// field. `pvmap map --print-config` prints every knob; a printed config read back is the
/// same config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Keyframes that may wait in the worker's queue before the backlog holds them (default 4).
    pub queue: usize,
    /// Re-anchor the map after this many loop-closing optimisations (default 10; `"off"`: only
    /// at the end, where it always happens). The closures found for one keyframe are applied
    /// together and count once.
    #[serde(with = "pvmap_core::config::off")]
    pub reanchor_every_loops: Option<NonZeroUsize>,
    /// SLAM.
    pub tracking: SlamConfig,
    /// The semantic map.
    pub mapping: MapConfig,
    /// The most memory, in GB, the run's per-keyframe buffers may plan for: frames waiting
    /// for the worker, probability images, the map's buffers and kept observations (default:
    /// half this machine's memory, read when the pipeline starts). A run that cannot fit is
    /// refused before its first frame; within it, the backlog is bounded by what is left.
    pub memory_limit_gb: Option<f64>,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            queue: 4,
            reanchor_every_loops: NonZeroUsize::new(10),
            tracking: SlamConfig::default(),
            mapping: MapConfig::default(),
            memory_limit_gb: None,
        }
    }
}

impl PipelineConfig {
    /// Parses a TOML config; `path` names the file in errors.
    pub fn from_toml(text: &str, path: &std::path::Path) -> Result<Self> {
        let config: Self = toml::from_str(text)
            .map_err(|e| PipelineError::Config(format!("{}: {e}", path.display())))?;
        config.validate().map_err(|e| match e {
            PipelineError::Config(m) => PipelineError::Config(format!("{}: {m}", path.display())),
            other => other,
        })?;
        Ok(config)
    }

    /// The config as TOML (every knob; [`PipelineConfig::from_toml`] reads it back).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// The defaults as TOML.
    pub fn default_toml() -> String {
        Self::default().to_toml()
    }

    /// The memory budget in bytes: [`PipelineConfig::memory_limit_gb`], else half this
    /// machine's memory ([`pvmap_core::cpu::total_memory_bytes`]; unbounded where it cannot be
    /// read).
    pub fn memory_limit_bytes(&self) -> u64 {
        match self.memory_limit_gb {
            Some(gb) => (gb * 1e9) as u64,
            None => pvmap_core::cpu::total_memory_bytes().map_or(u64::MAX, |b| b / 2),
        }
    }

    pub(super) fn validate(&self) -> Result<()> {
        let (t, m) = (&self.tracking, &self.mapping);
        let positive = [
            ("mapping.voxel_size_m", f64::from(m.voxel_size_m)),
            ("mapping.max_depth_m", f64::from(m.max_depth_m)),
            ("tracking.depth.max_depth_m", f64::from(t.depth.max_depth_m)),
            (
                "tracking.keyframe.max_translation_m",
                t.keyframe.max_translation_m,
            ),
            (
                "tracking.keyframe.max_rotation_deg",
                t.keyframe.max_rotation_deg,
            ),
            (
                "tracking.loop_closure.search_radius_m",
                t.loop_closure.search_radius_m,
            ),
        ];
        if let Some((name, value)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(PipelineError::Config(format!(
                "{name} = {value} must be positive"
            )));
        }
        if let Some(r) = t.rolling_shutter_readout_s {
            if !(r.is_finite() && (0.0..1.0).contains(&r)) {
                return Err(PipelineError::Config(format!(
                    "tracking.rolling_shutter_readout_s = {r} must be in [0, 1) seconds"
                )));
            }
        }
        let reuse = t.keyframe.reuse_fraction;
        if !(reuse.is_finite() && (0.0..=1.0).contains(&reuse)) {
            return Err(PipelineError::Config(format!(
                "tracking.keyframe.reuse_fraction = {reuse} must be in [0, 1]"
            )));
        }
        if t.orb.features == 0 {
            return Err(PipelineError::Config(
                "tracking.orb.features must be at least 1".into(),
            ));
        }
        if let LabelStorage::TopK(k) = m.storage {
            if !(1..=pvmap_map::fusion::MAX_TOPK).contains(&k) {
                return Err(PipelineError::Config(format!(
                    "mapping.storage = {{ top_k = {k} }}: k must be 1 to {} (storage = \"full\" keeps every class)",
                    pvmap_map::fusion::MAX_TOPK
                )));
            }
        }
        if m.pixel_stride == 0 {
            return Err(PipelineError::Config(
                "mapping.pixel_stride must be at least 1".into(),
            ));
        }
        if let Some(gb) = self.memory_limit_gb {
            if !(gb.is_finite() && gb > 0.0) {
                return Err(PipelineError::Config(format!(
                    "memory_limit_gb = {gb} must be a positive number of GB"
                )));
            }
        }
        if self.queue == 0 {
            return Err(PipelineError::Config("queue must be at least 1".into()));
        }
        Ok(())
    }
}
