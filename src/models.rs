//! Models shipped inside the `pvmap` library (see `models/README.md`).

use pvmap_pvnet::burn::tensor::Device;
use pvmap_pvnet::{PvNetSegmenter, Result};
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
    let device = Device::flex();
    let (net, config, _) = pvmap_pvnet::weights::load_from_bytes(
        PVNET_SMALL_CARD,
        PVNET_SMALL_RECORD,
        "models/pvnet-small-synthetic.bpk".as_ref(),
        &device,
    )?;
    PvNetSegmenter::new(net, config, LabelSet::sun_rgbd_37(), device)
}
