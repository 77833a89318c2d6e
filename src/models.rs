//! Models shipped inside the `pvmap` library (see `models/README.md`).

use pvmap_pvnet::{Backend, PvNetSegmenter, Result};
use pvmap_semantics::LabelSet;

/// The small Pixel-Voxel network's model card (TOML).
pub const PVNET_SMALL_CARD: &str = include_str!("../models/pvnet-small-synthetic.toml");
/// The small Pixel-Voxel network's weights (a burnpack record).
pub const PVNET_SMALL_RECORD: &[u8] = include_bytes!("../models/pvnet-small-synthetic.bpk");

/// The shipped small Pixel-Voxel network as a segmenter on the CPU (SUN RGB-D's 37 classes).
///
/// ```
/// use pvmap::semantics::Segmenter;
/// let segmenter = pvmap::models::shipped_pvnet()?;
/// assert_eq!(segmenter.label_set().len(), 38);
/// # Ok::<(), pvmap::pvnet::PvNetError>(())
/// ```
pub fn shipped_pvnet() -> Result<PvNetSegmenter> {
    PvNetSegmenter::from_weight_bytes(
        PVNET_SMALL_CARD,
        PVNET_SMALL_RECORD,
        "models/pvnet-small-synthetic.bpk".as_ref(),
        LabelSet::sun_rgbd_37(),
        Backend::Cpu,
    )
}

/// The ADE20K model's input size in `pvmap map` unless `--input-size` says otherwise. On the
/// real 7-Scenes kitchen (300 frames, Intel Xeon 6/167, 2 cores) the pipeline runs at 18.3
/// frames/s with the card's 513×513 (the released size, what `pvmap segment` uses), 23.9 at
/// 385 and 26.0 at 321; on the three ADE20K images 385 scores as well as 513 (pixel accuracy
/// 0.88 / 0.81 / 0.65 against 0.72 / 0.84 / 0.61).
pub const ADE20K_MAPPING_INPUT_SIZE: usize = 385;

/// The ADE20K model's card (TOML).
pub const ADE20K_CARD: &str = include_str!("../models/ade20k/card.toml");
/// The ADE20K model (ONNX, int8 weights behind `DequantizeLinear`).
pub const ADE20K_MODEL: &[u8] = include_bytes!("../models/ade20k/deeplabv3_mnv2_ade20k.onnx");

/// The shipped real indoor model: DeepLabv3-MobileNetV2 trained on ADE20K (150 classes + void),
/// run by pvmap's ONNX engine at 513×513 (see `models/README.md`).
///
/// ```
/// use pvmap::semantics::Segmenter;
/// let segmenter = pvmap::models::shipped_ade20k()?;
/// assert_eq!(segmenter.label_set().len(), 151);
/// assert_eq!(segmenter.input_size(), [513, 513]);
/// # Ok::<(), pvmap::onnx::OnnxError>(())
/// ```
pub fn shipped_ade20k() -> pvmap_onnx::Result<pvmap_onnx::OnnxSegmenter> {
    let card = pvmap_onnx::ModelCard::parse(ADE20K_CARD, "models/ade20k/card.toml".as_ref())?;
    let model = pvmap_onnx::OnnxModel::from_bytes(
        ADE20K_MODEL,
        "models/ade20k/deeplabv3_mnv2_ade20k.onnx".as_ref(),
    )?;
    pvmap_onnx::OnnxSegmenter::new(card, model)
}

/// The real Pixel-Voxel network's model card (TOML): the shipped ADE20K trunk, frozen, with
/// the pixel branch's correction, VoxelNet and the fusion stack trained by `pvmap adapt` from
/// real sequences' fused maps (see `models/README.md`).
pub const PVNET_REAL_CARD: &str = include_str!("../models/pvnet-real-sun37.toml");
/// The real Pixel-Voxel network's trainable part (a burnpack record).
pub const PVNET_REAL_RECORD: &[u8] = include_bytes!("../models/pvnet-real-sun37.bpk");

/// The real Pixel-Voxel network for real frames (SUN RGB-D's 37 classes + void): the shipped
/// ADE20K trunk at the card's input size, and the trainable part the card describes.
///
/// ```
/// use pvmap::semantics::Segmenter;
/// let segmenter = pvmap::models::shipped_real_pvnet()?;
/// assert_eq!(segmenter.label_set().len(), 38);
/// # Ok::<(), pvmap::pvnet::PvNetError>(())
/// ```
pub fn shipped_real_pvnet() -> Result<pvmap_pvnet::adapted::AdaptedSegmenter> {
    adapted_pvnet(
        PVNET_REAL_CARD,
        PVNET_REAL_RECORD,
        "models/pvnet-real-sun37.bpk".as_ref(),
    )
}

/// An adapted Pixel-Voxel network from a card's text and a record's bytes (`origin` names
/// them in errors), on the shipped ADE20K trunk.
pub fn adapted_pvnet(
    card_text: &str,
    record: &[u8],
    origin: &std::path::Path,
) -> Result<pvmap_pvnet::adapted::AdaptedSegmenter> {
    use pvmap_pvnet::adapted::{weights, AdaptedSegmenter, Trunk};
    let (net, card) = weights::load_from_bytes(card_text, record, origin, &Backend::Cpu.device())?;
    let labels = LabelSet::builtin_named(&card.label_set).ok_or_else(|| {
        pvmap_pvnet::PvNetError::Weights {
            path: origin.to_path_buf(),
            message: format!("label_set {:?} is not a built-in label set", card.label_set),
        }
    })?;
    let trunk_error =
        |e: pvmap_onnx::OnnxError| pvmap_pvnet::PvNetError::Config(format!("trunk: {e}"));
    let trunk = Trunk::ade20k(shipped_ade20k().map_err(trunk_error)?, &labels)?
        .with_input_size(card.input_size)?;
    AdaptedSegmenter::new(trunk, net, labels)
}

/// Whether a Pixel-Voxel model card's text is an adapted network's (it names a trunk) rather
/// than a network trained whole by `pvmap train`.
pub fn is_adapted_card(card_text: &str) -> bool {
    toml::from_str::<toml::Table>(card_text).is_ok_and(|t| t.contains_key("trunk"))
}
