//! Robot recordings as RGB-D sequences: ROS 1 bags (the `rosbag` crate) and MCAP files (the
//! `mcap` crate), with ROS 1 or ROS 2 (CDR) messages.
//!
//! [`crate::Sequence::open`] on a file reads it here. What is read:
//! - **Images**: `sensor_msgs/Image` (colour rgb8, bgr8, rgba8, bgra8, mono8; depth 16UC1 or
//!   mono16 in millimetres, 32FC1 in metres) and `sensor_msgs/CompressedImage` (JPEG or PNG
//!   colour; image_transport's `compressedDepth` PNG of 16UC1 depth). Each image's time is
//!   its header stamp (the recorder's time where the stamp is zero).
//! - **Topics** are found by message type and encoding: the one colour and the one depth
//!   topic, or the ones [`crate::SequenceOptions::rgb_topic`] and
//!   [`crate::SequenceOptions::depth_topic`] name; several candidates are an error listing
//!   them. Colour and depth are paired by time as in a TUM folder (nearest stamps, within
//!   [`crate::SequenceOptions::max_time_difference_s`]).
//! - **Intrinsics**: the `sensor_msgs/CameraInfo` beside the colour topic (same namespace),
//!   else beside the depth topic, else the only one; `plumb_bob` (and `rational_polynomial`
//!   without its denominator terms) distortion. An explicit camera choice
//!   ([`crate::SequenceOptions::camera`], `--camera`) overrides them.
//! - **Ground truth**: the pose of the colour images' `frame_id` in the root of its `/tf` /
//!   `/tf_static` tree, at each frame's time.
//!
//! Colour and depth are taken to be registered (one camera), as for every folder layout.
//! The file is scanned once when it is opened; each frame's messages are read back from their
//! chunk when the frame is loaded.

use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};

use crate::distortion::BrownConrady;
use crate::error::{Error, Result};
use crate::image::{DepthImage, RgbImage};
use crate::io::sequence::{CameraChoice, SequenceOptions};
use crate::io::sequence::{FrameEntry, ImageSource, RecordedImage, Scan, SequenceLayout};
use crate::io::text::Skips;
use crate::io::tum::{associate, ListEntry};

mod bag;
mod mcap_file;
mod messages;
mod pixels;
mod tf;

pub use mcap_file::MAX_CHUNK_BYTES;
use messages::{Encoding, MessageKind};

/// Raw 16-bit depth units per metre in recordings (ROS's convention: millimetres).
pub const RECORDING_DEPTH_FACTOR: f32 = 1000.0;

/// Where a message sits: its chunk, and its place among the chunk's messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Location {
    chunk: u32,
    ordinal: u32,
}

/// What a scan calls for each message: `(topic, location, record time in s, bytes)`.
pub(crate) type Visit<'a> = dyn FnMut(usize, Location, f64, &[u8]) -> Result<()> + 'a;

/// A topic (ROS 1: all connections of one topic; MCAP: its channel).
#[derive(Debug, Clone)]
pub(crate) struct Topic {
    name: String,
    type_name: String,
    kind: Option<MessageKind>,
    encoding: Option<Encoding>,
}

impl Topic {
    /// The index of topic `name` in `topics`, added with its type and encoding if new (a bag
    /// has a connection per publisher, several of one topic).
    fn register(
        topics: &mut Vec<Topic>,
        name: &str,
        type_name: &str,
        encoding: Option<Encoding>,
    ) -> usize {
        if let Some(i) = topics.iter().position(|t| t.name == name) {
            return i;
        }
        topics.push(Topic {
            name: name.to_string(),
            type_name: type_name.to_string(),
            kind: MessageKind::from_type_name(type_name),
            encoding,
        });
        topics.len() - 1
    }

    /// The topic a container's connection or channel id maps to.
    fn of<K: PartialEq>(table: &[(K, usize)], key: K) -> Option<usize> {
        table.iter().find(|(k, _)| *k == key).map(|&(_, t)| t)
    }
}

enum Backend {
    Bag(bag::Bag),
    Mcap(mcap_file::McapFile),
}

/// An opened recording.
pub(crate) struct Recording {
    path: PathBuf,
    layout: SequenceLayout,
    topics: Vec<Topic>,
    backend: Backend,
}

impl fmt::Debug for Recording {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .field("layout", &self.layout)
            .field("topics", &self.topics)
            .finish_non_exhaustive()
    }
}

/// Whether the file at `path` starts like a ROS 1 bag or an MCAP file (the file is not read
/// beyond its first bytes).
pub fn is_recording(path: &Path) -> Result<bool> {
    Ok(format_of(path)?.is_some())
}

fn format_of(path: &Path) -> Result<Option<SequenceLayout>> {
    let mut start = [0u8; 8];
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut read = 0;
    while read < start.len() {
        match file.read(&mut start[read..]) {
            Ok(0) => break,
            Ok(n) => read += n,
            Err(e) => return Err(Error::io(path, e)),
        }
    }
    Ok(if start[..read].starts_with(b"#ROSBAG") {
        Some(SequenceLayout::RosBag)
    } else if start[..read].starts_with(b"\x89MCAP") {
        Some(SequenceLayout::Mcap)
    } else {
        None
    })
}

fn error(path: &Path, topic: Option<&str>, index: Option<usize>, message: String) -> Error {
    Error::Recording {
        path: path.to_path_buf(),
        topic: topic.map(str::to_string),
        index,
        message,
    }
}

/// An error about the whole file (no topic or message in particular).
fn bad(path: &Path, message: impl Into<String>) -> Error {
    error(path, None, None, message.into())
}

impl Recording {
    /// Opens the recording at `path`: its topics and its index.
    pub(crate) fn open(path: &Path) -> Result<Self> {
        let mut topics = Vec::new();
        let (layout, backend) = match format_of(path)? {
            Some(SequenceLayout::RosBag) => (
                SequenceLayout::RosBag,
                Backend::Bag(bag::Bag::open(path, &mut topics)?),
            ),
            Some(_) => (
                SequenceLayout::Mcap,
                Backend::Mcap(mcap_file::McapFile::open(path, &mut topics)?),
            ),
            None => {
                return Err(error(
                    path,
                    None,
                    None,
                    "neither a ROS 1 bag nor an MCAP file".into(),
                ))
            }
        };
        Ok(Self {
            path: path.to_path_buf(),
            layout,
            topics,
            backend,
        })
    }

    fn for_each(&self, f: &mut Visit<'_>) -> Result<()> {
        match &self.backend {
            Backend::Bag(b) => b.for_each(&self.path, f),
            Backend::Mcap(m) => m.for_each(&self.path, f),
        }
    }

    fn read(&self, location: Location) -> Result<Vec<u8>> {
        match &self.backend {
            Backend::Bag(b) => b.read(&self.path, location),
            Backend::Mcap(m) => m.read(&self.path, location),
        }
    }

    fn pixels(&self, image: &RecordedImage) -> Result<messages::Pixels> {
        let fail =
            |message: String| error(&self.path, Some(&image.topic), Some(image.index), message);
        let topic = self
            .topics
            .get(image.topic_id)
            .ok_or_else(|| fail("the topic is not in this recording".into()))?;
        let (Some(kind), Some(encoding)) = (topic.kind, topic.encoding) else {
            return Err(fail(format!("{} messages cannot be read", topic.type_name)));
        };
        let bytes = self.read(image.location)?;
        messages::pixels(kind, encoding, &bytes).map_err(fail)
    }

    fn image_name(&self, image: &RecordedImage) -> PathBuf {
        PathBuf::from(format!(
            "{} topic {} message {}",
            self.path.display(),
            image.topic,
            image.index
        ))
    }

    /// The colour image of a message.
    pub(crate) fn load_rgb(&self, image: &RecordedImage) -> Result<RgbImage> {
        let pixels = self.pixels(image)?;
        pixels::to_rgb(pixels, &self.image_name(image))
            .map_err(|m| error(&self.path, Some(&image.topic), Some(image.index), m))
    }

    /// The depth image of a message, 16-bit values divided by `depth_factor`.
    pub(crate) fn load_depth(
        &self,
        image: &RecordedImage,
        depth_factor: f32,
    ) -> Result<DepthImage> {
        let pixels = self.pixels(image)?;
        pixels::to_depth(pixels, depth_factor, &self.image_name(image))
            .map_err(|m| error(&self.path, Some(&image.topic), Some(image.index), m))
    }
}

/// One image message found by the scan.
struct Found {
    stamp_s: f64,
    location: Location,
}

/// What the scan learns of an image topic.
struct ImageTopic {
    topic: usize,
    encoding: String,
    frame_id: String,
    size: Option<(u32, u32)>,
    first: Location,
    messages: Vec<Found>,
}

impl ImageTopic {
    /// Whether pvmap decodes this topic's images as colour (or, `depth`, as depth).
    fn readable(&self, depth: bool) -> bool {
        let compressed = self.size.is_none();
        if depth {
            pixels::reads_depth(&self.encoding, compressed)
        } else {
            pixels::reads_color(&self.encoding, compressed)
        }
    }
}

/// The namespace of a topic: everything before its last `/`.
fn namespace(topic: &str) -> &str {
    topic.rsplit_once('/').map_or("", |(ns, _)| ns)
}

/// The topic the caller named, or the only candidate.
fn choose<'a>(
    path: &Path,
    what: &str,
    option: &str,
    named: Option<&str>,
    candidates: &[&'a ImageTopic],
    all: &[ImageTopic],
    topics: &[Topic],
) -> Result<&'a ImageTopic> {
    let list = |set: &mut dyn Iterator<Item = &ImageTopic>| {
        set.map(|t| format!("{} ({})", topics[t.topic].name, t.encoding))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if let Some(name) = named {
        return candidates
            .iter()
            .copied()
            .find(|t| topics[t.topic].name == name)
            .ok_or_else(|| {
                let known = topics.iter().find(|t| t.name == name);
                let message = match known {
                    None => format!(
                        "there is no topic {name}; the image topics are: {}",
                        list(&mut all.iter())
                    ),
                    Some(t) => format!(
                        "topic {name} holds {}, not {what} images pvmap reads ({}); the {what} \
                         topics are: {}",
                        match all.iter().find(|a| topics[a.topic].name == name) {
                            Some(image) => format!("{} images", image.encoding),
                            None => format!("{} messages", t.type_name),
                        },
                        if what == "depth" {
                            pixels::DEPTH_ENCODINGS
                        } else {
                            pixels::COLOR_ENCODINGS
                        },
                        list(&mut candidates.iter().copied())
                    ),
                };
                error(path, None, None, message)
            });
    }
    match candidates {
        [one] => Ok(one),
        [] => Err(error(
            path,
            None,
            None,
            if all.is_empty() {
                format!(
                    "no {what} images: the recording has no sensor_msgs/Image or \
                     CompressedImage messages (its topics: {})",
                    topics
                        .iter()
                        .map(|t| format!("{} ({})", t.name, t.type_name))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            } else {
                format!(
                    "no {what} images among the image topics {} ({what} encodings read: {})",
                    list(&mut all.iter()),
                    if what == "depth" {
                        pixels::DEPTH_ENCODINGS
                    } else {
                        pixels::COLOR_ENCODINGS
                    }
                )
            },
        )),
        several => Err(error(
            path,
            None,
            None,
            format!(
                "{} {what} topics: {}; name one with {option}",
                several.len(),
                list(&mut several.iter().copied())
            ),
        )),
    }
}

/// The camera a `CameraInfo` gives: its intrinsic matrix and distortion.
fn camera_of(
    path: &Path,
    topic: &str,
    info: &messages::CameraInfo,
) -> Result<Option<(nalgebra::Matrix3<f64>, Option<BrownConrady>)>> {
    let k = info.k;
    if k[0] == 0.0 || k[4] == 0.0 {
        // An uncalibrated camera publishes a zero matrix.
        return Ok(None);
    }
    let matrix = nalgebra::Matrix3::from_row_slice(&k);
    let model = info.distortion_model.as_str();
    let d = &info.d;
    let distortion = if d.iter().all(|&c| c == 0.0) {
        None
    } else {
        let supported = match model {
            "plumb_bob" => d.len() == 5,
            "rational_polynomial" => d.len() >= 5 && d[5..].iter().all(|&c| c == 0.0),
            _ => false,
        };
        if !supported {
            return Err(error(
                path,
                Some(topic),
                None,
                format!(
                    "distortion model {model:?} with {} coefficients is not one pvmap reads \
                     (plumb_bob; rational_polynomial without k4–k6); give the camera in a \
                     camera.toml",
                    d.len()
                ),
            ));
        }
        Some(
            BrownConrady::new([d[0], d[1], d[2], d[3], d[4]])
                .map_err(|e| error(path, Some(topic), None, e.to_string()))?,
        )
    };
    Ok(Some((matrix, distortion)))
}

/// A topic's images in time order, one a stamp (a repeated stamp is a bad entry).
fn ordered<'a>(
    path: &Path,
    topics: &[Topic],
    t: &'a ImageTopic,
    skips: &mut Skips<'_>,
) -> Result<Vec<(usize, &'a Found)>> {
    let mut list: Vec<(usize, &Found)> = t.messages.iter().enumerate().collect();
    list.sort_by(|a, b| a.1.stamp_s.total_cmp(&b.1.stamp_s).then(a.0.cmp(&b.0)));
    let mut kept: Vec<(usize, &Found)> = Vec::with_capacity(list.len());
    for (i, found) in list {
        if kept
            .last()
            .is_some_and(|(_, last)| last.stamp_s == found.stamp_s)
        {
            let e = error(
                path,
                Some(&topics[t.topic].name),
                Some(i),
                format!(
                    "stamp {:.6} s repeats the one before; one image a stamp is kept",
                    found.stamp_s
                ),
            );
            skips.skip(e)?;
            continue;
        }
        kept.push((i, found));
    }
    Ok(kept)
}

/// Opens the recording at `path` and finds its frames, camera and ground truth.
pub(super) fn scan(
    path: &Path,
    options: &SequenceOptions,
    skips: &mut Skips<'_>,
) -> Result<(Scan, Recording)> {
    let recording = Recording::open(path)?;
    let topics = &recording.topics;
    let mut images: Vec<Option<ImageTopic>> = (0..topics.len()).map(|_| None).collect();
    let mut infos: Vec<Option<messages::CameraInfo>> = vec![None; topics.len()];
    let mut moving = Vec::new();
    let mut fixed = Vec::new();
    let mut counts = vec![0usize; topics.len()];
    recording.for_each(&mut |topic, location, log_time_s, bytes| {
        let t = &topics[topic];
        let index = counts[topic];
        counts[topic] += 1;
        let (Some(kind), Some(encoding)) = (t.kind, t.encoding) else {
            return Ok(());
        };
        let fail = |m: String| error(path, Some(&t.name), Some(index), m);
        match kind {
            MessageKind::Image | MessageKind::CompressedImage => {
                let summary = messages::image_summary(kind, encoding, bytes).map_err(fail)?;
                let stamp_s = if summary.header.stamp_s > 0.0 {
                    summary.header.stamp_s
                } else {
                    log_time_s
                };
                let entry = images[topic].get_or_insert_with(|| ImageTopic {
                    topic,
                    encoding: summary.encoding.clone(),
                    frame_id: summary.header.frame_id.clone(),
                    size: summary.size,
                    first: location,
                    messages: Vec::new(),
                });
                entry.messages.push(Found { stamp_s, location });
            }
            MessageKind::CameraInfo => {
                if infos[topic].is_none() {
                    infos[topic] = Some(messages::camera_info(encoding, bytes).map_err(fail)?);
                }
            }
            MessageKind::Transforms => {
                let transforms = messages::transforms(encoding, bytes).map_err(fail)?;
                if t.name.trim_start_matches('/') == "tf_static" {
                    fixed.extend(transforms);
                } else {
                    moving.extend(transforms);
                }
            }
        }
        Ok(())
    })?;
    let images: Vec<ImageTopic> = images.into_iter().flatten().collect();
    // Candidates are the topics whose images pvmap decodes; a named topic must be one.
    let depth_candidates: Vec<&ImageTopic> = images.iter().filter(|t| t.readable(true)).collect();
    let color_candidates: Vec<&ImageTopic> = images.iter().filter(|t| t.readable(false)).collect();
    let rgb = choose(
        path,
        "colour",
        "`--rgb-topic` (`SequenceOptions::rgb_topic`)",
        options.rgb_topic.as_deref(),
        &color_candidates,
        &images,
        topics,
    )?;
    let depth = choose(
        path,
        "depth",
        "`--depth-topic` (`SequenceOptions::depth_topic`)",
        options.depth_topic.as_deref(),
        &depth_candidates,
        &images,
        topics,
    )?;

    let rgb_list = ordered(path, topics, rgb, skips)?;
    let depth_list = ordered(path, topics, depth, skips)?;
    let as_list = |list: &[(usize, &Found)]| -> Vec<ListEntry> {
        list.iter()
            .map(|(i, f)| ListEntry {
                timestamp_s: f.stamp_s,
                relative_path: PathBuf::new(),
                line: *i,
            })
            .collect()
    };
    let pairs = associate(
        &as_list(&rgb_list),
        &as_list(&depth_list),
        options.max_time_difference_s,
    );
    let unpaired = rgb_list.len() + depth_list.len() - 2 * pairs.len();
    let source = |t: &ImageTopic, (i, found): (usize, &Found)| {
        ImageSource::Message(RecordedImage {
            recording: path.to_path_buf(),
            topic: topics[t.topic].name.clone(),
            index: i,
            topic_id: t.topic,
            location: found.location,
        })
    };
    let entries: Vec<FrameEntry> = pairs
        .iter()
        .map(|&(i, j)| FrameEntry {
            timestamp_s: rgb_list[i].1.stamp_s,
            depth_timestamp_s: Some(depth_list[j].1.stamp_s),
            rgb: source(rgb, rgb_list[i]),
            depth: source(depth, depth_list[j]),
        })
        .collect();

    // The frames' size: the raw colour images', else the first compressed one decoded.
    let frame_size = match (rgb.size, depth.size) {
        (Some(size), _) => Some(size),
        (None, _) => {
            let first = RecordedImage {
                recording: path.to_path_buf(),
                topic: topics[rgb.topic].name.clone(),
                index: 0,
                topic_id: rgb.topic,
                location: rgb.first,
            };
            Some(recording.load_rgb(&first)?.dimensions())
        }
    };

    // Intrinsics: the CameraInfo beside the colour topic, else beside depth, else the only one.
    let info_topics: Vec<usize> = (0..topics.len()).filter(|&i| infos[i].is_some()).collect();
    let beside = |image: &ImageTopic| {
        info_topics
            .iter()
            .copied()
            .find(|&i| namespace(&topics[i].name) == namespace(&topics[image.topic].name))
    };
    let info_topic = beside(rgb)
        .or_else(|| beside(depth))
        .or_else(|| (info_topics.len() == 1).then(|| info_topics[0]));
    let mut layout_camera = None;
    let mut layout_camera_topic = None;
    let mut layout_distortion = None;
    if let Some(i) = info_topic {
        if let Some(info) = &infos[i] {
            if let Some((k, distortion)) = camera_of(path, &topics[i].name, info)? {
                let info_size = (info.width, info.height);
                let auto = matches!(options.camera, CameraChoice::Auto);
                if auto && frame_size.is_some_and(|s| s != info_size && info_size != (0, 0)) {
                    let (w, h) = frame_size.unwrap_or_default();
                    return Err(error(
                        path,
                        Some(&topics[rgb.topic].name),
                        None,
                        format!(
                            "the colour images are {w}x{h} but {} describes a {}x{} camera; \
                             choose the colour topic that camera sees (`--rgb-topic`), or give \
                             the camera in a camera.toml",
                            topics[i].name, info.width, info.height
                        ),
                    ));
                }
                layout_camera = Some((path.to_path_buf(), k));
                layout_camera_topic = Some(topics[i].name.clone());
                layout_distortion = distortion;
            }
        }
    }

    let tree = tf::TfTree::new(&moving, &fixed);
    let times: Vec<f64> = entries.iter().map(|e| e.timestamp_s).collect();
    let ground_truth = tree.trajectory(&rgb.frame_id, &times);

    let scan = Scan {
        root: path.to_path_buf(),
        layout: recording.layout,
        entries,
        ground_truth,
        layout_camera,
        layout_camera_topic,
        layout_distortion,
        frame_size,
        default_depth_factor: RECORDING_DEPTH_FACTOR,
        timestamps_synthesised: false,
        unpaired,
        rotation_deviation: None,
        color_to_depth: None,
    };
    Ok((scan, recording))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A topic's namespace is what comes before its last slash.
    #[test]
    fn namespaces() {
        assert_eq!(namespace("/camera/rgb/image_color"), "/camera/rgb");
        assert_eq!(namespace("image"), "");
    }

    /// A recording's error names the file, the topic and the message.
    #[test]
    fn errors_name_file_topic_and_message() {
        let e = error(Path::new("r.bag"), Some("/rgb"), Some(3), "bad".into());
        assert_eq!(e.to_string(), "r.bag: topic /rgb, message 3: bad");
    }
}
