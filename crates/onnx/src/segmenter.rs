//! [`OnnxSegmenter`]: an ONNX model and its card as a [`Segmenter`].

use std::path::Path;
use std::sync::Arc;

use pvmap_core::{LabelImage, PinholeCamera, RgbImage, RgbdFrame};
use pvmap_semantics::{LabelMap, LabelSet, ProbabilityImage, Segmenter, SemanticsError};
use rayon::prelude::*;

use crate::card::{ColorOrder, ModelCard, OutputKind, OutputResize, ResolvedCard};
use crate::error::{OnnxError, Result};
use crate::graph::{OnnxModel, Scores};
use crate::kernels::{self, Coordinates, Interpolation};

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
        let [_, _, classes] = model.output_shape(input_size)?;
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
        self.model.output_shape(size)?;
        self.input_size = size;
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
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        if w == 0 || h == 0 {
            return Err(OnnxError::Input("an image of zero size".into()));
        }
        let [oh, ow] = self.input_size;
        let mut pixels = vec![0.0f32; w * h * 3];
        let bgr = self.card.card.input.color_order == ColorOrder::Bgr;
        for (dst, src) in pixels.chunks_exact_mut(3).zip(rgb.as_slice()) {
            for c in 0..3 {
                dst[c] = f32::from(src[if bgr { 2 - c } else { c }]);
            }
        }
        let mut out = stretch(&pixels, [h, w], [oh, ow], 3);
        let (scale, offset) = (self.card.scale, self.card.offset);
        out.par_chunks_mut(3 * 1024).for_each(|block| {
            for px in block.chunks_exact_mut(3) {
                for c in 0..3 {
                    px[c] = px[c] * scale[c] + offset[c];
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
    /// image's size by nearest neighbour), in the remap's classes where there is one.
    pub fn labels(&self, rgb: &RgbImage) -> Result<LabelImage> {
        if self.remap.is_some() {
            // The argmax of summed probabilities is not the map of the argmax: sum, then pick.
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
        let ys = nearest_taps(s.height, h);
        let xs = nearest_taps(s.width, w);
        let data: Vec<u16> = (0..h * w)
            .map(|i| arg[ys[i / w] * s.width + xs[i % w]])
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

    /// Class probabilities for every pixel of `rgb`, over the model's own classes (before any
    /// remap: see [`OnnxSegmenter::remap_probabilities`]).
    pub fn probabilities(&self, rgb: &RgbImage) -> Result<ProbabilityImage> {
        let mut s = self.scores(rgb)?;
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let c = s.channels;
        // `Some(true)`: a softmax made every pixel sum to one from finite scores, so the
        // values need no second check.
        let normalise = |data: &mut [f32]| match self.card.card.output.kind {
            OutputKind::Logits => Some(kernels::softmax_pixels(data, c)),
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
        };
        let data = match self.card.card.output.resize {
            OutputResize::Nearest => {
                // Picking pixels commutes with the per-pixel softmax: normalise the (fewer)
                // model pixels, then copy.
                let normalised = normalise(&mut s.data);
                let ys = nearest_taps(s.height, h);
                let xs = nearest_taps(s.width, w);
                // Every value is written below: a recycled buffer needs no clearing.
                let spare = self.spare.lock().ok().and_then(|mut s| s.take());
                let mut out = kernels::fit(spare.unwrap_or_default(), w * h * c);
                out.par_chunks_mut(w * c).enumerate().for_each(|(y, row)| {
                    let line = &s.data[ys[y] * s.width * c..(ys[y] + 1) * s.width * c];
                    for (px, &x) in row.chunks_exact_mut(c).zip(&xs) {
                        px.copy_from_slice(&line[x * c..(x + 1) * c]);
                    }
                });
                (out, normalised)
            }
            OutputResize::Bilinear => {
                let tap = |from: usize, to: usize| {
                    kernels::axis_taps(
                        from,
                        to,
                        to as f32 / from as f32,
                        Coordinates::HalfPixel,
                        Interpolation::Linear,
                    )
                };
                let mut out = kernels::resize(
                    &s.data,
                    c,
                    [s.height, s.width],
                    &tap(s.height, h),
                    &tap(s.width, w),
                    Vec::new(),
                );
                let normalised = normalise(&mut out);
                (out, normalised)
            }
        };
        let (data, normalised) = data;
        self.model.recycle(s.data);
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
}

/// PIL's `NEAREST` source index for each of `to` outputs over `from` inputs.
fn nearest_taps(from: usize, to: usize) -> Vec<usize> {
    let scale = from as f64 / to as f64;
    (0..to)
        .map(|o| (((o as f64 + 0.5) * scale) as usize).min(from - 1))
        .collect()
}

/// Separable resampling weights of PIL's `BILINEAR` filter (a triangle widened by the scale
/// when shrinking): per output, the first input and the normalised weights.
fn triangle_taps(from: usize, to: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = from as f64 / to as f64;
    let filter_scale = scale.max(1.0);
    let support = filter_scale;
    (0..to)
        .map(|o| {
            let center = (o as f64 + 0.5) * scale;
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).clamp(0, from as i64) as usize;
            let mut w: Vec<f64> = (lo..hi.max(lo + 1))
                .map(|x| {
                    let t = ((x as f64 - center + 0.5) / filter_scale).abs();
                    (1.0 - t).max(0.0)
                })
                .collect();
            let sum: f64 = w.iter().sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|v| *v /= sum);
            }
            (lo.min(from - 1), w.into_iter().map(|v| v as f32).collect())
        })
        .collect()
}

/// Resizes an `h × w × c` image with PIL's `BILINEAR` (antialiased) filter.
pub(crate) fn stretch(input: &[f32], from: [usize; 2], to: [usize; 2], c: usize) -> Vec<f32> {
    let xs = triangle_taps(from[1], to[1]);
    let ys = triangle_taps(from[0], to[0]);
    // Horizontal pass: from[0] × to[1].
    let mut mid = vec![0.0f32; from[0] * to[1] * c];
    mid.par_chunks_mut(to[1] * c)
        .enumerate()
        .for_each(|(y, row)| {
            let line = &input[y * from[1] * c..(y + 1) * from[1] * c];
            for (px, (lo, w)) in row.chunks_exact_mut(c).zip(&xs) {
                for (k, &wk) in w.iter().enumerate() {
                    let src = &line[(lo + k).min(from[1] - 1) * c..][..c];
                    px.iter_mut().zip(src).for_each(|(o, &s)| *o += wk * s);
                }
            }
        });
    let mut out = vec![0.0f32; to[0] * to[1] * c];
    let stride = to[1] * c;
    out.par_chunks_mut(stride).enumerate().for_each(|(y, row)| {
        let (lo, w) = &ys[y];
        for (k, &wk) in w.iter().enumerate() {
            let r = (lo + k).min(from[0] - 1);
            let src = &mid[r * stride..(r + 1) * stride];
            row.iter_mut().zip(src).for_each(|(o, &s)| *o += wk * s);
        }
    });
    out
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

    fn recycle(&mut self, probabilities: ProbabilityImage) {
        if let Ok(mut spare) = self.spare.lock() {
            *spare = Some(probabilities.into_vec());
        }
    }

    fn segment(
        &mut self,
        frame: &RgbdFrame,
        _camera: &PinholeCamera,
    ) -> pvmap_semantics::Result<ProbabilityImage> {
        let p = self.probabilities(&frame.rgb);
        match (&self.remap, p) {
            (Some((map, _)), Ok(p)) => map.map_probabilities(&p),
            (_, p) => p.map_err(|e| match e {
                OnnxError::Semantics(s) => s,
                other => SemanticsError::model(self.card.name.clone(), other),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Shrinking a linear ramp by the triangle filter keeps it a ramp (PIL's filter is
    /// symmetric and normalised), and growing a constant image keeps it constant.
    #[test]
    fn stretch_keeps_ramps_and_constants() {
        let from = [4, 12];
        let ramp: Vec<f32> = (0..4 * 12).map(|i| (i % 12) as f32).collect();
        let out = stretch(&ramp, from, [4, 4], 1);
        // Output pixel x covers inputs [3x, 3x + 3): centre 3x + 1 (interior ones exactly).
        for y in 0..4 {
            for x in 1..3 {
                assert!(
                    (out[y * 4 + x] - (3.0 * x as f32 + 1.0)).abs() < 1e-5,
                    "{out:?}"
                );
            }
        }
        let flat = vec![7.0f32; 3 * 5 * 2];
        let grown = stretch(&flat, [3, 5], [7, 11], 2);
        assert!(grown.iter().all(|&v| (v - 7.0).abs() < 1e-5));
    }

    /// Nearest taps pick the source pixel whose cell holds the output pixel's centre.
    #[test]
    fn nearest_taps_follow_pil() {
        assert_eq!(nearest_taps(4, 8), vec![0, 0, 1, 1, 2, 2, 3, 3]);
        assert_eq!(nearest_taps(513, 640)[639], 512);
        assert_eq!(nearest_taps(3, 1), vec![1]);
    }
}
