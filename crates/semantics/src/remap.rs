//! Remapping labels between label sets (NYUv2 40 → 13, SUN RGB-D 37 → NYUv2 13, …).

use pvmap_core::LabelImage;

use crate::error::{Result, SemanticsError};
use crate::labels::LabelSet;
use crate::probability::ProbabilityImage;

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
}
