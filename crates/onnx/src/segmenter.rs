//! [`OnnxSegmenter`]: an ONNX model and its card as a [`Segmenter`].

use std::path::Path;
use std::sync::Arc;

use pvmap_core::resample::{nearest_indices, Resize};
use pvmap_core::{LabelImage, PinholeCamera, RgbImage, RgbdFrame};
use pvmap_semantics::{LabelMap, LabelSet, ProbabilityImage, Segmenter, SemanticsError};
use rayon::prelude::*;

use crate::card::{Arithmetic, ColorOrder, ModelCard, OutputKind, OutputResize, ResolvedCard};
use crate::error::{OnnxError, Result};
use crate::graph::{OnnxModel, Scores};
use pvmap_nn::resize::{self, Coordinates, Interpolation};
use pvmap_nn::workspace::fit;

/// An ONNX segmentation model behind the [`Segmenter`] trait.
///
/// A frame is resized to the card's input size, normalised, run through pvmap's engine
/// ([`OnnxModel`]), and the scores brought to the frame's size and made probabilities, as the
/// card says.
///
/// ```no_run
/// use pvmap_semantics::Segmenter;
/// let segmenter = pvmap_onnx::OnnxSegmenter::from_card("my_model/card.toml")?;
/// println!("{} predicts {} classes", segmenter.name(), segmenter.label_set().len());
/// # Ok::<(), pvmap_onnx::OnnxError>(())
/// ```
#[derive(Debug, Clone)]
pub struct OnnxSegmenter {
    card: ResolvedCard,
    model: Arc<OnnxModel>,
    input_size: [usize; 2],
    /// The model's output `[height, width]` at that input size.
    output_size: [usize; 2],
    /// Where the model's classes are summed into another set's.
    remap: Option<(LabelMap, LabelSet)>,
    /// A frame-size output buffer handed back by [`Segmenter::recycle`].
    spare: Arc<std::sync::Mutex<Option<Vec<f32>>>>,
}

impl OnnxSegmenter {
    /// Reads a card and the model it names.
    pub fn from_card(path: impl AsRef<Path>) -> Result<Self> {
        let card = ModelCard::read(path)?;
        let model = OnnxModel::read(&card.model_path)?;
        Self::new(card, model)
    }

    /// A card and a model read elsewhere (e.g. embedded bytes); checks that they agree.
    pub fn new(card: ResolvedCard, model: OnnxModel) -> Result<Self> {
        let model = model.with_int8_arithmetic(card.card.model.arithmetic == Arithmetic::Int8);
        let disagree = |message: String| OnnxError::Card {
            path: card.path.clone(),
            message: format!("{message} (model {})", model.path().display()),
        };
        let card_nhwc = card.card.input.layout == crate::card::Layout::Nhwc;
        if card_nhwc != model.input_is_nhwc() {
            let name = |nhwc: bool| if nhwc { "nhwc" } else { "nchw" };
            return Err(disagree(format!(
                "the card's input.layout is {:?} but the model's input {:?} is {}",
                name(card_nhwc),
                model.input_name(),
                name(model.input_is_nhwc()).to_uppercase()
            )));
        }
        if let Some(c) = model.input_channels() {
            if c != 3 {
                return Err(disagree(format!(
                    "the model's input {:?} has {c} channels; an RGB segmenter needs 3",
                    model.input_name()
                )));
            }
        }
        let fixed = model.input_size();
        let input_size = match (card.card.input.size, fixed) {
            (Some(s), [Some(h), Some(w)]) if s != [h, w] => {
                return Err(disagree(format!(
                    "the card's input.size {:?} but the model's input is fixed to [{h}, {w}]",
                    s
                )))
            }
            (Some(s), _) => s,
            (None, [Some(h), Some(w)]) => [h, w],
            (None, _) => {
                return Err(disagree(
                    "the model leaves its input size open and the card gives no input.size".into(),
                ))
            }
        };
        let [out_h, out_w, classes] = model.output_shape(input_size)?;
        if classes != card.labels.len() {
            return Err(disagree(format!(
                "the model outputs {classes} channels but the card's label set {} has {} classes",
                card.labels.name(),
                card.labels.len()
            )));
        }
        let mut segmenter = Self {
            card,
            model: Arc::new(model),
            input_size,
            output_size: [out_h, out_w],
            remap: None,
            spare: Arc::default(),
        };
        if let Some(name) = segmenter.card.card.output.remap.clone() {
            let target = LabelSet::builtin_named(&name).ok_or_else(|| OnnxError::Card {
                path: segmenter.card.path.clone(),
                message: format!(
                    "output.remap = {name:?} is not a built-in label set ({})",
                    pvmap_semantics::BUILTIN_LABEL_SETS.join(", ")
                ),
            })?;
            segmenter = segmenter.with_remap(target)?;
        }
        Ok(segmenter)
    }

    /// Reports `target`'s classes instead of the model's: each probability summed into its
    /// class's counterpart by name (from ADE20K-150 by [`LabelMap::ade20k_to`]'s table, from
    /// other sets by equal names; classes without one go to void).
    pub fn with_remap(mut self, target: LabelSet) -> Result<Self> {
        let map = if self.card.labels.name() == LabelSet::ade20k_150().name() {
            LabelMap::ade20k_to(&target)?
        } else {
            LabelMap::by_name(&self.card.labels, &target)
        };
        self.remap = Some((map, target));
        Ok(self)
    }

    /// The same model run at another input size (`[height, width]`), where the model and
    /// card allow it: a smaller size is faster and coarser.
    pub fn with_input_size(mut self, size: [usize; 2]) -> Result<Self> {
        let m = self.card.card.input.multiple_of;
        let base = self.card.card.input.size.unwrap_or(self.input_size);
        if size
            .iter()
            .zip(&base)
            .any(|(&s, &b)| s % m != b % m || s == 0)
        {
            return Err(OnnxError::Card {
                path: self.card.path.clone(),
                message: format!(
                    "input size {size:?}: this model takes sizes of {} + a multiple of {m}",
                    base[0] % m
                ),
            });
        }
        let [h, w, _] = self.model.output_shape(size)?;
        self.input_size = size;
        self.output_size = [h, w];
        Ok(self)
    }

    /// The card.
    pub fn card(&self) -> &ResolvedCard {
        &self.card
    }

    /// The model.
    pub fn model(&self) -> &OnnxModel {
        &self.model
    }

    /// The input size `[height, width]` frames are resized to.
    pub fn input_size(&self) -> [usize; 2] {
        self.input_size
    }

    /// The model's input for an image: resized, in the card's colour order, normalised,
    /// channel-last.
    pub fn input_for(&self, rgb: &RgbImage) -> Result<Vec<f32>> {
        let (w, h) = rgb.dimensions();
        let [oh, ow] = self.input_size;
        let to = (ow as u32, oh as u32);
        // Pillow's arithmetic to the bit (8-bit fixed point, two passes), as the model's
        // preprocessing is documented; `Resize::new` refuses a zero size.
        let stretched = Resize::new((w, h), to, self.card.card.input.filter.into())
            .and_then(|r| r.apply(rgb))
            .map_err(OnnxError::Core)?;
        let bgr = self.card.card.input.color_order == ColorOrder::Bgr;
        // One value per channel and pixel level: a table, so each input costs one load.
        let (scale, offset) = (self.card.scale, self.card.offset);
        let table: [[f32; 256]; 3] =
            std::array::from_fn(|c| std::array::from_fn(|v| v as f32 * scale[c] + offset[c]));
        let mut out = vec![0.0f32; ow * oh * 3];
        out.par_chunks_mut(3 * 1024)
            .zip(stretched.as_slice().par_chunks(1024))
            .for_each(|(block, pixels)| {
                for (dst, src) in block.chunks_exact_mut(3).zip(pixels) {
                    for c in 0..3 {
                        dst[c] = table[c][usize::from(src[if bgr { 2 - c } else { c }])];
                    }
                }
            });
        Ok(out)
    }

    /// The model's scores for an image at the model's output resolution.
    pub fn scores(&self, rgb: &RgbImage) -> Result<Scores> {
        let input = self.input_for(rgb)?;
        self.model.run(&input, self.input_size)
    }

    /// The most likely class of every pixel of `rgb` (argmax of the scores, brought to the
    /// image's size as the card's output resize says), in the remap's classes where there is
    /// one.
    pub fn labels(&self, rgb: &RgbImage) -> Result<LabelImage> {
        if self.remap.is_some() || self.card.card.output.resize == OutputResize::Bilinear {
            // The argmax of summed (or interpolated) probabilities is not the map of the
            // argmax: sum or interpolate, then pick.
            let p = self.probabilities(rgb)?;
            return Ok(self.remap_probabilities(&p)?.argmax());
        }
        let s = self.scores(rgb)?;
        let arg: Vec<u16> = s
            .data
            .par_chunks(s.channels)
            .map(|px| {
                let mut best = 0;
                for (i, &v) in px.iter().enumerate() {
                    if v > px[best] {
                        best = i;
                    }
                }
                best as u16
            })
            .collect();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let ys = nearest_indices(s.height as u32, h as u32);
        let xs = nearest_indices(s.width as u32, w as u32);
        let data: Vec<u16> = (0..h * w)
            .map(|i| arg[ys[i / w] as usize * s.width + xs[i % w] as usize])
            .collect();
        self.model.recycle(s.data);
        LabelImage::from_vec(w as u32, h as u32, data).map_err(OnnxError::Core)
    }

    /// `p` over the model's classes summed into the remap's (unchanged without one).
    pub fn remap_probabilities(&self, p: &ProbabilityImage) -> Result<ProbabilityImage> {
        Ok(match &self.remap {
            Some((map, _)) => map.map_probabilities(p)?,
            None => p.clone(),
        })
    }

    /// The scores made probabilities in place as the card's output kind says: `Some(true)`
    /// where a softmax made every pixel sum to one from finite scores (no second check
    /// needed), `Some(false)` where some score was not finite, `None` where the model gives
    /// probabilities already (renormalised here; [`ProbabilityImage::new`] checks them).
    fn normalise(&self, data: &mut [f32], c: usize) -> Option<bool> {
        match self.card.card.output.kind {
            OutputKind::Logits => Some(pvmap_semantics::softmax::softmax_pixels(data, c)),
            OutputKind::Probabilities => {
                // Renormalise what the model rounded; negative values are the model's defect,
                // reported by `ProbabilityImage::new`.
                data.par_chunks_mut(c * 256).for_each(|b| {
                    for px in b.chunks_exact_mut(c) {
                        let sum: f32 = px.iter().sum();
                        if sum > 0.0 {
                            px.iter_mut().for_each(|v| *v /= sum);
                        }
                    }
                });
                None
            }
        }
    }

    /// Wraps normalised values, or names the model whose scores were not finite.
    fn wrap(
        &self,
        [w, h, c]: [usize; 3],
        data: Vec<f32>,
        normalised: Option<bool>,
    ) -> Result<ProbabilityImage> {
        match normalised {
            Some(true) => Ok(ProbabilityImage::from_normalised(
                w as u32, h as u32, c, data,
            )?),
            Some(false) => Err(OnnxError::Input(format!(
                "{}: the model gave non-finite scores (NaN or infinite) for this image",
                self.model.path().display()
            ))),
            None => Ok(ProbabilityImage::new(w as u32, h as u32, c, data)?),
        }
    }

    /// Class probabilities at the model's own output resolution (e.g. 513×513 for any frame),
    /// over the model's own classes: what [`Segmenter::segment`] answers where the card's
    /// output resize is `nearest`, since a frame pixel reads its nearest model pixel
    /// (`pvmap_core::resample::nearest_indices`) with no frame-size copy made.
    pub fn native_probabilities(&self, rgb: &RgbImage) -> Result<ProbabilityImage> {
        let mut s = self.scores(rgb)?;
        let normalised = self.normalise(&mut s.data, s.channels);
        self.wrap([s.width, s.height, s.channels], s.data, normalised)
    }

    /// Class probabilities for every pixel of `rgb`, at its size, over the model's own classes
    /// (before any remap: see [`OnnxSegmenter::remap_probabilities`]).
    pub fn probabilities(&self, rgb: &RgbImage) -> Result<ProbabilityImage> {
        let (w, h) = rgb.dimensions();
        match self.card.card.output.resize {
            OutputResize::Nearest => {
                // Picking pixels commutes with the per-pixel softmax: normalise the (fewer)
                // model pixels, then copy.
                let native = self.native_probabilities(rgb)?;
                let c = native.classes();
                let xs = nearest_indices(native.width(), w);
                let ys = nearest_indices(native.height(), h);
                let line = native.width() as usize * c;
                // Every value is written below: a recycled buffer needs no clearing.
                let spare = self.spare.lock().ok().and_then(|mut s| s.take());
                let mut out = fit(spare.unwrap_or_default(), w as usize * h as usize * c);
                let src = native.as_slice();
                out.par_chunks_mut(w as usize * c)
                    .zip(ys.par_iter())
                    .for_each(|(row, &y)| {
                        let from = &src[y as usize * line..][..line];
                        for (px, &x) in row.chunks_exact_mut(c).zip(&xs) {
                            px.copy_from_slice(&from[x as usize * c..][..c]);
                        }
                    });
                self.model.recycle(native.into_vec());
                Ok(ProbabilityImage::from_normalised(w, h, c, out)?)
            }
            OutputResize::Bilinear => {
                let s = self.scores(rgb)?;
                let (w, h) = (w as usize, h as usize);
                let c = s.channels;
                let tap = |from: usize, to: usize| {
                    resize::axis_taps(
                        from,
                        to,
                        to as f32 / from as f32,
                        Coordinates::HalfPixel,
                        Interpolation::Linear,
                    )
                };
                let mut out = resize::resize(
                    &s.data,
                    c,
                    [s.height, s.width],
                    &tap(s.height, h),
                    &tap(s.width, w),
                    Vec::new(),
                );
                self.model.recycle(s.data);
                let normalised = self.normalise(&mut out, c);
                self.wrap([w, h, c], out, normalised)
            }
        }
    }
}

impl Segmenter for OnnxSegmenter {
    fn name(&self) -> &str {
        &self.card.name
    }

    fn label_set(&self) -> &LabelSet {
        self.remap
            .as_ref()
            .map_or(&self.card.labels, |(_, target)| target)
    }

    fn output_size(&self, width: u32, height: u32) -> (u32, u32) {
        match self.card.card.output.resize {
            OutputResize::Nearest => (self.output_size[1] as u32, self.output_size[0] as u32),
            OutputResize::Bilinear => (width, height),
        }
    }

    fn recycle(&mut self, probabilities: ProbabilityImage) {
        // Model-resolution outputs go back to the engine's pool, frame-size ones to the spare.
        let [h, w] = self.output_size;
        if (probabilities.width(), probabilities.height()) == (w as u32, h as u32) {
            self.model.recycle(probabilities.into_vec());
        } else if let Ok(mut spare) = self.spare.lock() {
            *spare = Some(probabilities.into_vec());
        }
    }

    fn segment(
        &mut self,
        frame: &RgbdFrame,
        _camera: &PinholeCamera,
    ) -> pvmap_semantics::Result<ProbabilityImage> {
        // At the model's resolution where the card reads it by nearest neighbour: the map
        // reads each frame pixel's nearest model pixel, so no frame-size copy is made.
        let p = match self.card.card.output.resize {
            OutputResize::Nearest => self.native_probabilities(&frame.rgb),
            OutputResize::Bilinear => self.probabilities(&frame.rgb),
        };
        match (&self.remap, p) {
            (Some((map, _)), Ok(p)) => map.map_probabilities(&p),
            (_, p) => p.map_err(|e| match e {
                OnnxError::Semantics(s) => s,
                other => SemanticsError::model(self.card.name.clone(), other),
            }),
        }
    }
}
