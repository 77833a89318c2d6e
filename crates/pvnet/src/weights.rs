//! Weight files: a burn record (`NAME.bpk`) next to a model card (`NAME.toml`) that says which
//! architecture the tensors belong to and what they were trained on.
//!
//! Loading builds the architecture from the card, then applies the record; a tensor missing from
//! the record or of the wrong shape is an error naming the file and the tensor.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::backbone::BackboneKind;
use crate::fusion::FusionKind;
use crate::net::{PvNet, PvNetConfig};
use crate::{PvNetError, Result};

/// What a weight file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    /// `paper` (the paper's widths) or `small` (the CPU model).
    pub preset: String,
    /// Trunk: `vgg16`, `resnet18`, `resnet34`, `resnet101` or `small`.
    pub backbone: String,
    /// Classes scored (void included), e.g. 38 for SUN RGB-D's 37 + void.
    pub classes: usize,
    /// Network input rows and columns.
    pub input_size: [usize; 2],
    /// `softmax` or `equal`.
    pub fusion: String,
    /// What the weights were trained on, and how.
    pub trained_on: String,
}

impl ModelCard {
    /// The card of a configuration built by [`PvNetConfig::paper`] or [`PvNetConfig::small`].
    pub fn describe(config: &PvNetConfig, preset: &str, trained_on: &str) -> Self {
        Self {
            preset: preset.into(),
            backbone: match config.pixel.backbone {
                BackboneKind::Vgg16 => "vgg16",
                BackboneKind::ResNet18 => "resnet18",
                BackboneKind::ResNet34 => "resnet34",
                BackboneKind::ResNet101 => "resnet101",
                BackboneKind::Small => "small",
            }
            .into(),
            classes: config.classes(),
            input_size: config.input_size,
            fusion: match config.fusion {
                FusionKind::SoftmaxWeighted => "softmax",
                FusionKind::EqualWeight => "equal",
            }
            .into(),
            trained_on: trained_on.into(),
        }
    }

    /// The configuration the card describes.
    pub fn config(&self) -> Result<PvNetConfig> {
        let backbone = BackboneKind::parse(&self.backbone).ok_or_else(|| {
            PvNetError::Config(format!(
                "backbone {:?} is not one pvmap knows",
                self.backbone
            ))
        })?;
        let mut config = match self.preset.as_str() {
            "paper" => PvNetConfig::paper(backbone, self.classes),
            "small" => {
                let mut c = PvNetConfig::small(self.classes);
                c.pixel.backbone = backbone;
                c
            }
            other => {
                return Err(PvNetError::Config(format!(
                    "preset {other:?}: choose paper or small"
                )))
            }
        };
        config.input_size = self.input_size;
        config.fusion = match self.fusion.as_str() {
            "softmax" => FusionKind::SoftmaxWeighted,
            "equal" => FusionKind::EqualWeight,
            other => {
                return Err(PvNetError::Config(format!(
                    "fusion {other:?}: choose softmax or equal"
                )))
            }
        };
        config.validate()?;
        Ok(config)
    }
}

/// The model card's path for a record path (`x.bpk` → `x.toml`).
pub fn card_path(record: &Path) -> PathBuf {
    record.with_extension("toml")
}

/// Saves `net` to `path` (a `.bpk` record) and its card beside it.
pub fn save(net: &PvNet, card: &ModelCard, path: &Path) -> Result<()> {
    let weights_error = |message: String| PvNetError::Weights {
        path: path.to_path_buf(),
        message,
    };
    let text = toml::to_string_pretty(card).map_err(|e| weights_error(e.to_string()))?;
    net.clone()
        .save_file(path)
        .map_err(|e| weights_error(format!("writing the record: {e}")))?;
    std::fs::write(card_path(path), text).map_err(|e| PvNetError::Weights {
        path: card_path(path),
        message: e.to_string(),
    })
}

/// Loads a network from `path` (a `.bpk` record with its `.toml` card) onto `device`.
pub fn load(path: &Path, device: &Device) -> Result<(PvNet, PvNetConfig, ModelCard)> {
    let card_file = card_path(path);
    let text = std::fs::read_to_string(&card_file).map_err(|e| PvNetError::Weights {
        path: card_file.clone(),
        message: format!("reading the model card: {e}"),
    })?;
    let card: ModelCard = toml::from_str(&text).map_err(|e| PvNetError::Weights {
        path: card_file.clone(),
        message: e.to_string(),
    })?;
    let config = card.config().map_err(|e| PvNetError::Weights {
        path: card_file,
        message: e.to_string(),
    })?;
    let bytes = std::fs::read(path).map_err(|e| PvNetError::Weights {
        path: path.to_path_buf(),
        message: format!("reading the record: {e}"),
    })?;
    let net = apply_record(config.init(device)?, bytes, path)?;
    Ok((net, config, card))
}

/// Loads record bytes into `net`. Every tensor is cast to the dtype of the parameter it
/// loads into (all f32 here): a record whose dtypes differ — a half-precision export, or a
/// corrupt file claiming integers — loads or fails with an error, where burn would otherwise
/// keep the record's dtype and panic on the first float operation on an integer tensor (found
/// by the `weights` fuzz target). Shapes are checked by burn, naming the tensor.
fn apply_record(net: PvNet, bytes: Vec<u8>, origin: &Path) -> Result<PvNet> {
    let weights_error = |message: String| PvNetError::Weights {
        path: origin.to_path_buf(),
        message,
    };
    let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| weights_error(format!("reading the record: {e}")))?
        .cast_to_module_dtype();
    net.try_load_record(record)
        .map_err(|e| weights_error(e.to_string()))
}

/// Loads a network from a model card's text and a record's bytes (for weights embedded in a
/// binary); `origin` names them in errors.
pub fn load_from_bytes(
    card_text: &str,
    record: &[u8],
    origin: &Path,
    device: &Device,
) -> Result<(PvNet, PvNetConfig, ModelCard)> {
    let weights_error = |message: String| PvNetError::Weights {
        path: origin.to_path_buf(),
        message,
    };
    let card: ModelCard = toml::from_str(card_text).map_err(|e| weights_error(e.to_string()))?;
    let config = card.config().map_err(|e| weights_error(e.to_string()))?;
    let net = apply_record(config.init(device)?, record.to_vec(), origin)?;
    Ok((net, config, card))
}
