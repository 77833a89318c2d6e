//! The `Segmenter` trait: anything that turns an RGB-D frame into class probabilities.

use pvmap_core::{PinholeCamera, RgbdFrame};

use crate::error::{Result, SemanticsError};
use crate::labels::LabelSet;
use crate::probability::ProbabilityImage;

/// A semantic segmentation model.
///
/// Contract: `segment` returns a [`ProbabilityImage`] with `label_set().len()` channels;
/// channel `i` is the probability of class id `i`. Its size is the frame's, or the model's
/// own resolution (any non-zero size, e.g. 160×128 or 513×513 for a 640×480 frame): frame pixel
/// `(u, v)` then has the probabilities of the pixel Pillow's nearest-neighbour resize would
/// give it ([`pvmap_core::resample::nearest_indices`] along each axis), which is how the map
/// and [`ProbabilityImage::argmax_at`] read it. Answering at the model's resolution spares a
/// frame-size copy per keyframe (640×480×151 values for an ADE20K model).
pub trait Segmenter: Send {
    /// A short name for reports and errors.
    fn name(&self) -> &str {
        "segmenter"
    }

    /// The classes this segmenter predicts.
    fn label_set(&self) -> &LabelSet;

    /// Class probabilities for every pixel of `frame`.
    fn segment(&mut self, frame: &RgbdFrame, camera: &PinholeCamera) -> Result<ProbabilityImage>;

    /// The `(width, height)` of the probabilities [`Segmenter::segment`] answers for a frame of
    /// `width × height` pixels, known before any frame is segmented (the pipeline plans its
    /// memory from it). The default is the frame's size; a segmenter that answers at its own
    /// resolution says so.
    fn output_size(&self, width: u32, height: u32) -> (u32, u32) {
        (width, height)
    }

    /// Hands back an output of [`Segmenter::segment`] once the caller is done with it, so a
    /// segmenter can reuse its buffer for the next frame (a 640×480 image of 151 classes is
    /// 185 MB, whose fresh pages cost more to fault in than to fill). The pipeline calls it
    /// after fusing each keyframe; the default drops the image.
    fn recycle(&mut self, probabilities: ProbabilityImage) {
        drop(probabilities);
    }
}

/// Checks a segmenter's output against its contract, naming the segmenter on failure.
pub fn check_output(
    segmenter: &dyn Segmenter,
    frame: &RgbdFrame,
    output: &ProbabilityImage,
) -> Result<()> {
    let wrong = |message: String| SemanticsError::Segmenter {
        name: segmenter.name().to_string(),
        message,
    };
    if output.width() == 0 || output.height() == 0 {
        return Err(wrong(format!(
            "returned {}x{} probabilities (an empty image) for a {}x{} frame",
            output.width(),
            output.height(),
            frame.width(),
            frame.height()
        )));
    }
    if output.classes() != segmenter.label_set().len() {
        return Err(wrong(format!(
            "returned {} classes but its label set {} has {}",
            output.classes(),
            segmenter.label_set().name(),
            segmenter.label_set().len()
        )));
    }
    Ok(())
}

/// A closure as a segmenter: `FnSegmenter::new("mine", labels, |frame, camera| …)`.
pub struct FnSegmenter<F> {
    name: String,
    labels: LabelSet,
    f: F,
}

impl<F> FnSegmenter<F>
where
    F: FnMut(&RgbdFrame, &PinholeCamera) -> Result<ProbabilityImage> + Send,
{
    /// Wraps `f`, which predicts over `labels`.
    pub fn new(name: impl Into<String>, labels: LabelSet, f: F) -> Self {
        Self {
            name: name.into(),
            labels,
            f,
        }
    }
}

impl<F> Segmenter for FnSegmenter<F>
where
    F: FnMut(&RgbdFrame, &PinholeCamera) -> Result<ProbabilityImage> + Send,
{
    fn name(&self) -> &str {
        &self.name
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn segment(&mut self, frame: &RgbdFrame, camera: &PinholeCamera) -> Result<ProbabilityImage> {
        let out = (self.f)(frame, camera)?;
        check_output(self, frame, &out)?;
        Ok(out)
    }
}
