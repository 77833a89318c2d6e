//! Weight files of the adapted network: a burn record of the trainable part (`NAME.bpk`)
//! beside a card (`NAME.toml`) naming the trunk it was trained on, the label set, the trunk's
//! input size and the trainable part's shape. The trunk's own weights are not in the record:
//! they are the trunk's file, frozen.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::{AdaptedConfig, AdaptedPvNet};
use crate::{PvNetError, Result};

/// What an adapted weight file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptedCard {
    /// The trunk: `ade20k` (the shipped DeepLabv3-MobileNetV2).
    pub trunk: String,
    /// The built-in label set the network answers in.
    pub label_set: String,
    /// The trunk's input `[rows, columns]` the network was trained at.
    pub input_size: [usize; 2],
    /// The trainable part's shape.
    pub network: AdaptedConfig,
    /// What the weights were trained on, and how.
    pub trained_on: String,
}

impl AdaptedCard {
    /// Parses a card's text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let error = |message: String| PvNetError::Weights {
            path: path.to_path_buf(),
            message,
        };
        let card: Self = toml::from_str(text).map_err(|e| error(e.to_string()))?;
        card.network.validate().map_err(|e| error(e.to_string()))?;
        if card.trunk != "ade20k" {
            return Err(error(format!(
                "trunk {:?}: the adapted network runs on the shipped ade20k trunk",
                card.trunk
            )));
        }
        Ok(card)
    }
}

/// Saves the trainable part to `path` (`.bpk`) and its card beside it (`.toml`).
pub fn save(net: &AdaptedPvNet, card: &AdaptedCard, path: &Path) -> Result<()> {
    let error = |path: &Path, message: String| PvNetError::Weights {
        path: path.to_path_buf(),
        message,
    };
    let text = toml::to_string_pretty(card).map_err(|e| error(path, e.to_string()))?;
    net.clone()
        .save_file(path)
        .map_err(|e| error(path, format!("writing the record: {e}")))?;
    let card_path = crate::weights::card_path(path);
    std::fs::write(&card_path, text).map_err(|e| error(&card_path, e.to_string()))
}

/// Loads `path` (`.bpk`) with its card onto `device`.
pub fn load(path: &Path, device: &Device) -> Result<(AdaptedPvNet, AdaptedCard)> {
    let card_path = crate::weights::card_path(path);
    let text = std::fs::read_to_string(&card_path).map_err(|e| PvNetError::Weights {
        path: card_path.clone(),
        message: format!("reading the model card: {e}"),
    })?;
    let record = std::fs::read(path).map_err(|e| PvNetError::Weights {
        path: path.to_path_buf(),
        message: format!("reading the record: {e}"),
    })?;
    load_from_bytes(&text, &record, path, device)
}

/// [`load`] from a card's text and a record's bytes held in memory (`origin` names them).
pub fn load_from_bytes(
    card_text: &str,
    record: &[u8],
    origin: &Path,
    device: &Device,
) -> Result<(AdaptedPvNet, AdaptedCard)> {
    let card = AdaptedCard::parse(card_text, origin)?;
    let error = |message: String| PvNetError::Weights {
        path: origin.to_path_buf(),
        message,
    };
    let record =
        burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(record.to_vec()))
            .map_err(|e| error(format!("reading the record: {e}")))?
            .cast_to_module_dtype();
    let net = card
        .network
        .init(device)?
        .try_load_record(record)
        .map_err(|e| error(e.to_string()))?;
    Ok((net, card))
}
