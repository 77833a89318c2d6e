//! Model cards: what a segmentation model expects and returns that its ONNX file cannot say.
//!
//! A card is TOML next to the model. Every field but `model.file` and `output.labels` has a
//! default; unknown fields are refused (a misspelt knob is an error, not a silent default):
//!
//! ```toml
//! [model]
//! name = "ade20k"                         # for reports; default: the file stem
//! file = "deeplabv3_mnv2_ade20k.onnx"     # relative to the card
//! arithmetic = "float"                    # or "int8": integer products on int8 weights
//!
//! [input]
//! size = [513, 513]        # [height, width] the frame is resized to (required where the file
//!                          # leaves the size open; must equal it where the file fixes it)
//! multiple_of = 1          # other sizes (`OnnxSegmenter::with_input_size`) must be multiples of this
//! resize = "stretch"       # stretch: the whole frame to `size`, aspect ratio not kept
//! filter = "bilinear"      # Pillow's filter for it, to the bit: bilinear, bicubic, lanczos or box
//! color_order = "rgb"      # or "bgr"
//! scale = 0.00784313725    # value = pixel (0–255) · scale + offset, per channel or one for all
//! offset = -1.0
//! # or: mean = [0.485, 0.456, 0.406], std = [0.229, 0.224, 0.225] on pixel / 255 (PyTorch's)
//!
//! [output]
//! kind = "logits"          # or "probabilities"
//! resize = "nearest"       # how scores reach the frame's size: nearest or bilinear
//! labels = "ade20k_150"    # a built-in set, or a palette TSV relative to the card
//! remap = "nyuv2_13"       # optional: report these classes instead (summed by name)
//! ```
//!
//! The engine reads the model's layout from the file (`[1, C, H, W]`, or `[1, H, W, C]` opened
//! by a `Transpose`); a card that names another layout, a size, channel count or class count
//! the file contradicts is an error naming both.

use std::path::{Path, PathBuf};

use pvmap_semantics::LabelSet;
use serde::Deserialize;

use crate::error::{OnnxError, Result};

/// A parsed model card.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    /// The model file.
    pub model: ModelSection,
    /// How frames become the model's input.
    #[serde(default)]
    pub input: InputSection,
    /// How the model's output becomes class probabilities.
    pub output: OutputSection,
}

/// `[model]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// A short name for reports; default: the file stem.
    #[serde(default)]
    pub name: Option<String>,
    /// The ONNX file, relative to the card.
    pub file: PathBuf,
    /// Free text: where the model comes from, its licence.
    #[serde(default)]
    pub description: Option<String>,
    /// `f32` on the dequantised weights (onnxruntime's results), or integer arithmetic on int8
    /// weights (TFLite's hybrid kernels' kind: faster, slightly different).
    #[serde(default)]
    pub arithmetic: Arithmetic,
}

/// How dense convolutions with int8 weights compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Arithmetic {
    /// The weights dequantised to `f32` once, `f32` products (onnxruntime's arithmetic).
    #[default]
    Float,
    /// int8 weights times activations quantised per pixel on the fly, exact integer sums
    /// (see `OnnxModel::with_int8_arithmetic`).
    Int8,
}

/// Memory layout of the input or output tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// `[1, C, H, W]` (PyTorch's, and what the engine runs).
    #[default]
    Nchw,
    /// `[1, H, W, C]` (TensorFlow's): the file opens with a `Transpose` to NCHW (as
    /// `tf2onnx` writes), which the engine's channel-last images make a no-op; an NHWC output
    /// likewise ends with a `Transpose` from NCHW.
    Nhwc,
}

/// How a frame is fitted to the model's input size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum InputResize {
    /// The whole frame resized to the input size (aspect ratio not kept) with the card's
    /// `filter`.
    #[default]
    Stretch,
}

/// The filter a frame is resized with: Pillow's, with Pillow's arithmetic to the bit
/// (`pvmap_core::resample`), as preprocessing is usually documented
/// (`Image.resize(size, Image.BILINEAR)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum InputFilter {
    /// `BILINEAR`: the triangle filter, widened by the scale when shrinking.
    #[default]
    Bilinear,
    /// `BICUBIC`: cubic convolution, a = −0.5.
    Bicubic,
    /// `LANCZOS`: three-lobed Lanczos.
    Lanczos,
    /// `BOX`: the average of the pixels under each output.
    Box,
}

impl From<InputFilter> for pvmap_core::resample::Filter {
    fn from(filter: InputFilter) -> Self {
        use pvmap_core::resample::Filter;
        match filter {
            InputFilter::Bilinear => Filter::Bilinear,
            InputFilter::Bicubic => Filter::Bicubic,
            InputFilter::Lanczos => Filter::Lanczos,
            InputFilter::Box => Filter::Box,
        }
    }
}

/// Colour channel order of the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ColorOrder {
    /// Red, green, blue.
    #[default]
    Rgb,
    /// Blue, green, red (OpenCV-trained models).
    Bgr,
}

/// One value for all channels or one per channel.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum PerChannel {
    /// The same for every channel.
    One(f32),
    /// One per channel, in the input's colour order.
    Each([f32; 3]),
}

impl PerChannel {
    fn get(&self, c: usize) -> f32 {
        match self {
            Self::One(v) => *v,
            Self::Each(v) => v[c],
        }
    }
}

/// `[input]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSection {
    /// Tensor layout.
    #[serde(default)]
    pub layout: Layout,
    /// `[height, width]` of the model input; default: the size the file fixes.
    #[serde(default)]
    pub size: Option<[usize; 2]>,
    /// Other input sizes must be multiples of this (plus `size`'s remainder).
    #[serde(default = "one")]
    pub multiple_of: usize,
    /// How frames are fitted to the size.
    #[serde(default)]
    pub resize: InputResize,
    /// The resampling filter of that fit.
    #[serde(default)]
    pub filter: InputFilter,
    /// Channel order.
    #[serde(default)]
    pub color_order: ColorOrder,
    /// `value = pixel · scale + offset` on 0–255 pixels (with `offset`).
    #[serde(default)]
    pub scale: Option<PerChannel>,
    /// See `scale`.
    #[serde(default)]
    pub offset: Option<PerChannel>,
    /// `value = (pixel / 255 − mean) / std` (with `std`).
    #[serde(default)]
    pub mean: Option<PerChannel>,
    /// See `mean`.
    #[serde(default)]
    pub std: Option<PerChannel>,
}

fn one() -> usize {
    1
}

impl Default for InputSection {
    fn default() -> Self {
        Self {
            layout: Layout::Nchw,
            size: None,
            multiple_of: 1,
            resize: InputResize::Stretch,
            filter: InputFilter::Bilinear,
            color_order: ColorOrder::Rgb,
            scale: None,
            offset: None,
            mean: None,
            std: None,
        }
    }
}

/// What the output holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OutputKind {
    /// Unnormalised scores: a softmax makes them probabilities.
    #[default]
    Logits,
    /// Probabilities already (each pixel sums to 1).
    Probabilities,
}

/// How the output reaches the frame's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OutputResize {
    /// Each frame pixel takes the nearest output pixel's scores (the argmax labels are those
    /// of the output resized by nearest neighbour, as models are usually scored).
    #[default]
    Nearest,
    /// Bilinear interpolation of the scores (logits before the softmax).
    Bilinear,
}

/// `[output]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSection {
    /// Logits or probabilities.
    #[serde(default)]
    pub kind: OutputKind,
    /// Tensor layout.
    #[serde(default)]
    pub layout: Layout,
    /// How scores reach the frame's size.
    #[serde(default)]
    pub resize: OutputResize,
    /// A built-in label set's name or a palette TSV relative to the card.
    pub labels: String,
    /// Optionally, a built-in label set the probabilities are summed into by class name
    /// (ADE20K-150 through the documented ADE20K → NYU-40 table; others by equal names).
    #[serde(default)]
    pub remap: Option<String>,
}

/// A card with its paths resolved and its normalisation as per-channel `scale` and `offset`.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedCard {
    /// The card as written.
    pub card: ModelCard,
    /// The card file (or a built-in model's name).
    pub path: PathBuf,
    /// The model file.
    pub model_path: PathBuf,
    /// The name for reports.
    pub name: String,
    /// The label set.
    pub labels: LabelSet,
    /// `value = pixel · scale[c] + offset[c]`, channels in the model's order.
    pub scale: [f32; 3],
    /// See `scale`.
    pub offset: [f32; 3],
}

impl ModelCard {
    /// Reads a card file.
    pub fn read(path: impl AsRef<Path>) -> Result<ResolvedCard> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| pvmap_core::Error::io(path, e))?;
        Self::parse(&text, path)
    }

    /// Parses a card; `path` names it in errors and anchors its relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<ResolvedCard> {
        let err = |message: String| OnnxError::Card {
            path: path.to_path_buf(),
            message,
        };
        let card: ModelCard = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        let dir = path.parent().unwrap_or(Path::new(""));
        let model_path = dir.join(&card.model.file);
        let labels = match LabelSet::builtin_named(&card.output.labels) {
            Some(l) => l,
            None => LabelSet::read_tsv(dir.join(&card.output.labels)).map_err(|e| {
                err(format!(
                    "output.labels = {:?} is neither a built-in label set ({}) nor a readable palette TSV: {e}",
                    card.output.labels,
                    pvmap_semantics::BUILTIN_LABEL_SETS.join(", ")
                ))
            })?,
        };
        let i = &card.input;
        let (scale, offset) = match (&i.scale, &i.offset, &i.mean, &i.std) {
            (None, None, None, None) => ([1.0 / 255.0; 3], [0.0; 3]),
            (s, o, None, None) => {
                let s = s.clone().unwrap_or(PerChannel::One(1.0));
                let o = o.clone().unwrap_or(PerChannel::One(0.0));
                (
                    [s.get(0), s.get(1), s.get(2)],
                    [o.get(0), o.get(1), o.get(2)],
                )
            }
            (None, None, m, s) => {
                let m = m.clone().unwrap_or(PerChannel::One(0.0));
                let s = s.clone().unwrap_or(PerChannel::One(1.0));
                let mut scale = [0.0; 3];
                let mut offset = [0.0; 3];
                for c in 0..3 {
                    if s.get(c) == 0.0 {
                        return Err(err("input.std has a zero".into()));
                    }
                    scale[c] = 1.0 / (255.0 * s.get(c));
                    offset[c] = -m.get(c) / s.get(c);
                }
                (scale, offset)
            }
            _ => {
                return Err(err(
                    "input gives both scale/offset and mean/std; give one pair".into(),
                ))
            }
        };
        if i.multiple_of == 0 {
            return Err(err("input.multiple_of must be at least 1".into()));
        }
        let name = card.model.name.clone().unwrap_or_else(|| {
            card.model
                .file
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "onnx".into())
        });
        Ok(ResolvedCard {
            card,
            path: path.to_path_buf(),
            model_path,
            name,
            labels,
            scale,
            offset,
        })
    }
}
