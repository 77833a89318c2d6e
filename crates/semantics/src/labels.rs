//! Label sets: class names, colours and the void id.
//!
//! Ids are contiguous from 0 and equal the channel index of a [`crate::ProbabilityImage`] over
//! the set. Id 0 of the built-in sets is `void` (unlabelled): metrics ignore it, and a
//! segmenter should give it (near) zero probability.

use std::path::Path;

use crate::error::{Result, SemanticsError};

/// One class of a label set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelClass {
    /// The class id (its index in the set).
    pub id: u16,
    /// Human-readable name (may contain spaces: `floor mat`).
    pub name: String,
    /// Display colour, RGB.
    pub color: [u8; 3],
}

/// An ordered set of classes with an optional void id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelSet {
    name: String,
    classes: Vec<LabelClass>,
    void: Option<u16>,
}

const SUNRGBD_37_TSV: &str = include_str!("../data/sunrgbd_37_classes.tsv");
const NYUV2_40_TSV: &str = include_str!("../data/nyuv2_40_classes.tsv");
const NYUV2_13_TSV: &str = include_str!("../data/nyuv2_13_classes.tsv");
const ADE20K_150_TSV: &str = include_str!("../data/ade20k_150_classes.tsv");

/// The built-in label sets' names, as [`LabelSet::builtin_named`] takes them.
pub const BUILTIN_LABEL_SETS: [&str; 4] = ["sunrgbd37", "nyuv2_40", "nyuv2_13", "ade20k_150"];

/// Names that mark the void class when they are at id 0.
const VOID_NAMES: [&str; 3] = ["void", "unlabeled", "unlabelled"];

impl LabelSet {
    /// A label set from classes whose ids are `0..n` in order.
    pub fn new(
        name: impl Into<String>,
        classes: Vec<LabelClass>,
        void: Option<u16>,
    ) -> Result<Self> {
        let name = name.into();
        for (i, c) in classes.iter().enumerate() {
            if usize::from(c.id) != i {
                return Err(SemanticsError::Shape(format!(
                    "label set {name}: class {:?} has id {} at position {i}; ids must be 0..n in order",
                    c.name, c.id
                )));
            }
        }
        if classes.len() > usize::from(u16::MAX) {
            return Err(SemanticsError::Shape(format!(
                "label set {name} has too many classes"
            )));
        }
        if let Some(v) = void {
            if usize::from(v) >= classes.len() {
                return Err(SemanticsError::Shape(format!(
                    "label set {name}: void id {v} is not a class"
                )));
            }
        }
        Ok(Self {
            name,
            classes,
            void,
        })
    }

    /// Parses a palette TSV: `index<TAB>name<TAB>r<TAB>g<TAB>b` per line, `#` comments. A class
    /// named `void` or `unlabeled` at index 0 becomes the void id.
    pub fn parse_tsv(name: &str, text: &str, path: &Path) -> Result<Self> {
        let mut classes = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim_end_matches('\r');
            if line.trim().is_empty() || line.trim_start().starts_with('#') {
                continue;
            }
            let err = |message: String| SemanticsError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                message,
            };
            let fields: Vec<&str> = line.split('\t').collect();
            let [id, class_name, r, g, b] = fields.as_slice() else {
                return Err(err(format!(
                    "expected 5 tab-separated columns (index name r g b), found {}",
                    fields.len()
                )));
            };
            let id: u16 = id
                .trim()
                .parse()
                .map_err(|_| err(format!("index {id:?} is not an id")))?;
            let channel = |v: &str| -> Result<u8> {
                v.trim()
                    .parse()
                    .map_err(|_| err(format!("colour value {v:?} is not 0-255")))
            };
            classes.push(LabelClass {
                id,
                name: class_name.trim().to_string(),
                color: [channel(r)?, channel(g)?, channel(b)?],
            });
        }
        let void = classes
            .first()
            .filter(|c| VOID_NAMES.contains(&c.name.to_ascii_lowercase().as_str()))
            .map(|c| c.id);
        Self::new(name, classes, void).map_err(|e| SemanticsError::Parse {
            path: path.to_path_buf(),
            line: 0,
            message: e.to_string(),
        })
    }

    /// Reads a palette TSV file; the set is named after the file stem.
    pub fn read_tsv(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| pvmap_core::Error::io(path, e))?;
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        Self::parse_tsv(&name, &text, path)
    }

    fn builtin(name: &str, tsv: &str) -> Self {
        // The built-in tables are fixed at compile time and covered by tests; an error here
        // would be a build defect, so fall back to an empty set rather than panic.
        Self::parse_tsv(name, tsv, Path::new(name)).unwrap_or(Self {
            name: name.to_string(),
            classes: Vec::new(),
            void: None,
        })
    }

    /// SUN RGB-D 37 classes plus void at 0, in the paper's order.
    pub fn sun_rgbd_37() -> Self {
        Self::builtin("sunrgbd37", SUNRGBD_37_TSV)
    }

    /// NYUv2 40 classes plus void at 0.
    pub fn nyuv2_40() -> Self {
        Self::builtin("nyuv2_40", NYUV2_40_TSV)
    }

    /// NYUv2 13 classes plus void at 0.
    pub fn nyuv2_13() -> Self {
        Self::builtin("nyuv2_13", NYUV2_13_TSV)
    }

    /// ADE20K's 150 scene-parsing classes plus void (ADE20K's "other") at 0, in
    /// `objectInfo150` order: the output channels of ADE20K-trained models.
    pub fn ade20k_150() -> Self {
        Self::builtin("ade20k_150", ADE20K_150_TSV)
    }

    /// A built-in set by name ([`BUILTIN_LABEL_SETS`]; `-` and `_` are the same, case is
    /// ignored, so `ade20k-150` and `nyuv2-40` work too).
    pub fn builtin_named(name: &str) -> Option<Self> {
        match name.to_ascii_lowercase().replace('-', "_").as_str() {
            "sunrgbd37" | "sunrgbd_37" | "sun_rgbd_37" => Some(Self::sun_rgbd_37()),
            "nyuv2_40" | "nyu40" | "nyu_40" => Some(Self::nyuv2_40()),
            "nyuv2_13" | "nyu13" | "nyu_13" => Some(Self::nyuv2_13()),
            "ade20k_150" | "ade20k" => Some(Self::ade20k_150()),
            _ => None,
        }
    }

    /// The set's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of ids, void included (= probability channels).
    pub fn len(&self) -> usize {
        self.classes.len()
    }

    /// Whether the set has no classes.
    pub fn is_empty(&self) -> bool {
        self.classes.is_empty()
    }

    /// The classes, by id.
    pub fn classes(&self) -> &[LabelClass] {
        &self.classes
    }

    /// The void id, if the set has one.
    pub fn void(&self) -> Option<u16> {
        self.void
    }

    /// The class with this id.
    pub fn class(&self, id: u16) -> Option<&LabelClass> {
        self.classes.get(usize::from(id))
    }

    /// The id of the class called `name` (case-insensitive).
    pub fn id_of(&self, name: &str) -> Option<u16> {
        self.classes
            .iter()
            .find(|c| c.name.eq_ignore_ascii_case(name))
            .map(|c| c.id)
    }

    /// Writes the set as a palette TSV (readable by [`LabelSet::parse_tsv`]).
    pub fn to_tsv(&self) -> String {
        let mut out = String::from("# index\tclass_name\tr\tg\tb\n");
        for c in &self.classes {
            let [r, g, b] = c.color;
            out.push_str(&format!("{}\t{}\t{r}\t{g}\t{b}\n", c.id, c.name));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The built-in sets have the published sizes and names, void at 0.
    #[test]
    fn builtin_sets() {
        let sun = LabelSet::sun_rgbd_37();
        assert_eq!(sun.len(), 38);
        assert_eq!(sun.void(), Some(0));
        assert_eq!(sun.class(1).unwrap().name, "wall");
        assert_eq!(sun.class(37).unwrap().name, "bag");
        assert_eq!(sun.id_of("floor mat"), Some(20));
        assert_eq!(LabelSet::nyuv2_40().len(), 41);
        let nyu13 = LabelSet::nyuv2_13();
        assert_eq!(nyu13.len(), 14);
        assert_eq!(nyu13.class(13).unwrap().name, "window");
        let ade = LabelSet::ade20k_150();
        assert_eq!(ade.len(), 151);
        assert_eq!(ade.void(), Some(0));
        assert_eq!(ade.id_of("floor"), Some(4));
        assert_eq!(ade.id_of("flag"), Some(150));
    }

    /// ADE20K's names agree with the dataset's own objectInfo150.txt (first name of each row).
    #[test]
    fn ade20k_names_match_object_info() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/data/labels/ade20k_val_3/objectInfo150.txt"
        );
        let Ok(text) = std::fs::read_to_string(path) else {
            eprintln!("skipped: {path} is not here");
            return;
        };
        let ade = LabelSet::ade20k_150();
        let mut rows = 0;
        for line in text.lines().skip(1) {
            let cols: Vec<&str> = line.split('\t').collect();
            let id: u16 = cols[0].trim().parse().unwrap();
            let first = cols[4].split(',').next().unwrap().trim();
            assert_eq!(ade.class(id).unwrap().name, first, "class {id}");
            rows += 1;
        }
        assert_eq!(rows, 150);
    }

    /// Built-in sets are found by any spelling of their names.
    #[test]
    fn builtin_by_name() {
        for name in BUILTIN_LABEL_SETS {
            assert_eq!(LabelSet::builtin_named(name).unwrap().name(), name);
        }
        assert_eq!(LabelSet::builtin_named("ADE20K-150").unwrap().len(), 151);
        assert!(LabelSet::builtin_named("coco").is_none());
    }

    /// TSV write → parse is the identity.
    #[test]
    fn tsv_round_trip() {
        let sun = LabelSet::sun_rgbd_37();
        let back = LabelSet::parse_tsv("sunrgbd37", &sun.to_tsv(), Path::new("x.tsv")).unwrap();
        assert_eq!(back, sun);
    }

    /// Bad lines name the file and line; ids out of order are refused.
    #[test]
    fn tsv_errors() {
        let p = Path::new("p.tsv");
        let e = LabelSet::parse_tsv("x", "0\tvoid\t0\t0\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("p.tsv:1: expected 5"), "{e}");
        let e = LabelSet::parse_tsv("x", "0\tvoid\t0\t0\t300\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.tsv:1: colour value"), "{e}");
        assert!(LabelSet::parse_tsv("x", "1\twall\t0\t0\t0\n", p).is_err());
    }
}
