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
