//! OpenCV's ORB behind the [`FeatureExtractor`] trait (cargo feature `opencv`).
//!
//! Needs OpenCV 4 and libclang at build time (Debian: `libopencv-dev clang libclang-dev`).
//! Descriptors are OpenCV's learned rBRIEF pattern, so they must not be mixed with those of
//! [`crate::features::OrbExtractor`] in one map.

use opencv::core::{KeyPoint, Mat, Ptr, Vector};
use opencv::features2d::{ORB_ScoreType, ORB};
use opencv::prelude::*;

use crate::features::{Descriptor, FeatureExtractor, GreyImage, Keypoint, OrbConfig};

/// OpenCV's ORB.
pub struct OpencvOrb {
    orb: Ptr<ORB>,
    scale_factor: f32,
    last_error: Option<String>,
}

impl std::fmt::Debug for OpencvOrb {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpencvOrb")
            .field("scale_factor", &self.scale_factor)
            .finish_non_exhaustive()
    }
}

impl OpencvOrb {
    /// OpenCV's ORB with pvmap's ORB settings (count, levels, scale, FAST threshold).
    pub fn new(config: &OrbConfig) -> opencv::Result<Self> {
        let orb = ORB::create(
            config.features as i32,
            config.scale_factor,
            config.levels as i32,
            31,
            0,
            2,
            ORB_ScoreType::HARRIS_SCORE,
            31,
            i32::from(config.fast_threshold),
        )?;
        Ok(Self {
            orb,
            scale_factor: config.scale_factor,
            last_error: None,
        })
    }

    /// The error of the last extraction that failed, if any (a failed extraction returns no
    /// features, so the frame is reported lost rather than aborting a run).
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

    fn try_extract(
        &mut self,
        image: &GreyImage,
    ) -> opencv::Result<(Vec<Keypoint>, Vec<Descriptor>)> {
        let mat = Mat::new_rows_cols_with_data(
            image.height() as i32,
            image.width() as i32,
            image.as_slice(),
        )?;
        let mut keypoints: Vector<KeyPoint> = Vector::new();
        let mut descriptors = Mat::default();
        self.orb.detect_and_compute(
            &mat,
            &opencv::core::no_array(),
            &mut keypoints,
            &mut descriptors,
            false,
        )?;
        let mut kps = Vec::with_capacity(keypoints.len());
        let mut descs = Vec::with_capacity(keypoints.len());
        for (i, k) in keypoints.iter().enumerate() {
            let row = descriptors.at_row::<u8>(i as i32)?;
            if row.len() < 32 {
                continue;
            }
            let mut d = [0u64; 4];
            for (w, chunk) in d.iter_mut().zip(row.chunks_exact(8)) {
                let mut bytes = [0u8; 8];
                bytes.copy_from_slice(chunk);
                *w = u64::from_le_bytes(bytes);
            }
            let pt = k.pt();
            kps.push(Keypoint {
                x: pt.x,
                y: pt.y,
                octave: k.octave().clamp(0, 255) as u8,
                angle_rad: k.angle().to_radians(),
                response: k.response(),
            });
            descs.push(d);
        }
        Ok((kps, descs))
    }
}

impl FeatureExtractor for OpencvOrb {
    fn extract(&mut self, image: &GreyImage) -> (Vec<Keypoint>, Vec<Descriptor>) {
        match self.try_extract(image) {
            Ok(out) => {
                self.last_error = None;
                out
            }
            Err(e) => {
                self.last_error = Some(e.to_string());
                (Vec::new(), Vec::new())
            }
        }
    }

    fn scale_factor(&self) -> f32 {
        self.scale_factor
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::{match_brute_force, MatchConfig};
    use pvmap_core::rng::Rng;

    /// Smoothed random blocks, shifted right by `shift` pixels.
    fn texture(shift: usize) -> GreyImage {
        let (w, h) = (640usize, 480usize);
        let mut rng = Rng::new(3);
        let block = 6;
        let bw = w / block + 4;
        let values: Vec<u8> = (0..bw * (h / block + 2))
            .map(|_| (rng.uniform() * 255.0) as u8)
            .collect();
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w + 64 - shift), i / w);
                values[(y / block) * bw + x / block]
            })
            .collect();
        GreyImage::from_vec(w as u32, h as u32, data).unwrap()
    }

    /// OpenCV's ORB finds most of the requested 1000 on a rich texture, and its descriptors
    /// match a 5-pixel-shifted copy at positions 5 pixels apart (85 % of cross-checked matches;
    /// the block texture repeats, so some are genuinely ambiguous).
    #[test]
    fn opencv_orb_extracts_and_matches() {
        let mut orb = OpencvOrb::new(&OrbConfig::default()).unwrap();
        let (ka, da) = orb.extract(&texture(0));
        let (kb, db) = orb.extract(&texture(5));
        assert!(ka.len() >= 700, "{}", ka.len());
        let matches = match_brute_force(&da, &db, &MatchConfig::default());
        let good = matches
            .iter()
            .filter(|m| {
                let (a, b) = (&ka[m.query], &kb[m.train]);
                ((b.x - a.x) - 5.0).abs() < 1.5 && (b.y - a.y).abs() < 1.5
            })
            .count();
        assert!(
            good * 100 >= matches.len() * 85 && good >= 300,
            "{good} of {}",
            matches.len()
        );
    }
}
