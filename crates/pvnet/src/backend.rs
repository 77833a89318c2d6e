//! [`Backend`]: pvmap's name for where the network runs, so that code embedding pvmap (the
//! umbrella crate, the CLI, a robot's own code) loads and runs a Pixel-Voxel network without
//! naming burn. Training and the PyTorch bridge still work on burn devices directly.

use burn::tensor::Device;

/// Where the network's tensors live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum Backend {
    /// burn's flex CPU backend; [`crate::PvNetSegmenter`] runs the CPU inference engine
    /// ([`crate::infer`]) on it where the network allows (the default).
    #[default]
    Cpu,
    /// burn's wgpu backend on the default GPU adapter (the `wgpu` cargo feature).
    #[cfg(feature = "wgpu")]
    Wgpu,
}

impl Backend {
    /// The burn device.
    pub fn device(self) -> Device {
        match self {
            Self::Cpu => Device::flex(),
            #[cfg(feature = "wgpu")]
            Self::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
        }
    }
}
