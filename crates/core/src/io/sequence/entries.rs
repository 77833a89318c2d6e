//! What an opened sequence lists: each frame's colour and depth sources (files, or messages of
//! a recording), and the entries left out with why.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::error::Error;
use crate::io::recording::Location;

/// An entry left out under
/// [`SequenceOptions::skip_bad_entries`](super::SequenceOptions::skip_bad_entries).
#[derive(Debug, Clone, PartialEq)]
pub struct SkippedEntry {
    /// The file that holds the entry (a list or ground-truth file), or the missing image when
    /// no list names it.
    pub path: PathBuf,
    /// Its 1-based line, where it has one.
    pub line: Option<usize>,
    /// What was wrong, naming the file.
    pub reason: String,
}

impl SkippedEntry {
    pub(super) fn from_error(error: &Error) -> Self {
        let (path, line) = match error {
            Error::Parse { path, line, .. } | Error::TimestampOrder { path, line, .. } => {
                (path.clone(), Some(*line))
            }
            Error::MissingFile {
                referenced_by: Some((list, line)),
                ..
            } => (list.clone(), Some(*line)),
            Error::MissingFile { path, .. } | Error::Recording { path, .. } => (path.clone(), None),
            _ => (PathBuf::new(), None),
        };
        Self {
            path,
            line,
            reason: error.to_string(),
        }
    }
}

impl fmt::Display for SkippedEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.reason)
    }
}

/// Where one image of a frame is stored.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageSource {
    /// An image file (absolute path).
    File(PathBuf),
    /// A message in the sequence's recording.
    Message(RecordedImage),
}

impl ImageSource {
    /// The image file, or the recording that holds the message.
    pub fn path(&self) -> &Path {
        match self {
            ImageSource::File(path) => path,
            ImageSource::Message(m) => &m.recording,
        }
    }

    /// A short name for the image, unique within its sequence: the file's stem, or the topic
    /// (slashes as `_`) and the message's number, as in `camera_rgb_image_color-000012`.
    pub fn name(&self) -> String {
        match self {
            ImageSource::File(path) => path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            ImageSource::Message(m) => format!(
                "{}-{:06}",
                m.topic.trim_start_matches('/').replace('/', "_"),
                m.index
            ),
        }
    }
}

impl fmt::Display for ImageSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ImageSource::File(path) => write!(f, "{}", path.display()),
            ImageSource::Message(m) => write!(
                f,
                "{} topic {} message {}",
                m.recording.display(),
                m.topic,
                m.index
            ),
        }
    }
}

/// An image message in a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedImage {
    /// The recording file.
    pub recording: PathBuf,
    /// The topic.
    pub topic: String,
    /// The message's 0-based position among the topic's image messages, in time order.
    pub index: usize,
    pub(crate) topic_id: usize,
    pub(crate) location: Location,
}

/// One frame of a sequence, not yet loaded.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEntry {
    /// The frame's timestamp in seconds (the colour image's).
    pub timestamp_s: f64,
    /// Depth image timestamp, where the layout has one.
    pub depth_timestamp_s: Option<f64>,
    /// The colour image.
    pub rgb: ImageSource,
    /// The depth image.
    pub depth: ImageSource,
}
