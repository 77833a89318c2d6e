//! Remapping labels between label sets (NYUv2 40 → 13, SUN RGB-D 37 → NYUv2 13, …).

use pvmap_core::LabelImage;

use crate::error::{Result, SemanticsError};
use crate::labels::LabelSet;
use crate::probability::ProbabilityImage;

/// ADE20K-150 → NYUv2-40 by name (see [`LabelMap::ade20k_to`]).
const ADE20K_TO_NYU40_TSV: &str = include_str!("../data/ade20k_150_to_nyuv2_40.tsv");

/// A table from the ids of one label set to the ids of another.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelMap {
    table: Vec<u16>,
    target_classes: usize,
}

/// NYUv2 40 → 13 classes, as used by SemanticFusion and SceneNet (index: NYU40 id, value:
/// NYU13 id; 0 void). NYU13 order: bed, books, ceiling, chair, floor, furniture, objects,
/// picture, sofa, table, tv, wall, window.
const NYU40_TO_NYU13: [u16; 41] = [
    0, 12, 5, 6, 1, 4, 9, 10, 12, 13, 6, 8, 6, 13, 10, 6, 13, 6, 7, 7, 5, 7, 3, 2, 6, 11, 7, 7, 7,
    7, 7, 7, 6, 7, 7, 7, 7, 7, 7, 6, 7,
];

impl LabelMap {
    /// A map from a table; every value must be a target id.
    pub fn new(table: Vec<u16>, target_classes: usize) -> Result<Self> {
        if let Some(bad) = table.iter().find(|&&t| usize::from(t) >= target_classes) {
            return Err(SemanticsError::Shape(format!(
                "label map target {bad} is outside the {target_classes} target classes"
            )));
        }
        Ok(Self {
            table,
            target_classes,
        })
    }

    /// NYUv2 40 (plus void) → NYUv2 13 (plus void).
    pub fn nyu40_to_nyu13() -> Self {
        Self {
            table: NYU40_TO_NYU13.to_vec(),
            target_classes: 14,
        }
    }

    /// SUN RGB-D 37 → NYUv2 13: the SUN RGB-D classes are the first 37 of NYUv2 40.
    pub fn sun37_to_nyu13() -> Self {
        Self {
            table: NYU40_TO_NYU13[..38].to_vec(),
            target_classes: 14,
        }
    }

    /// A map by class name: each source class goes to the target class of the same name
    /// (case-insensitive), else to the target's void (or 0).
    pub fn by_name(source: &LabelSet, target: &LabelSet) -> Self {
        let fallback = target.void().unwrap_or(0);
        Self {
            table: source
                .classes()
                .iter()
                .map(|c| target.id_of(&c.name).unwrap_or(fallback))
                .collect(),
            target_classes: target.len(),
        }
    }

    /// ADE20K-150 → `target` (NYUv2 40, NYUv2 13 or SUN RGB-D 37, or any set with NYU-40's
    /// names) by the documented name table `data/ade20k_150_to_nyuv2_40.tsv`: indoor classes to
    /// their NYU-40 counterpart (`windowpane` → `window`, `countertop` and `kitchen island` →
    /// `counter`, `rug` → `floor mat`, …), then on to 13 classes by NYU's own grouping; ADE20K
    /// classes with no counterpart (sky, road, car, …) go to void.
    pub fn ade20k_to(target: &LabelSet) -> Result<Self> {
        let ade = LabelSet::ade20k_150();
        let nyu40 = LabelSet::nyuv2_40();
        let mut to_nyu40 = vec![0u16; ade.len()];
        let path = std::path::Path::new("data/ade20k_150_to_nyuv2_40.tsv");
        for (i, line) in ADE20K_TO_NYU40_TSV.lines().enumerate() {
            if line.trim().is_empty() || line.starts_with('#') {
                continue;
            }
            let err = |message: String| SemanticsError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                message,
            };
            let (from, to) = line
                .split_once('\t')
                .ok_or_else(|| err("expected two tab-separated names".into()))?;
            let a = ade
                .id_of(from)
                .ok_or_else(|| err(format!("{from:?} is not an ADE20K class")))?;
            let n = nyu40
                .id_of(to)
                .ok_or_else(|| err(format!("{to:?} is not a NYUv2-40 class")))?;
            to_nyu40[usize::from(a)] = n;
        }
        let fallback = target.void().unwrap_or(0);
        let table = if target.name() == LabelSet::nyuv2_13().name() {
            let m = Self::nyu40_to_nyu13();
            to_nyu40.iter().map(|&n| m.map(n)).collect()
        } else {
            to_nyu40
                .iter()
                .map(|&n| {
                    nyu40
                        .class(n)
                        .and_then(|c| target.id_of(&c.name))
                        .filter(|_| n != 0)
                        .unwrap_or(fallback)
                })
                .collect()
        };
        Self::new(table, target.len())
    }

    /// The target id of a source id (void for ids outside the table).
    pub fn map(&self, source: u16) -> u16 {
        self.table.get(usize::from(source)).copied().unwrap_or(0)
    }

    /// Remaps a label image.
    pub fn map_image(&self, labels: &LabelImage) -> LabelImage {
        let (w, h) = labels.dimensions();
        let data = labels.as_slice();
        LabelImage::from_fn(w, h, |x, y| self.map(data[(y * w + x) as usize]))
    }

    /// Remaps probabilities: each target class receives the sum of its source classes.
    pub fn map_probabilities(&self, p: &ProbabilityImage) -> Result<ProbabilityImage> {
        if p.classes() != self.table.len() {
            return Err(SemanticsError::Shape(format!(
                "probabilities have {} classes but the map's source has {}",
                p.classes(),
                self.table.len()
            )));
        }
        let mut out = Vec::with_capacity(p.as_slice().len() / p.classes() * self.target_classes);
        for pixel in p.as_slice().chunks_exact(p.classes()) {
            let start = out.len();
            out.resize(start + self.target_classes, 0.0);
            for (s, &v) in pixel.iter().enumerate() {
                out[start + usize::from(self.table[s])] += v;
            }
        }
        ProbabilityImage::new(p.width(), p.height(), self.target_classes, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tables send classes to the NYU13 classes their names say.
    #[test]
    fn tables_follow_names() {
        let nyu40 = LabelSet::nyuv2_40();
        let nyu13 = LabelSet::nyuv2_13();
        let m = LabelMap::nyu40_to_nyu13();
        let to = |name: &str| {
            nyu13
                .class(m.map(nyu40.id_of(name).unwrap()))
                .unwrap()
                .name
                .clone()
        };
        assert_eq!(to("chair"), "chair");
        assert_eq!(to("desk"), "table");
        assert_eq!(to("bookshelf"), "furniture");
        assert_eq!(to("television"), "tv");
        assert_eq!(to("floor mat"), "floor");
        assert_eq!(to("blinds"), "window");
        let sun = LabelSet::sun_rgbd_37();
        let s = LabelMap::sun37_to_nyu13();
        assert_eq!(
            nyu13.class(s.map(sun.id_of("sofa").unwrap())).unwrap().name,
            "sofa"
        );
        // Every class of the same name maps to itself by name.
        let by_name = LabelMap::by_name(&sun, &nyu40);
        assert_eq!(
            by_name.map(sun.id_of("lamp").unwrap()),
            nyu40.id_of("lamp").unwrap()
        );
    }

    /// Remapped probabilities still sum to one per pixel.
    #[test]
    fn probabilities_sum_into_targets() {
        let m = LabelMap::new(vec![0, 1, 1], 2).unwrap();
        let p = ProbabilityImage::new(1, 1, 3, vec![0.2, 0.3, 0.5]).unwrap();
        let q = m.map_probabilities(&p).unwrap();
        assert_eq!(q.as_slice(), &[0.2, 0.8]);
        assert!(LabelMap::new(vec![3], 2).is_err());
    }

    /// ADE20K's kitchen classes land where a NYU or SUN RGB-D user looks for them; outdoor
    /// classes go to void; every row of the table names real classes.
    #[test]
    fn ade20k_remaps_by_name() {
        let ade = LabelSet::ade20k_150();
        for target in [
            LabelSet::nyuv2_40(),
            LabelSet::nyuv2_13(),
            LabelSet::sun_rgbd_37(),
        ] {
            let m = LabelMap::ade20k_to(&target).unwrap();
            let to = |name: &str| {
                target
                    .class(m.map(ade.id_of(name).unwrap()))
                    .unwrap()
                    .name
                    .clone()
            };
            assert_eq!(to("wall"), "wall");
            assert_eq!(to("sky"), "void");
            assert_eq!(m.map(0), 0);
            if target.name() == "nyuv2_13" {
                assert_eq!(to("countertop"), "furniture");
                assert_eq!(to("windowpane"), "window");
                assert_eq!(to("coffee table"), "table");
                assert_eq!(to("monitor"), "tv");
            } else {
                assert_eq!(to("countertop"), "counter");
                assert_eq!(to("kitchen island"), "counter");
                assert_eq!(to("windowpane"), "window");
                assert_eq!(to("rug"), "floor mat");
                assert_eq!(to("swivel chair"), "chair");
            }
        }
        let sun = LabelSet::sun_rgbd_37();
        let m = LabelMap::ade20k_to(&sun).unwrap();
        assert_eq!(
            m.map(ade.id_of("plant").unwrap()),
            0,
            "otherprop is not a SUN RGB-D class"
        );
    }
}
