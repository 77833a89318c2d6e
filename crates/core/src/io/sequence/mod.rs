//! RGB-D sequences on disk, in the layouts users have, read lazily frame by frame.
//!
//! | layout | recognised by | timestamps | depth factor | ground truth |
//! |---|---|---|---|---|
//! | TUM RGB-D | `rgb.txt` + `depth.txt` | from the lists | 5000 | `groundtruth.txt` |
//! | Redwood / ICL-NUIM | `color/` + `depth/` | synthesised at the frame rate | 1000 | `trajectory.log`, or `pose.txt` (`tx ty tz qx qy qz qw` a line) |
//! | 3DMatch / 7-Scenes | `frame-NNNNNN.color.{png,jpg}`, flat or in `seq-NN/` | synthesised | 1000 | `frame-NNNNNN.pose.txt` |
//! | ScanNet (exported) | `color/` + `depth/` + `intrinsic/` (or `pose/`) | synthesised | 1000 | `pose/N.txt` (`-inf`: none for that frame) |
//! | ROS 1 bag | a file starting `#ROSBAG V2.0` | the images' header stamps | 1000 (16UC1), metres (32FC1) | `/tf` + `/tf_static` |
//! | MCAP (ROS 2, or ROS 1 messages) | a file starting with the MCAP magic | the images' header stamps | 1000 (16UC1), metres (32FC1) | `/tf` + `/tf_static` |
//!
//! Recordings are read by [`crate::io::recording`], which says how topics are found and what
//! message encodings are read.
//!
//! Colour may be PNG or JPEG in every layout. ScanNet's colour (1296×968) and depth (640×480)
//! cameras differ: colour is resampled into the depth camera when a frame is loaded
//! ([`crate::io::color_to_depth`]), and the sequence's camera is the depth camera.
//!
//! Ground-truth rotation matrices (3DMatch / 7-Scenes, ScanNet, Redwood `.log`) off a rotation
//! by less than [`crate::se3::ROTATION_MATRIX_TOLERANCE`] are replaced by the nearest rotation;
//! [`Sequence::ground_truth_rotation_deviation`] reports the largest deviation seen. A TUM
//! ground truth that repeats a timestamp keeps the first pose
//! ([`Trajectory::repeated_timestamps_dropped`]).
//!
//! A camera with lens distortion (coefficients in `camera.toml`, or the TUM freiburg1 and
//! freiburg2 presets) has its frames undistorted when they are loaded
//! ([`crate::distortion::UndistortionMap`]); [`Sequence::camera`] is then the ideal camera.
//!
//! Intrinsics come from, in order: the caller's explicit choice, a `camera.toml` beside the
//! sequence, the layout's own file (3DMatch `camera-intrinsics.txt`), a TUM preset named by the
//! sequence (`…freiburg1…`), and finally the PrimeSense default. A `camera.toml` may also set
//! the depth factor.
//!
//! By default a bad entry is an error naming its file and line. With
//! [`SequenceOptions::skip_bad_entries`] a list line that does not parse, a timestamp that is
//! not after the last one kept (duplicated, or going backwards), a ground-truth line that does
//! not parse and an image a list names but that does not exist are left out instead, each
//! recorded in [`Sequence::skipped_entries`]; the frames that remain are read as usual.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::camera::{CameraPreset, PinholeCamera};
use crate::distortion::{BrownConrady, UndistortionMap};
use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use crate::image::{DepthImage, RgbImage};
use crate::io::camera_file::{CameraFile, CAMERA_FILE_NAME};
use crate::io::color_to_depth::ColorToDepth;
use crate::io::images::{read_depth, read_rgb};
use crate::io::recording::{self, Recording};
use crate::io::text::Skips;
use crate::se3::Se3;
use crate::trajectory::Trajectory;

mod entries;
mod files;
mod options;
mod redwood;
mod scannet;
mod threedmatch;
mod tum;

pub use entries::{FrameEntry, ImageSource, RecordedImage, SkippedEntry};
pub(crate) use files::{
    check_exists, frame_number, numbered_images, per_frame_trajectory, read_matrix,
};
pub use options::{CameraChoice, CameraSource, SequenceLayout, SequenceOptions};

/// Raw depth units per metre in the Redwood and 3DMatch layouts (millimetres).
pub const MILLIMETRE_DEPTH_FACTOR: f32 = 1000.0;
/// Frame rate assumed for layouts that store no timestamps, in Hz (Kinect-class sensors).
pub const DEFAULT_FRAME_RATE_HZ: f64 = 30.0;

/// An opened sequence: its frame list, camera, depth factor and ground truth. Frames are
/// loaded on demand by [`Sequence::load_frame`] or [`Sequence::frames`].
#[derive(Debug, Clone)]
pub struct Sequence {
    root: PathBuf,
    layout: SequenceLayout,
    camera: PinholeCamera,
    camera_source: CameraSource,
    depth_factor: f32,
    entries: Vec<FrameEntry>,
    ground_truth: Option<Trajectory>,
    timestamps_synthesised: bool,
    unpaired: usize,
    skipped: Vec<SkippedEntry>,
    rotation_deviation: Option<f64>,
    color_to_depth: Option<ColorToDepth>,
    distortion: Option<BrownConrady>,
    undistortion: Option<Arc<UndistortionMap>>,
    recording: Option<Arc<Recording>>,
}

/// What a layout scanner finds before the camera is resolved.
pub(super) struct Scan {
    pub(super) root: PathBuf,
    pub(super) layout: SequenceLayout,
    pub(super) entries: Vec<FrameEntry>,
    pub(super) ground_truth: Option<Trajectory>,
    pub(super) layout_camera: Option<(PathBuf, nalgebra::Matrix3<f64>)>,
    /// The recording topic the layout camera came from.
    pub(super) layout_camera_topic: Option<String>,
    /// The lens distortion the layout's camera has (a recording's `CameraInfo`).
    pub(super) layout_distortion: Option<BrownConrady>,
    /// The frames' size where the layout knows it without an image file (recordings).
    pub(super) frame_size: Option<(u32, u32)>,
    pub(super) default_depth_factor: f32,
    pub(super) timestamps_synthesised: bool,
    pub(super) unpaired: usize,
    /// Largest deviation of a ground-truth rotation matrix from a rotation.
    pub(super) rotation_deviation: Option<f64>,
    /// Colour is resampled into the depth camera (the camera is then the depth camera, at the
    /// depth images' size).
    pub(super) color_to_depth: Option<ColorToDepth>,
}

impl Sequence {
    /// Opens the sequence at `path`, recognising its layout.
    ///
    /// Checks that every listed image exists (naming the list and line of a missing one), that
    /// timestamps increase, and that the sequence is not empty. Images are not decoded. With
    /// [`SequenceOptions::skip_bad_entries`] bad entries are left out and recorded instead.
    pub fn open(path: impl AsRef<Path>, options: &SequenceOptions) -> Result<Self> {
        let path = path.as_ref();
        if !(options.frame_rate_hz.is_finite() && options.frame_rate_hz > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "frame rate must be positive, got {}",
                options.frame_rate_hz
            )));
        }
        let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
        let mut recording = None;
        let mut sink = Vec::new();
        let mut skips = Skips(options.skip_bad_entries.then_some(&mut sink));
        let scan = if meta.is_dir() {
            detect(path).and_then(|(layout, dir)| scan(layout, &dir, options, &mut skips))
        } else if recording::is_recording(path)? {
            recording::scan(path, options, &mut skips).map(|(scan, opened)| {
                recording = Some(Arc::new(opened));
                scan
            })
        } else {
            return Err(Error::UnknownLayout {
                path: path.to_path_buf(),
                reason: "it is a file, but neither a ROS 1 bag nor an MCAP file".into(),
            });
        };
        let skipped: Vec<SkippedEntry> = sink.iter().map(SkippedEntry::from_error).collect();
        let first_skipped = skipped.first().cloned();
        let count = skipped.len();
        scan.and_then(|scan| Self::from_scan(scan, options, skipped))
            .map(|sequence| Self {
                recording,
                ..sequence
            })
            .map_err(|e| match (e, first_skipped) {
                // Nothing left after leaving bad entries out: say what was left out.
                (Error::EmptySequence { path, reason }, Some(first)) => Error::EmptySequence {
                    path,
                    reason: format!(
                        "{reason} ({count} entries were left out as bad; the first: {first})"
                    ),
                },
                (e, _) => e,
            })
    }

    fn from_scan(
        scan: Scan,
        options: &SequenceOptions,
        skipped: Vec<SkippedEntry>,
    ) -> Result<Self> {
        let Some(first) = scan.entries.first() else {
            return Err(Error::EmptySequence {
                path: scan.root,
                reason: if scan.unpaired > 0 {
                    format!(
                        "{} images but no colour–depth pair within {} s",
                        scan.unpaired, options.max_time_difference_s
                    )
                } else {
                    "no frames are listed".into()
                },
            });
        };
        let camera_file_path = scan.root.join(CAMERA_FILE_NAME);
        let beside = if camera_file_path.is_file() {
            Some(CameraFile::read(&camera_file_path)?)
        } else {
            None
        };
        // The camera file that is used, for its `[color]` table.
        let used_file = match &options.camera {
            CameraChoice::File(path) => Some((CameraFile::read(path)?, path.clone())),
            CameraChoice::Auto => beside.map(|f| (f, camera_file_path.clone())),
            _ => None,
        };
        let file_color = used_file
            .as_ref()
            .and_then(|(f, path)| f.color.map(|c| (c, path.clone())));
        // The frames' size: the colour images', or the depth camera's where colour is resampled.
        let sized_by = if scan.color_to_depth.is_some() || file_color.is_some() {
            first.depth.path()
        } else {
            first.rgb.path()
        };
        let sized_by = sized_by.to_path_buf();
        let (width, height) = match scan.frame_size {
            Some(size) => size,
            None => image::image_dimensions(&sized_by).map_err(|e| Error::Decode {
                path: sized_by.clone(),
                message: e.to_string(),
            })?,
        };

        let name = scan
            .root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();

        let mut file_depth_factor = beside.and_then(|f| f.depth_factor);
        let mut distortion = None;
        let (camera, camera_source, scalable) = match &options.camera {
            CameraChoice::Camera(c) => (*c, CameraSource::Explicit, false),
            CameraChoice::Preset(p) => {
                distortion = p.distortion();
                (p.camera(), CameraSource::ChosenPreset(*p), true)
            }
            CameraChoice::File(path) => {
                let file = CameraFile::read(path)?;
                file_depth_factor = file.depth_factor.or(file_depth_factor);
                distortion = file.distortion()?;
                (
                    file.camera()?,
                    CameraSource::CameraFile(path.clone()),
                    false,
                )
            }
            CameraChoice::Auto => {
                if let Some(file) = beside {
                    distortion = file.distortion()?;
                    (
                        file.camera()?,
                        CameraSource::CameraFile(camera_file_path),
                        false,
                    )
                } else if let Some((path, k)) = &scan.layout_camera {
                    distortion = scan.layout_distortion;
                    let camera = PinholeCamera::new(
                        k[(0, 0)],
                        k[(1, 1)],
                        k[(0, 2)],
                        k[(1, 2)],
                        width,
                        height,
                    )
                    .map_err(|e| Error::format(path, e.to_string()))?;
                    let source = match &scan.layout_camera_topic {
                        Some(topic) => CameraSource::Recording {
                            path: path.clone(),
                            topic: topic.clone(),
                        },
                        None => CameraSource::LayoutFile(path.clone()),
                    };
                    (camera, source, false)
                } else if let Some(p) = CameraPreset::from_sequence_name(&name) {
                    distortion = p.distortion();
                    (p.camera(), CameraSource::PresetFromName(p), true)
                } else {
                    (
                        CameraPreset::PrimeSense.camera(),
                        CameraSource::Default,
                        true,
                    )
                }
            }
        };
        camera.validate()?;
        let camera = if (camera.width, camera.height) == (width, height) {
            camera
        } else if scalable {
            // A preset describes the sensor, not the resolution a user resized to.
            camera.scaled_to(width, height)?
        } else {
            return Err(Error::CameraSizeMismatch {
                path: sized_by,
                width,
                height,
                camera_width: camera.width,
                camera_height: camera.height,
            });
        };
        let undistortion = distortion
            .as_ref()
            .map(|d| Arc::new(UndistortionMap::new(&camera, d)));
        // A camera file's `[color]` table replaces what the layout says about colour.
        let color_to_depth = match &file_color {
            Some((color, path)) => Some(color.resampling(&camera, path)?),
            None => scan.color_to_depth,
        };
        let depth_factor = options
            .depth_factor
            .or(file_depth_factor)
            .unwrap_or(scan.default_depth_factor);
        if !(depth_factor.is_finite() && depth_factor > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "depth factor must be finite and positive, got {depth_factor}"
            )));
        }
        Ok(Self {
            root: scan.root,
            layout: scan.layout,
            camera,
            camera_source,
            depth_factor,
            entries: scan.entries,
            ground_truth: scan.ground_truth,
            timestamps_synthesised: scan.timestamps_synthesised,
            unpaired: scan.unpaired,
            skipped,
            rotation_deviation: scan.rotation_deviation,
            color_to_depth,
            distortion,
            undistortion,
            recording: None,
        })
    }

    /// The largest deviation from a rotation of a ground-truth rotation matrix read (the
    /// larger of the largest entry of `|RᵀR − I|` and `|det R − 1|`), for layouts that store
    /// matrices; each was replaced by its nearest rotation.
    pub fn ground_truth_rotation_deviation(&self) -> Option<f64> {
        self.rotation_deviation
    }

    /// The lens distortion frames are undistorted by when loaded, if the camera has any.
    pub fn distortion(&self) -> Option<&BrownConrady> {
        self.distortion.as_ref()
    }

    /// Where colour is resampled into the depth camera when a frame is loaded (ScanNet).
    pub fn color_to_depth(&self) -> Option<&ColorToDepth> {
        self.color_to_depth.as_ref()
    }

    /// Entries left out under [`SequenceOptions::skip_bad_entries`], in the order met.
    pub fn skipped_entries(&self) -> &[SkippedEntry] {
        &self.skipped
    }

    /// The sequence folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The layout it was read in.
    pub fn layout(&self) -> SequenceLayout {
        self.layout
    }

    /// The intrinsics, at the images' resolution.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Where the intrinsics came from.
    pub fn camera_source(&self) -> &CameraSource {
        &self.camera_source
    }

    /// Raw depth units per metre.
    pub fn depth_factor(&self) -> f32 {
        self.depth_factor
    }

    /// The frames, in time order.
    pub fn entries(&self) -> &[FrameEntry] {
        &self.entries
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether there are no frames (never true for an opened sequence).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Ground-truth camera poses, if the sequence has them.
    pub fn ground_truth(&self) -> Option<&Trajectory> {
        self.ground_truth.as_ref()
    }

    /// Whether the timestamps were synthesised from the frame rate (the layout has none).
    pub fn timestamps_synthesised(&self) -> bool {
        self.timestamps_synthesised
    }

    /// Images that found no partner (TUM: colour or depth without a match in time).
    pub fn unpaired_images(&self) -> usize {
        self.unpaired
    }

    /// Time from the first to the last frame, in seconds.
    pub fn duration_s(&self) -> f64 {
        match (self.entries.first(), self.entries.last()) {
            (Some(a), Some(b)) => b.timestamp_s - a.timestamp_s,
            _ => 0.0,
        }
    }

    /// The median frame rate in Hz (from the median time between frames), if there are two
    /// frames or more.
    pub fn frame_rate_hz(&self) -> Option<f64> {
        let mut gaps: Vec<f64> = self
            .entries
            .windows(2)
            .map(|w| w[1].timestamp_s - w[0].timestamp_s)
            .collect();
        if gaps.is_empty() {
            return None;
        }
        gaps.sort_by(f64::total_cmp);
        let median = gaps[gaps.len() / 2];
        (median > 0.0).then(|| 1.0 / median)
    }

    /// Loads and decodes frame `index`. Colour and depth must have the same size (after colour
    /// is resampled into the depth camera, where the layout needs it), and the size of the
    /// camera; a distorted frame is undistorted.
    pub fn load_frame(&self, index: usize) -> Result<RgbdFrame> {
        let entry = self.entries.get(index).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "frame {index} does not exist: the sequence has {} frames",
                self.entries.len()
            ))
        })?;
        let (rgb, depth_m) = rayon::join(
            || self.load_rgb(&entry.rgb),
            || self.load_depth(&entry.depth),
        );
        let (rgb, depth_m) = (rgb?, depth_m?);
        let rgb = match &self.color_to_depth {
            Some(resample) => resample.resample(&rgb, &depth_m, entry.rgb.path())?,
            None => rgb,
        };
        if rgb.dimensions() != depth_m.dimensions() {
            return Err(Error::SizeMismatch {
                rgb_path: PathBuf::from(entry.rgb.to_string()),
                rgb_width: rgb.width(),
                rgb_height: rgb.height(),
                depth_path: PathBuf::from(entry.depth.to_string()),
                depth_width: depth_m.width(),
                depth_height: depth_m.height(),
            });
        }
        if rgb.dimensions() != (self.camera.width, self.camera.height) {
            return Err(Error::CameraSizeMismatch {
                path: PathBuf::from(entry.rgb.to_string()),
                width: rgb.width(),
                height: rgb.height(),
                camera_width: self.camera.width,
                camera_height: self.camera.height,
            });
        }
        match &self.undistortion {
            Some(map) => {
                let (rgb, depth_m) =
                    rayon::join(|| map.undistort_rgb(&rgb), || map.undistort_depth(&depth_m));
                RgbdFrame::new(entry.timestamp_s, rgb?, depth_m?)
            }
            None => RgbdFrame::new(entry.timestamp_s, rgb, depth_m),
        }
    }

    fn load_rgb(&self, source: &ImageSource) -> Result<RgbImage> {
        match (source, &self.recording) {
            (ImageSource::File(path), _) => read_rgb(path),
            (ImageSource::Message(m), Some(recording)) => recording.load_rgb(m),
            (ImageSource::Message(m), None) => Err(Error::InvalidArgument(format!(
                "{} is a recorded image but the sequence has no recording",
                m.topic
            ))),
        }
    }

    fn load_depth(&self, source: &ImageSource) -> Result<DepthImage> {
        match (source, &self.recording) {
            (ImageSource::File(path), _) => read_depth(path, self.depth_factor),
            (ImageSource::Message(m), Some(recording)) => {
                recording.load_depth(m, self.depth_factor)
            }
            (ImageSource::Message(m), None) => Err(Error::InvalidArgument(format!(
                "{} is a recorded image but the sequence has no recording",
                m.topic
            ))),
        }
    }

    /// The frames in order, each loaded when the iterator reaches it.
    pub fn frames(&self) -> impl ExactSizeIterator<Item = Result<RgbdFrame>> + '_ {
        (0..self.entries.len()).map(|i| self.load_frame(i))
    }

    /// The ground-truth pose of frame `index`: interpolated (TUM, ground truth at ~100 Hz) over
    /// gaps up to `max_gap_s`, or exact for layouts with one pose a frame.
    pub fn ground_truth_pose(&self, index: usize, max_gap_s: f64) -> Option<Se3> {
        let t = self.entries.get(index)?.timestamp_s;
        self.ground_truth.as_ref()?.interpolate(t, max_gap_s)
    }
}

/// The layout of the sequence at `path` and the folder its frames are in (a 3DMatch /
/// 7-Scenes sequence may sit in a `seq-NN/` below `path`).
fn detect(path: &Path) -> Result<(SequenceLayout, PathBuf)> {
    let layout = if path.join("rgb.txt").is_file() || path.join("associations.txt").is_file() {
        SequenceLayout::Tum
    } else if scannet::is_scannet(path) {
        SequenceLayout::ScanNet
    } else if path.join("color").is_dir() && path.join("depth").is_dir() {
        SequenceLayout::Redwood
    } else if let Some(dir) = threedmatch::find_sequence(path)? {
        return Ok((SequenceLayout::ThreeDMatch, dir));
    } else {
        return Err(Error::UnknownLayout {
            path: path.to_path_buf(),
            reason: "found no rgb.txt, no color/ and depth/ folders, no \
                     frame-*.color.png or frame-*.color.jpg"
                .into(),
        });
    };
    Ok((layout, path.to_path_buf()))
}

/// The frames, ground truth and camera files of a sequence of `layout` in `dir`.
fn scan(
    layout: SequenceLayout,
    dir: &Path,
    options: &SequenceOptions,
    skips: &mut Skips<'_>,
) -> Result<Scan> {
    match layout {
        SequenceLayout::Tum => tum::scan(dir, options, skips),
        SequenceLayout::Redwood => redwood::scan(dir, options, skips),
        SequenceLayout::ThreeDMatch => threedmatch::scan(dir, options),
        SequenceLayout::ScanNet => scannet::scan(dir, options),
        SequenceLayout::RosBag | SequenceLayout::Mcap => Err(Error::UnknownLayout {
            path: dir.to_path_buf(),
            reason: format!("a {layout} is a file, not a folder"),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Numbers in file names order frames numerically, not lexically.
    #[test]
    fn frame_numbers() {
        assert_eq!(frame_number("10.png"), Some(10));
        assert_eq!(frame_number("frame-000003.color.png"), Some(3));
        assert_eq!(frame_number("x.png"), None);
    }
}
