//! Helpers for the configuration structs of every pvmap crate.
//!
//! Every component's config is a serde struct with `#[serde(default, deny_unknown_fields)]`:
//! a TOML file names only the knobs it changes, and a misspelt knob is an error naming it.
//! An optional knob (`Option<T>`) is written with [`off`]: `"off"` for `None`, the value for
//! `Some`, so a printed config shows every knob and a knob whose default is on can be turned
//! off in a file.
//!
//! ```
//! #[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
//! struct Config {
//!     #[serde(with = "pvmap_core::config::off")]
//!     window: Option<u32>,
//! }
//! let on: Config = toml::from_str("window = 10").unwrap();
//! let off: Config = toml::from_str("window = \"off\"").unwrap();
//! assert_eq!((on.window, off.window), (Some(10), None));
//! assert_eq!(toml::to_string(&off).unwrap().trim(), "window = \"off\"");
//! ```

/// `Option<T>` as `"off"` or the value (see the module documentation).
pub mod off {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// The word for `None`.
    pub const OFF: &str = "off";

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OffOr<T> {
        Value(T),
        Word(String),
    }

    /// Writes `None` as `"off"`, `Some(v)` as `v`.
    pub fn serialize<T: Serialize, S: Serializer>(
        value: &Option<T>,
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        match value {
            Some(v) => v.serialize(serializer),
            None => serializer.serialize_str(OFF),
        }
    }

    /// Reads `"off"` as `None` and a value as `Some`; any other word is an error naming it.
    pub fn deserialize<'de, T: Deserialize<'de>, D: Deserializer<'de>>(
        deserializer: D,
    ) -> Result<Option<T>, D::Error> {
        match OffOr::<T>::deserialize(deserializer)? {
            OffOr::Value(v) => Ok(Some(v)),
            OffOr::Word(w) if w == OFF => Ok(None),
            OffOr::Word(w) => Err(serde::de::Error::custom(format!(
                "{w:?}: expected a value or \"off\""
            ))),
        }
    }
}

/// A setting out of its range: the knob (its path as a TOML file names it, `depth.max_depth_m`),
/// the value given, and what it must be. Each component checks its own config and names its
/// own fields; a config that holds another as a table prefixes the table's name
/// ([`InvalidSetting::within`]), so the message names the knob as the user's file does.
///
/// ```
/// use pvmap_core::config::InvalidSetting;
/// let e = InvalidSetting::new("depth.max_depth_m", -1.0, "must be positive").within("tracking");
/// assert_eq!(e.to_string(), "tracking.depth.max_depth_m = -1 must be positive");
/// ```
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field} = {value} {requirement}")]
pub struct InvalidSetting {
    /// The knob's path, `table.field`.
    pub field: String,
    /// The value given, as written.
    pub value: String,
    /// What it must be (`must be positive`).
    pub requirement: String,
}

impl InvalidSetting {
    /// `field = value` fails `requirement`.
    pub fn new(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        requirement: impl Into<String>,
    ) -> Self {
        Self {
            field: field.into(),
            value: value.to_string(),
            requirement: requirement.into(),
        }
    }

    /// The same setting seen from the config that holds this one as `table`.
    pub fn within(mut self, table: &str) -> Self {
        self.field = format!("{table}.{}", self.field);
        self
    }
}

/// `Ok` where `value` is finite and positive, else the [`InvalidSetting`] naming `field`.
pub fn positive(field: &str, value: f64) -> Result<(), InvalidSetting> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(InvalidSetting::new(field, value, "must be positive"))
    }
}
