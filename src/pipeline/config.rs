//! [`PipelineConfig`]: every setting of the pipeline, composed of the components' own configs.

use std::num::NonZeroUsize;

use pvmap_core::config::InvalidSetting;
use pvmap_map::MapConfig;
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
        let config: Self = toml::from_str(text).map_err(|source| PipelineError::ConfigFile {
            file: path.to_path_buf(),
            source,
        })?;
        config
            .validate()
            .map_err(|setting| PipelineError::Setting {
                setting,
                file: Some(path.to_path_buf()),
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

    /// Checks every setting, each by the component that owns it ([`SlamConfig::validate`],
    /// [`MapConfig::validate`]) and then the pipeline's own; the first out of range is named by
    /// its path in the file (`tracking.depth.max_depth_m`).
    pub fn validate(&self) -> std::result::Result<(), InvalidSetting> {
        self.tracking.validate().map_err(|e| e.within("tracking"))?;
        self.mapping.validate().map_err(|e| e.within("mapping"))?;
        if let Some(gb) = self.memory_limit_gb {
            if !(gb.is_finite() && gb > 0.0) {
                return Err(InvalidSetting::new(
                    "memory_limit_gb",
                    gb,
                    "must be a positive number of GB",
                ));
            }
        }
        if self.queue == 0 {
            return Err(InvalidSetting::new("queue", 0, "must be at least 1"));
        }
        Ok(())
    }
}
