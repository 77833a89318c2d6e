//! Weight files: a burn record (`NAME.bpk`) next to a model card (`NAME.toml`) that says which
//! architecture the tensors belong to and what they were trained on.
//!
//! Loading builds the architecture from the card, then applies the record; a tensor missing from
//! the record or of the wrong shape is an error naming the file and the tensor.
//!
//! **Weights trained elsewhere** load with [`import_into`]: a PyTorch state dict (`.pt`, `.pth`,
//! `.bin`: PyTorch's zip or legacy pickle format, read without Python and without running any
//! pickled code) or a SafeTensors file, through a [`NameMap`] that renames the state dict's
//! tensors to pvmap's module paths. PyTorch's conventions are translated on the way in (burn's
//! PyTorch adapter): batch-norm `weight`/`bias` become `gamma`/`beta`, linear weights are
//! transposed; convolution kernels are `[out, in, kh, kw]` in both. Module paths are the field
//! names joined by dots with list indices (`pixel.context.0.conv.weight`), enum variants left
//! out (`pixel.backbone.stages.0.1.conv.weight`); [`export_safetensors`] writes a network under
//! exactly those names, which is the easiest way to see them.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::{
    ApplyError, BurnToPyTorchAdapter, KeyRemapper, ModuleSnapshot, ModuleStore,
    PyTorchToBurnAdapter, PytorchStore, SafetensorsStore,
};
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
    /// How colour images are resized to the input size: `bilinear` (the default when the card
    /// does not say) or `bilateral`.
    #[serde(default = "default_resize")]
    pub resize: String,
}

fn default_resize() -> String {
    "bilinear".into()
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
            resize: config.resize.name().into(),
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
        config.resize = crate::data::ResizeKind::parse(&self.resize).ok_or_else(|| {
            PvNetError::Config(format!(
                "resize {:?}: choose bilinear or bilateral",
                self.resize
            ))
        })?;
        config.validate()?;
        Ok(config)
    }
}

impl ModelCard {
    /// Reads a model card file and checks that it describes a network pvmap can build.
    pub fn read(path: &Path) -> Result<Self> {
        let card_error = |message: String| PvNetError::Weights {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path)
            .map_err(|e| card_error(format!("reading the model card: {e}")))?;
        let card: ModelCard = toml::from_str(&text).map_err(|e| card_error(e.to_string()))?;
        card.config().map_err(|e| card_error(e.to_string()))?;
        Ok(card)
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
    let card = ModelCard::read(&card_path(path))?;
    let config = card.config()?;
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

/// Renaming rules from a foreign state dict's tensor names to pvmap's module paths.
///
/// A TOML file of `rename = [["PATTERN", "REPLACEMENT"], …]`: regular expressions applied in
/// order to every name (`$1` refers to a group). An empty map keeps the names.
///
/// ```
/// use pvmap_pvnet::weights::NameMap;
/// let map = NameMap::parse(r#"rename = [["^features\\.", "pixel.backbone.stages."]]"#,
///     std::path::Path::new("names.toml")).unwrap();
/// assert_eq!(map.rename.len(), 1);
/// ```
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NameMap {
    /// `[pattern, replacement]` pairs, applied in order.
    #[serde(default)]
    pub rename: Vec<[String; 2]>,
}

impl NameMap {
    /// Parses a name map's text; `path` names it in errors. Every pattern must compile.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let map: NameMap = toml::from_str(text).map_err(|e| PvNetError::Weights {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        map.remapper(path)?;
        Ok(map)
    }

    /// Reads a name map file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PvNetError::Weights {
            path: path.to_path_buf(),
            message: format!("reading the name map: {e}"),
        })?;
        Self::parse(&text, path)
    }

    fn remapper(&self, origin: &Path) -> Result<KeyRemapper> {
        KeyRemapper::from_patterns(
            self.rename
                .iter()
                .map(|[from, to]| (from.as_str(), to.clone()))
                .collect(),
        )
        .map_err(|e| PvNetError::Weights {
            path: origin.to_path_buf(),
            message: format!("a rename pattern does not compile: {e}"),
        })
    }
}

/// What an import did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImportReport {
    /// Tensors loaded into the module.
    pub applied: usize,
    /// Tensors of the file that no parameter took (after renaming), sorted. PyTorch's
    /// `num_batches_tracked` counters land here; a long list usually means a wrong name map.
    pub unused: Vec<String>,
}

/// The formats [`import_into`] reads, chosen by extension.
fn is_safetensors(path: &Path) -> bool {
    path.extension().and_then(|e| e.to_str()) == Some("safetensors")
}

/// Loads a PyTorch state dict (`.pt`, `.pth`, `.bin`) or a SafeTensors file (`.safetensors`,
/// written by PyTorch's naming conventions) into `module` through `names`.
///
/// Every parameter of the module must receive a tensor of its exact shape: a missing tensor or
/// a wrong shape is an error naming the file and the tensor (and the shapes). Tensors of the
/// file that nothing takes are listed in the report, not refused.
pub fn import_into<M: ModuleSnapshot>(
    mut module: M,
    path: &Path,
    names: &NameMap,
) -> Result<(M, ImportReport)> {
    let weights_error = |message: String| PvNetError::Weights {
        path: path.to_path_buf(),
        message,
    };
    if !path.is_file() {
        return Err(weights_error("no such file".into()));
    }
    let remapper = names.remapper(path)?;
    let result = if is_safetensors(path) {
        let mut store = SafetensorsStore::from_file(path)
            .with_from_adapter(PyTorchToBurnAdapter)
            .remap(remapper)
            .skip_enum_variants(true)
            .validate(false)
            .allow_partial(true);
        module
            .load_from(&mut store)
            .map_err(|e| weights_error(format!("reading the SafeTensors file: {e}")))?
    } else {
        let mut store = PytorchStore::from_file(path)
            .remap(remapper)
            .skip_enum_variants(true)
            .validate(false)
            .allow_partial(true);
        module
            .load_from(&mut store)
            .map_err(|e| weights_error(format!("reading the PyTorch file: {e}")))?
    };
    if let Some(e) = result.errors.first() {
        let more = match result.errors.len() {
            1 => String::new(),
            n => format!(" (and {} more errors)", n - 1),
        };
        let message = match e {
            ApplyError::ShapeMismatch {
                path,
                expected,
                found,
            } => format!(
                "tensor {path} has shape {:?} but the network needs {:?}{more}",
                found.as_slice(),
                expected.as_slice()
            ),
            other => format!("{other}{more}"),
        };
        return Err(weights_error(message));
    }
    if !result.missing.is_empty() {
        let mut missing: Vec<&str> = result.missing.iter().map(|(p, _)| p.as_str()).collect();
        missing.sort_unstable();
        let shown = missing
            .iter()
            .take(5)
            .copied()
            .collect::<Vec<_>>()
            .join(", ");
        let more = missing.len().saturating_sub(5);
        let suffix = if more > 0 {
            format!(" and {more} more")
        } else {
            String::new()
        };
        let hint = result
            .unused
            .first()
            .map(|u| format!("; the file has e.g. {u} unused: does the name map fit?"))
            .unwrap_or_default();
        return Err(weights_error(format!(
            "{} of the network's tensors are not in the file: {shown}{suffix}{hint}",
            missing.len()
        )));
    }
    let mut unused = result.unused;
    unused.sort();
    Ok((
        module,
        ImportReport {
            applied: result.applied.len(),
            unused,
        },
    ))
}

/// Writes `module`'s tensors to a SafeTensors file under pvmap's module paths, in PyTorch's
/// conventions (batch-norm `weight`/`bias`): what a PyTorch mirror of the architecture loads
/// with `load_state_dict`, and what [`import_into`] reads back with an empty [`NameMap`].
pub fn export_safetensors<M: ModuleSnapshot>(module: &M, path: &Path) -> Result<()> {
    let mut store = SafetensorsStore::from_file(path)
        .with_to_adapter(BurnToPyTorchAdapter)
        .skip_enum_variants(true)
        .overwrite(true);
    store.collect_from(module).map_err(|e| PvNetError::Weights {
        path: path.to_path_buf(),
        message: format!("writing the SafeTensors file: {e}"),
    })
}
