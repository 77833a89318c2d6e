//! The error type of `pvmap-core`.
//!
//! Every variant that comes from a file names the file, and every variant that comes from a
//! line of text names the line (1-based), so a user can open the file and fix it.

use std::path::{Path, PathBuf};

/// Result alias for `pvmap-core`.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in `pvmap-core`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The operating system refused to read or write a file.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },

    /// A file that a listing or layout refers to does not exist.
    #[error("{path}: file not found{}", referenced_by_suffix(.referenced_by))]
    MissingFile {
        /// The missing file.
        path: PathBuf,
        /// The list file and line that named it, where there is one.
        referenced_by: Option<(PathBuf, usize)>,
    },

    /// A line of a text file could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The text file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with the line.
        message: String,
    },

    /// A file is not in the expected format (as a whole, rather than one bad line).
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },

    /// An image file could not be decoded (truncated, corrupt, or not an image).
    #[error("{path}: cannot decode image: {message}")]
    Decode {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },

    /// A depth image does not have 16-bit single-channel pixels.
    #[error(
        "{path}: a depth image must be a 16-bit greyscale PNG, but this one is {found} \
         (re-export the depth as uint16 with a known depth factor)"
    )]
    DepthNotSixteenBit {
        /// The depth image.
        path: PathBuf,
        /// The pixel format found, in words.
        found: String,
    },

    /// Colour and depth images of one frame differ in size.
    #[error(
        "colour {rgb_path} is {rgb_width}x{rgb_height} but depth {depth_path} is \
         {depth_width}x{depth_height}; colour and depth must be registered at one resolution"
    )]
    SizeMismatch {
        /// The colour image.
        rgb_path: PathBuf,
        /// Colour width in pixels.
        rgb_width: u32,
        /// Colour height in pixels.
        rgb_height: u32,
        /// The depth image.
        depth_path: PathBuf,
        /// Depth width in pixels.
        depth_width: u32,
        /// Depth height in pixels.
        depth_height: u32,
    },

    /// The images of a frame do not have the resolution the camera was calibrated for.
    #[error(
        "{path}: image is {width}x{height} but the camera is {camera_width}x{camera_height}; \
         scale the camera with PinholeCamera::scaled_to or fix camera.toml"
    )]
    CameraSizeMismatch {
        /// The image.
        path: PathBuf,
        /// Image width in pixels.
        width: u32,
        /// Image height in pixels.
        height: u32,
        /// Camera width in pixels.
        camera_width: u32,
        /// Camera height in pixels.
        camera_height: u32,
    },

    /// A sequence holds no frames.
    #[error("{path}: the sequence is empty: {reason}")]
    EmptySequence {
        /// The sequence folder.
        path: PathBuf,
        /// Why no frame was found.
        reason: String,
    },

    /// Timestamps in a list do not increase.
    #[error(
        "{path}:{line}: timestamp {timestamp_s} is not after the previous one {previous_s}; \
         timestamps must increase strictly"
    )]
    TimestampOrder {
        /// The list file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The offending timestamp in seconds.
        timestamp_s: f64,
        /// The timestamp before it in seconds.
        previous_s: f64,
    },

    /// Camera intrinsics are unusable.
    #[error("invalid camera: {0}")]
    InvalidCamera(String),

    /// A folder is not in any sequence layout pvmap reads.
    #[error(
        "{path}: not a sequence pvmap can read (expected a TUM folder with rgb.txt and \
         depth.txt, a Redwood/ICL-NUIM folder with color/ and depth/, or a 3DMatch/7-Scenes \
         seq-NN folder): {reason}"
    )]
    UnknownLayout {
        /// The folder.
        path: PathBuf,
        /// What was looked for and not found.
        reason: String,
    },

    /// An argument given by the caller is out of range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),

    /// A robot recording (ROS 1 bag, MCAP) that cannot be read as an RGB-D sequence: the
    /// container is damaged, a topic is missing or ambiguous, or a message cannot be decoded.
    #[error("{path}: {}{message}", recording_place(.topic, .index))]
    Recording {
        /// The recording file.
        path: PathBuf,
        /// The topic concerned, where there is one.
        topic: Option<String>,
        /// The message's 0-based position in its topic, where one message is concerned.
        index: Option<usize>,
        /// What is wrong, and what to do about it where something can be done.
        message: String,
    },
}

fn recording_place(topic: &Option<String>, index: &Option<usize>) -> String {
    match (topic, index) {
        (Some(topic), Some(index)) => format!("topic {topic}, message {index}: "),
        (Some(topic), None) => format!("topic {topic}: "),
        (None, _) => String::new(),
    }
}

fn referenced_by_suffix(referenced_by: &Option<(PathBuf, usize)>) -> String {
    match referenced_by {
        Some((list, line)) => format!(" (named at {}:{line})", list.display()),
        None => String::new(),
    }
}

impl Error {
    /// Wraps an I/O error with the path it concerns; a missing file becomes [`Error::MissingFile`].
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        let path = path.as_ref().to_path_buf();
        if source.kind() == std::io::ErrorKind::NotFound {
            Error::MissingFile {
                path,
                referenced_by: None,
            }
        } else {
            Error::Io { path, source }
        }
    }

    /// A parse error at `path:line`.
    pub fn parse(path: impl AsRef<Path>, line: usize, message: impl Into<String>) -> Self {
        Error::Parse {
            path: path.as_ref().to_path_buf(),
            line,
            message: message.into(),
        }
    }

    /// A whole-file format error.
    pub fn format(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }
}
