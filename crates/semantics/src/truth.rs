//! Ground-truth label files as datasets store them, read into a scored label set.
//!
//! Datasets write their classes in one of two ways ([`TruthEncoding`]): pvmap's own ids (0 is
//! void, classes from 1; SUN RGB-D's test `label37_1based.png`), or 0-based classes with 255 as
//! void (NYUv2's `label40_0based.png`, SUN RGB-D's training `semseg-label37`). A file's classes
//! are those of its own label set; where that is not the set being scored (NYU-40 truth for a
//! segmenter that answers in SUN RGB-D's 37 classes) each class goes to the scored class of the
//! same name ([`LabelMap::by_name`]), and classes without one (NYU-40's `otherstructure`,
//! `otherfurniture`, `otherprop` in SUN-37) become void and are counted.
//!
//! ```
//! use pvmap_core::LabelImage;
//! use pvmap_semantics::truth::{decode_ground_truth, TruthEncoding};
//! use pvmap_semantics::LabelSet;
//! // NYUv2 0-based: 0 = wall, 39 = otherprop, 255 = void; scored in SUN RGB-D's 37 classes.
//! let raw = LabelImage::from_vec(3, 1, vec![0, 39, 255])?;
//! let (nyu, sun) = (LabelSet::nyuv2_40(), LabelSet::sun_rgbd_37());
//! let truth = decode_ground_truth(&raw, "label40_0based.png".as_ref(), TruthEncoding::ZeroBased, &nyu, &sun)?;
//! assert_eq!(truth.labels.as_slice(), &[sun.id_of("wall").unwrap(), 0, 0]);
//! assert_eq!(truth.unmatched_pixels, 1); // otherprop has no SUN-37 counterpart
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::Path;

use pvmap_core::LabelImage;

use crate::{LabelMap, LabelSet, Result, SemanticsError};

/// How a label file stores its classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TruthEncoding {
    /// The label set's ids: 0 is void, the classes from 1 (pvmap's label images; SUN RGB-D's
    /// test `label37_1based.png`).
    #[default]
    Ids,
    /// Class `k` (1-based) stored as `k − 1`, 255 as void (NYUv2's `label40_0based.png`, SUN
    /// RGB-D's training `semseg-label37`).
    ZeroBased,
}

impl TruthEncoding {
    /// `ids` (also `1based`) or `0based`.
    pub fn parse(text: &str) -> Option<Self> {
        match text.to_ascii_lowercase().replace(['-', '_'], "").as_str() {
            "ids" | "1based" | "onebased" => Some(Self::Ids),
            "0based" | "zerobased" => Some(Self::ZeroBased),
            _ => None,
        }
    }
}

/// A label file decoded into the scored label set's ids.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Ids of the scored set (its void where the file says void or the class has no
    /// counterpart).
    pub labels: LabelImage,
    /// Pixels whose class has no counterpart in the scored set (now void, so not scored).
    pub unmatched_pixels: u64,
}

/// Reads the label file `path` (8- or 16-bit greyscale PNG) of `file_set`'s classes stored as
/// `encoding`, into `scored`'s ids ([`decode_ground_truth`]).
pub fn read_ground_truth(
    path: &Path,
    encoding: TruthEncoding,
    file_set: &LabelSet,
    scored: &LabelSet,
) -> Result<GroundTruth> {
    let raw = pvmap_core::io::images::read_labels(path)?;
    decode_ground_truth(&raw, path, encoding, file_set, scored)
}

/// Decodes a label image as read from `path` (named in errors): a value that is no class of
/// `file_set` under `encoding` is an error naming the file, the value and the pixel.
pub fn decode_ground_truth(
    raw: &LabelImage,
    path: &Path,
    encoding: TruthEncoding,
    file_set: &LabelSet,
    scored: &LabelSet,
) -> Result<GroundTruth> {
    let classes = file_set.len().saturating_sub(1);
    let file_void = file_set.void().unwrap_or(0);
    let map = (file_set.name() != scored.name()).then(|| LabelMap::by_name(file_set, scored));
    let scored_void = scored.void().unwrap_or(0);
    let width = raw.width().max(1) as usize;
    let mut unmatched = 0u64;
    let mut out = Vec::with_capacity(raw.as_slice().len());
    for (i, &v) in raw.as_slice().iter().enumerate() {
        let id = match encoding {
            TruthEncoding::Ids => v,
            TruthEncoding::ZeroBased if v == 255 => file_void,
            TruthEncoding::ZeroBased => v.saturating_add(1),
        };
        if usize::from(id) > classes {
            let (x, y) = (i % width, i / width);
            let range = match encoding {
                TruthEncoding::Ids => format!("0 (void) to {classes}"),
                TruthEncoding::ZeroBased => {
                    format!("0 to {} or 255 (void)", classes.saturating_sub(1))
                }
            };
            return Err(SemanticsError::GroundTruth {
                path: path.to_path_buf(),
                message: format!(
                    "value {v} at pixel ({x}, {y}) is no class of {} stored {}: expected {range}",
                    file_set.name(),
                    match encoding {
                        TruthEncoding::Ids => "as ids",
                        TruthEncoding::ZeroBased => "0-based",
                    }
                ),
            });
        }
        let mapped = match &map {
            Some(m) => {
                let to = m.map(id);
                if to == scored_void && id != file_void {
                    unmatched += 1;
                }
                to
            }
            None => id,
        };
        out.push(mapped);
    }
    Ok(GroundTruth {
        labels: LabelImage::from_vec(raw.width(), raw.height(), out)?,
        unmatched_pixels: unmatched,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_encoding_decodes_to_the_documented_classes() {
        // Expect: 0-based values k become id k + 1 and 255 void; ids stay; SUN-37 truth scored
        // in NYU-40 keeps every class (SUN-37 is NYU-40's first 37).
        let sun = LabelSet::sun_rgbd_37();
        let nyu = LabelSet::nyuv2_40();
        let raw = LabelImage::from_vec(4, 1, vec![0, 1, 36, 255]).unwrap();
        let zero = decode_ground_truth(
            &raw,
            Path::new("t.png"),
            TruthEncoding::ZeroBased,
            &sun,
            &sun,
        )
        .unwrap();
        assert_eq!(zero.labels.as_slice(), &[1, 2, 37, 0]);
        assert_eq!(zero.unmatched_pixels, 0);
        let raw = LabelImage::from_vec(3, 1, vec![0, 12, 37]).unwrap();
        let ids =
            decode_ground_truth(&raw, Path::new("t.png"), TruthEncoding::Ids, &sun, &nyu).unwrap();
        let names: Vec<&str> = ids
            .labels
            .as_slice()
            .iter()
            .map(|&i| nyu.classes()[usize::from(i)].name.as_str())
            .collect();
        assert_eq!(names, ["void", "counter", "bag"]);
    }

    #[test]
    fn values_outside_the_set_name_the_file_and_pixel() {
        // Expect: 40 is no 0-based NYU-40 class (0..39) and 38 no SUN-37 id; both errors name
        // the file, the value and where it is.
        let nyu = LabelSet::nyuv2_40();
        let raw = LabelImage::from_vec(2, 2, vec![0, 1, 2, 40]).unwrap();
        let err = decode_ground_truth(
            &raw,
            Path::new("a.png"),
            TruthEncoding::ZeroBased,
            &nyu,
            &nyu,
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("a.png") && err.contains("value 40 at pixel (1, 1)"),
            "{err}"
        );
        let sun = LabelSet::sun_rgbd_37();
        let raw = LabelImage::from_vec(1, 1, vec![38]).unwrap();
        let err = decode_ground_truth(&raw, Path::new("b.png"), TruthEncoding::Ids, &sun, &sun)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("b.png") && err.contains("0 (void) to 37"),
            "{err}"
        );
    }

    #[test]
    fn the_real_nyuv2_frame_scored_in_sun37_loses_only_the_other_classes() {
        // Expect: on NYUv2 test frame 433 the pixels left out when scoring in SUN-37 are
        // exactly those of NYU-40 classes 38..40 (0-based 37..39), counted independently.
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data/labels/nyuv2_test_3/000433/label40_0based.png");
        if !path.exists() {
            eprintln!("skipped: {} is not here", path.display());
            return;
        }
        let raw = pvmap_core::io::images::read_labels(&path).unwrap();
        let others = raw
            .as_slice()
            .iter()
            .filter(|&&v| (37..=39).contains(&v))
            .count();
        let truth = read_ground_truth(
            &path,
            TruthEncoding::ZeroBased,
            &LabelSet::nyuv2_40(),
            &LabelSet::sun_rgbd_37(),
        )
        .unwrap();
        assert!(others > 0, "the frame has pixels of the other classes");
        assert_eq!(truth.unmatched_pixels, others as u64);
        assert_eq!(truth.labels.dimensions(), raw.dimensions());
    }
}
