//! [`PvNetSegmenter`]: the Pixel-Voxel network as a [`Segmenter`].
//!
//! Preprocessing as [`crate::data`] says; the scores are turned into probabilities by a softmax
//! over classes and handed over at the network's input size, which the map reads by scaled
//! coordinates (each frame pixel its nearest network pixel) with no frame-size copy made; or,
//! with [`PvNetSegmenter::with_native_resolution`]`(false)`, resized bilinearly to the frame's
//! size. On the synthetic living room (300 frames, the shipped model at 160×128 for 640×480
//! frames) the two give the same map (3D mIoU 0.286 either way, 2D pixel accuracy 0.942 against
//! 0.943) and the native one segments a keyframe in 29 ms instead of 73.
//!
//! On the CPU device (`Device::flex()`) the segmenter runs the network on the CPU inference
//! engine ([`crate::infer::CpuPvNet`]: the same scores, 2 to 5 times faster than burn's
//! forward); on other devices, or after [`PvNetSegmenter::with_engine`] with `false`, it runs
//! burn's forward.

use burn::tensor::Device;
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_semantics::{LabelSet, ProbabilityImage, Segmenter, SemanticsError};
use rayon::prelude::*;

use crate::data::{batch, prepare};
use crate::infer::{CpuCloud, CpuPvNet};
use crate::net::{Branch, PvInput, PvNet, PvNetConfig};
use crate::{PvNetError, Result};

/// The network, its configuration and label set, on a device.
#[derive(Debug)]
pub struct PvNetSegmenter {
    net: PvNet,
    config: PvNetConfig,
    labels: LabelSet,
    device: Device,
    branch: Branch,
    name: String,
    engine: Option<CpuPvNet>,
    /// An output handed back by [`Segmenter::recycle`], refilled by the next keyframe (its
    /// pages are mapped already).
    spare: Option<Vec<f32>>,
    /// Whether probabilities stay at the network's input size.
    native: bool,
}

impl PvNetSegmenter {
    /// Wraps a network; its class count must equal the label set's.
    pub fn new(net: PvNet, config: PvNetConfig, labels: LabelSet, device: Device) -> Result<Self> {
        config.validate()?;
        if labels.len() != config.classes() {
            return Err(PvNetError::Config(format!(
                "the network scores {} classes but label set {} has {}",
                config.classes(),
                labels.name(),
                labels.len()
            )));
        }
        // A network the engine cannot compile keeps burn's forward.
        let engine = (device == Device::flex())
            .then(|| CpuPvNet::compile(&net).ok())
            .flatten();
        Ok(Self {
            net,
            config,
            labels,
            device,
            branch: Branch::Fused,
            name: "pvnet".into(),
            engine,
            spare: None,
            native: true,
        })
    }

    /// Loads `FILE.bpk` with its model card `FILE.toml` (as `pvmap train` writes them) onto
    /// `backend`; the card's class count must equal `labels`'.
    pub fn from_weights(
        path: impl AsRef<std::path::Path>,
        labels: LabelSet,
        backend: crate::Backend,
    ) -> Result<Self> {
        let device = backend.device();
        let (net, config, _) = crate::weights::load(path.as_ref(), &device)?;
        Self::new(net, config, labels, device)
    }

    /// [`PvNetSegmenter::from_weights`] from a record and card held in memory (`origin`
    /// names them in errors).
    pub fn from_weight_bytes(
        card_text: &str,
        record: &[u8],
        origin: &std::path::Path,
        labels: LabelSet,
        backend: crate::Backend,
    ) -> Result<Self> {
        let device = backend.device();
        let (net, config, _) = crate::weights::load_from_bytes(card_text, record, origin, &device)?;
        Self::new(net, config, labels, device)
    }

    /// Runs on the CPU inference engine (`true`, the default on the CPU device where the
    /// trunk allows it) or on burn's forward (`false`). Asking for the engine on a network it
    /// does not cover is an error naming why.
    pub fn with_engine(mut self, engine: bool) -> Result<Self> {
        self.engine = match (engine, self.engine.take()) {
            (false, _) => None,
            (true, Some(e)) => Some(e),
            (true, None) => Some(CpuPvNet::compile(&self.net)?),
        };
        Ok(self)
    }

    /// Whether [`Segmenter::segment`] runs on the CPU inference engine.
    pub fn uses_engine(&self) -> bool {
        self.engine.is_some()
    }

    /// Uses only one branch (PixelNet or VoxelNet alone) or the whole network (default).
    pub fn with_branch(mut self, branch: Branch) -> Self {
        self.branch = branch;
        self
    }

    /// Answers at the network's input size (`true`, the default: e.g. 160×128 for a 640×480
    /// frame, which the map reads by scaled coordinates) or at the frame's, the probabilities
    /// resized bilinearly (`false`: the paper's upsampling to the image; see the module doc
    /// for both measured).
    pub fn with_native_resolution(mut self, native: bool) -> Self {
        self.native = native;
        self
    }

    /// Whether probabilities stay at the network's input size
    /// ([`PvNetSegmenter::with_native_resolution`]).
    pub fn native_resolution(&self) -> bool {
        self.native
    }

    /// The network's input for one frame.
    pub fn prepare(&self, frame: &RgbdFrame, camera: &PinholeCamera) -> Result<PvInput> {
        let prepared = prepare(frame, camera, None, None, &self.config)?;
        Ok(batch(&[&prepared], &self.device)?.0)
    }

    /// The network.
    pub fn net(&self) -> &PvNet {
        &self.net
    }
}

impl Segmenter for PvNetSegmenter {
    fn name(&self) -> &str {
        &self.name
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn output_size(&self, width: u32, height: u32) -> (u32, u32) {
        if self.native {
            let [h, w] = self.config.input_size;
            (w as u32, h as u32)
        } else {
            (width, height)
        }
    }

    fn recycle(&mut self, probabilities: ProbabilityImage) {
        self.spare = Some(probabilities.into_vec());
    }

    fn segment(
        &mut self,
        frame: &RgbdFrame,
        camera: &PinholeCamera,
    ) -> pvmap_semantics::Result<ProbabilityImage> {
        let fail = |e: PvNetError| SemanticsError::model("pvnet", e);
        let (w0, h0) = (frame.width() as usize, frame.height() as usize);
        // Softmax at the network's resolution, then bilinear upsampling of the probabilities
        // on the CPU straight into the pixel-major layout (a convex combination of
        // distributions is a distribution).
        let (p, c, [h, w]) = match &self.engine {
            Some(engine) => {
                let prepared = prepare(frame, camera, None, None, &self.config).map_err(fail)?;
                let clouds = prepared.clouds.each_ref().map(|g| CpuCloud {
                    points: &g.points,
                    valid: &g.valid,
                    grid: g.grid,
                });
                let scores = engine
                    .forward(&prepared.rgb, prepared.size, clouds, self.branch)
                    .map_err(fail)?;
                let c = engine.pixel.classes();
                (scores, c, prepared.size)
            }
            None => {
                let input = self.prepare(frame, camera).map_err(fail)?;
                let scores = self.net.forward(input, self.branch);
                let [_, c, h, w] = scores.dims();
                let p = scores
                    .into_data()
                    .try_to_vec::<f32>()
                    .map_err(|e| fail(PvNetError::Input(format!("reading scores: {e:?}"))))?;
                (p, c, [h, w])
            }
        };
        let spare = self.spare.take().unwrap_or_default();
        if self.native {
            let data = softmax_pixel_major(&p, c, spare);
            return ProbabilityImage::new(w as u32, h as u32, self.labels.len(), data);
        }
        let probabilities = softmax_pixel_major(&p, c, Vec::new());
        let data = upsample_pixel_major(&probabilities, c, [h, w], [h0, w0], spare);
        ProbabilityImage::new(frame.width(), frame.height(), self.labels.len(), data)
    }
}

/// Channel-major `c × pixels` scores to pixel-major probabilities (`pixels × c`, a softmax
/// over the classes of each pixel: the one every segmenter shares,
/// [`pvmap_semantics::softmax`]), into `out` (a recycled buffer: every value is written).
fn softmax_pixel_major(scores: &[f32], c: usize, out: Vec<f32>) -> Vec<f32> {
    let pixels = scores.len() / c.max(1);
    let mut out = pvmap_nn::workspace::fit(out, pixels * c);
    out.par_chunks_mut(c.max(1) * 256)
        .enumerate()
        .for_each(|(block, chunk)| {
            for (i, pixel) in chunk.chunks_exact_mut(c).enumerate() {
                let p = block * 256 + i;
                for (k, v) in pixel.iter_mut().enumerate() {
                    *v = scores[k * pixels + p];
                }
            }
        });
    pvmap_semantics::softmax::softmax_pixels(&mut out, c);
    out
}

/// Bilinear resize (half-pixel centres) of pixel-major `h × w × c` values to pixel-major
/// `rows × columns × c`, into `out` (a recycled buffer: every value is written): the engine's
/// channel-last resize on [`bilinear_axis`](pvmap_nn::resize::bilinear_axis) taps.
fn upsample_pixel_major(
    p: &[f32],
    c: usize,
    from: [usize; 2],
    to: [usize; 2],
    out: Vec<f32>,
) -> Vec<f32> {
    let ([h, w], [rows, columns]) = (from, to);
    let ys = pvmap_nn::resize::bilinear_axis(rows, h);
    let xs = pvmap_nn::resize::bilinear_axis(columns, w);
    pvmap_nn::resize::resize(p, c, [h, w], &ys, &xs, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probabilities_are_a_softmax_then_a_half_pixel_bilinear_resize() {
        // Expect: scores (0, ln 3) give (1/4, 3/4), (0, 0) gives (1/2, 1/2); a 1x2 -> 1x4 resize of two
        // pixel-major distributions blends them by 1, 3/4, 1/4, 0 as PyTorch's bilinear does.
        let p = softmax_pixel_major(&[0.0, 0.0, 3f32.ln(), 0.0], 2, vec![7.0; 9]);
        let expected = [0.25, 0.75, 0.5, 0.5];
        assert!(
            p.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-6),
            "{p:?}"
        );
        let up = upsample_pixel_major(&[1.0, 0.0, 0.0, 1.0], 2, [1, 2], [1, 4], vec![9.0; 3]);
        let expected = [1.0, 0.0, 0.75, 0.25, 0.25, 0.75, 0.0, 1.0];
        assert!(
            up.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-6),
            "{up:?}"
        );
    }
}
