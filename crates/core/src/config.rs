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
