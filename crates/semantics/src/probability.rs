//! Per-pixel class probabilities.

use pvmap_core::{Image, LabelImage};
use rayon::prelude::*;

use crate::error::{Result, SemanticsError};

/// How far a pixel's probabilities may sum from 1.
pub const SUM_TOLERANCE: f32 = 1e-4;

/// Class probabilities for every pixel: `H × W × C` f32, contiguous per pixel (the `C` values
/// of pixel `(x, y)` start at `(y · W + x) · C`), each pixel non-negative and summing to 1.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbabilityImage {
    width: u32,
    height: u32,
    classes: usize,
    data: Vec<f32>,
}

impl ProbabilityImage {
    /// Wraps probabilities; checks the length and [`ProbabilityImage::validate`]s them.
    pub fn new(width: u32, height: u32, classes: usize, data: Vec<f32>) -> Result<Self> {
        let expected = width as usize * height as usize * classes;
        if classes == 0 || data.len() != expected {
            return Err(SemanticsError::Shape(format!(
                "{width}x{height} pixels of {classes} classes need {expected} values, got {}",
                data.len()
            )));
        }
        let image = Self {
            width,
            height,
            classes,
            data,
        };
        image.validate()?;
        Ok(image)
    }

    /// Wraps probabilities the caller has made itself so they hold the contract (e.g. by a
    /// softmax of finite scores): checks the length, not each pixel's sum, which for a
    /// 640×480 image of 151 classes saves a pass over 46 M values. Values from anywhere else
    /// go through [`ProbabilityImage::new`].
    pub fn from_normalised(
        width: u32,
        height: u32,
        classes: usize,
        data: Vec<f32>,
    ) -> Result<Self> {
        let expected = width as usize * height as usize * classes;
        if classes == 0 || data.len() != expected {
            return Err(SemanticsError::Shape(format!(
                "{width}x{height} pixels of {classes} classes need {expected} values, got {}",
                data.len()
            )));
        }
        Ok(Self {
            width,
            height,
            classes,
            data,
        })
    }

    /// A probability image from per-pixel scores (logits, pixel-major), made probabilities in
    /// the same buffer by the shared softmax ([`crate::softmax::softmax_pixels`]); fails on a
    /// length that does not match, or on a score that is not finite.
    ///
    /// ```
    /// use pvmap_semantics::ProbabilityImage;
    /// // One pixel, scores (0, ln 3): probabilities (1/4, 3/4).
    /// let p = ProbabilityImage::from_logits(1, 1, 2, vec![0.0, 3f32.ln()])?;
    /// assert!((p.as_slice()[1] - 0.75).abs() < 1e-6);
    /// assert!(ProbabilityImage::from_logits(1, 1, 2, vec![0.0, f32::NAN]).is_err());
    /// # Ok::<(), pvmap_semantics::SemanticsError>(())
    /// ```
    pub fn from_logits(width: u32, height: u32, classes: usize, data: Vec<f32>) -> Result<Self> {
        let mut image = Self::from_normalised(width, height, classes, data)?;
        if !crate::softmax::softmax_pixels(&mut image.data, classes) {
            return Err(SemanticsError::InvalidProbabilities(
                "the scores are not all finite (NaN or infinite)".into(),
            ));
        }
        Ok(image)
    }

    /// Every pixel uniform over `classes`.
    pub fn uniform(width: u32, height: u32, classes: usize) -> Result<Self> {
        if classes == 0 {
            return Err(SemanticsError::Shape(
                "a probability image needs at least one class".into(),
            ));
        }
        let p = 1.0 / classes as f32;
        Ok(Self {
            width,
            height,
            classes,
            data: vec![p; width as usize * height as usize * classes],
        })
    }

    /// Checks that every value is finite and non-negative and every pixel sums to 1 within
    /// [`SUM_TOLERANCE`]; the error names the first bad pixel.
    pub fn validate(&self) -> Result<()> {
        let ok = |pixel: &[f32]| {
            pixel.iter().all(|p| p.is_finite() && *p >= 0.0)
                && (pixel.iter().sum::<f32>() - 1.0).abs() <= SUM_TOLERANCE
        };
        let Some(i) = self
            .data
            .par_chunks_exact(self.classes)
            .position_first(|pixel| !ok(pixel))
        else {
            return Ok(());
        };
        let pixel = &self.data[i * self.classes..(i + 1) * self.classes];
        let (x, y) = (i % self.width as usize, i / self.width as usize);
        if let Some(bad) = pixel.iter().find(|p| !(p.is_finite() && **p >= 0.0)) {
            return Err(SemanticsError::InvalidProbabilities(format!(
                "pixel ({x}, {y}) has probability {bad}"
            )));
        }
        let sum: f32 = pixel.iter().sum();
        Err(SemanticsError::InvalidProbabilities(format!(
            "pixel ({x}, {y}) sums to {sum}, not 1"
        )))
    }

    /// The values, to reuse their buffer (`H × W × C`, see the type's layout).
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Number of classes (channels).
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// All values, pixel-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The distribution at pixel `(x, y)`, or `None` outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> Option<&[f32]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let start = (y as usize * self.width as usize + x as usize) * self.classes;
        self.data.get(start..start + self.classes)
    }

    fn per_pixel<T>(&self, f: impl Fn(&[f32]) -> T) -> Image<T> {
        let (w, c) = (self.width as usize, self.classes);
        Image::from_fn(self.width, self.height, |x, y| {
            let start = (y as usize * w + x as usize) * c;
            f(&self.data[start..start + c])
        })
    }

    /// The most probable class of every pixel (the lowest id on ties).
    pub fn argmax(&self) -> LabelImage {
        self.per_pixel(|p| {
            let mut best = 0;
            for (i, &v) in p.iter().enumerate() {
                if v > p[best] {
                    best = i;
                }
            }
            best as u16
        })
    }

    /// The most probable class of every pixel of a `width × height` frame this image covers
    /// (a segmenter may answer at its own resolution): the argmax, brought to that size by
    /// Pillow's nearest neighbour, which equals the argmax of the nearest-resized
    /// probabilities ([`ProbabilityImage::resized_nearest`]) without making them.
    pub fn argmax_at(&self, width: u32, height: u32) -> LabelImage {
        let labels = self.argmax();
        if labels.dimensions() == (width, height) {
            labels
        } else {
            labels.resized_nearest(width, height)
        }
    }

    /// The probabilities resized to `width × height` by nearest neighbour (Pillow's indices,
    /// [`pvmap_core::resample::nearest_indices`]): how a frame's pixels read an image at a
    /// segmenter's own resolution. Fails on a zero size.
    pub fn resized_nearest(&self, width: u32, height: u32) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(SemanticsError::Shape(format!(
                "cannot resize {}x{} probabilities to {width}x{height}",
                self.width, self.height
            )));
        }
        let c = self.classes;
        let xs = pvmap_core::resample::nearest_indices(self.width, width);
        let ys = pvmap_core::resample::nearest_indices(self.height, height);
        let line = self.width as usize * c;
        let mut data = vec![0.0f32; width as usize * height as usize * c];
        data.par_chunks_mut(width as usize * c)
            .zip(ys.par_iter())
            .for_each(|(row, &y)| {
                let src = &self.data[y as usize * line..][..line];
                for (px, &x) in row.chunks_exact_mut(c).zip(&xs) {
                    px.copy_from_slice(&src[x as usize * c..][..c]);
                }
            });
        Ok(Self {
            width,
            height,
            classes: c,
            data,
        })
    }

    /// The probability of the most probable class of every pixel.
    pub fn confidence(&self) -> Image<f32> {
        self.per_pixel(|p| p.iter().copied().fold(0.0, f32::max))
    }

    /// The Shannon entropy of every pixel's distribution, in nats.
    pub fn entropy(&self) -> Image<f32> {
        self.per_pixel(|p| {
            -p.iter()
                .filter(|&&v| v > 0.0)
                .map(|&v| v * v.ln())
                .sum::<f32>()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Validation catches bad sums, negatives and NaN, naming the pixel.
    #[test]
    fn validation() {
        assert!(ProbabilityImage::new(1, 1, 2, vec![0.5, 0.5]).is_ok());
        let e = ProbabilityImage::new(2, 1, 2, vec![0.5, 0.5, 0.7, 0.5])
            .unwrap_err()
            .to_string();
        assert!(e.contains("pixel (1, 0) sums to 1.2"), "{e}");
        assert!(ProbabilityImage::new(1, 1, 2, vec![-0.5, 1.5]).is_err());
        assert!(ProbabilityImage::new(1, 1, 2, vec![f32::NAN, 1.0]).is_err());
        assert!(ProbabilityImage::new(1, 1, 2, vec![1.0]).is_err());
    }

    /// argmax, confidence and entropy on hand-computed pixels.
    #[test]
    fn per_pixel_summaries() {
        let p = ProbabilityImage::new(
            2,
            1,
            3,
            vec![0.2, 0.7, 0.1, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0],
        )
        .unwrap();
        assert_eq!(p.argmax().as_slice(), &[1, 0]);
        assert_eq!(p.confidence().as_slice()[0], 0.7);
        let h = p.entropy();
        assert!((h.as_slice()[1] - 3.0f32.ln()).abs() < 1e-6);
        let expected = -(0.2f32 * 0.2f32.ln() + 0.7 * 0.7f32.ln() + 0.1 * 0.1f32.ln());
        assert!((h.as_slice()[0] - expected).abs() < 1e-6);
        assert_eq!(p.pixel(1, 0).unwrap().len(), 3);
        assert!(p.pixel(2, 0).is_none());
    }
}
