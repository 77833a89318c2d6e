//! A live 3D view of a run in [rerun](https://rerun.io) (the `rerun` cargo feature).
//!
//! A [`RerunView`] is a [`RunObserver`]: handed to [`Runner::run_observed`](crate::run::Runner::run_observed),
//! it logs every frame as it is loaded and what happened on it, to a `.rrd` file
//! ([`RerunView::save`]) or to a running viewer ([`RerunView::connect`]);
//! [`RerunView::finish`] adds the finished map and mesh and flushes. The user runs the viewer
//! from PyPI (`pip install rerun-sdk==0.36.3`, then `rerun FILE.rrd`, or `rerun` before
//! `pvmap map --rerun-connect`): pvmap compiles rerun's logging SDK (`re_sdk`) and nothing of
//! its viewer.
//!
//! Frames: the world frame is the map's; the camera frame is pvmap's (x right, y down, z
//! forward: rerun's default `RDF` for a pinhole). A pose is logged as the camera's
//! `Transform3D`, `world_from_camera` (translation, then the rotation as an `xyzw` quaternion).
//!
//! | entity | archetype | when |
//! |---|---|---|
//! | `world` | `AnnotationContext`: the label set's ids, names and colours | static |
//! | `world` | `ViewCoordinates`: the world axis nearest the first tracked camera's up (−y), right-handed, so the 3D view starts upright | static, at the first pose |
//! | `world/camera` | `Transform3D`: `world_from_camera` | each tracked frame |
//! | `world/camera/image` | `Pinhole`: the intrinsics and the image size | static |
//! | `world/camera/image/rgb` | `EncodedImage` (JPEG) | every `image_every`-th frame |
//! | `world/camera/image/depth` | `DepthImage` (u16, millimetres) | every `image_every`-th frame |
//! | `world/camera/image/labels` | `SegmentationImage` (class ids) | each segmented keyframe, at its frame |
//! | `world/trajectory` | `LineStrips3D`: camera centres | each keyframe (as tracked); at the end (final) |
//! | `world/keyframes` | `Points3D`: keyframe centres | each keyframe (as tracked); at the end (final) |
//! | `world/loop_closures` | `LineStrips3D`: keyframe to matched keyframe | each loop closure; at the end |
//! | `world/map/points` | `Points3D` with class ids: the voxel map | at the end |
//! | `world/map/mesh` | `Mesh3D` with class ids: the semantic mesh | at the end |
//! | `log` | `TextLog`: keyframes, loop closures, lost frames, segmentation failures | as they happen |
//!
//! The recording carries a layout (a rerun blueprint): the 3D world beside the camera's images
//! above the log.
//!
//! Timelines: `frame` (the frame's index in the sequence, [`FrameIndex`]) and `time` (its
//! timestamp, seconds). The finished map is logged at the last frame's time, so scrubbing back
//! shows the run as it went.
//!
//! ```no_run
//! use pvmap::core::{Sequence, SequenceOptions};
//! use pvmap::run::{RunOptions, Runner};
//! use pvmap::viewer::{RerunView, ViewOptions};
//!
//! let sequence = Sequence::open("my_sequence", &SequenceOptions::default())?;
//! let segmenter = pvmap::models::shipped_ade20k()?;
//! let mut view = RerunView::save("run.rrd", &sequence, segmenter.label_set(), ViewOptions::default())?;
//! let options = RunOptions { keyframe_labels: true, ..RunOptions::default() };
//! let outcome = Runner::new(sequence, Box::new(segmenter), options)?.run_observed(&mut view)?;
//! view.finish(&outcome)?;
//! # Ok::<(), anyhow::Error>(())
//! ```

use std::collections::{BTreeMap, HashMap};
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

use pvmap_core::{PinholeCamera, RgbdFrame, Se3, Sequence};
use pvmap_semantics::LabelSet;
use re_sdk::blueprint::{
    Blueprint, BlueprintActivation, ContainerLike, Horizontal, Spatial2DView, Spatial3DView,
    TextLogView, Vertical,
};
use re_sdk::{RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes::{
    AnnotationContext, DepthImage, EncodedImage, LineStrips3D, Mesh3D, Pinhole, Points3D,
    SegmentationImage, TextLog, Transform3D, ViewCoordinates,
};
use re_sdk_types::components::{MediaType, TextLogLevel, ViewCoordinates as Axes};
use re_sdk_types::datatypes::{ChannelDatatype, ImageFormat, Quaternion, Rgba32};
use re_sdk_types::AsComponents;

use crate::pipeline::{Event, FrameIndex};
use crate::run::{Progress, RunObserver, RunOutcome};

/// The address `--rerun-connect` streams to by default: a viewer started with `rerun` on this
/// machine.
pub const DEFAULT_ADDRESS: &str = "rerun+http://127.0.0.1:9876/proxy";

/// The rerun application id of pvmap's recordings.
pub const APPLICATION_ID: &str = "pvmap";

/// Errors of the viewer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ViewerError {
    /// The recording could not be started (the file cannot be created, the address is not a
    /// rerun proxy address).
    #[error("rerun {target}: {message}")]
    Start {
        /// The file or address.
        target: String,
        /// What went wrong.
        message: String,
    },
    /// Data could not be logged or flushed.
    #[error("rerun {target}: {count} log calls failed, the first: {first}")]
    Log {
        /// The file or address.
        target: String,
        /// Failed calls.
        count: usize,
        /// The first one's error.
        first: String,
    },
}

/// How much a [`RerunView`] logs.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewOptions {
    /// Log the colour and depth images of every this-many-th frame (poses and events are
    /// logged for every frame).
    pub image_every: NonZeroUsize,
    /// The JPEG quality of the colour images, 1 to 100.
    pub jpeg_quality: u8,
}

impl Default for ViewOptions {
    fn default() -> Self {
        Self {
            image_every: NonZeroUsize::MIN,
            jpeg_quality: 85,
        }
    }
}

/// A run logged to rerun: see the module documentation for what goes where.
pub struct RerunView {
    stream: RecordingStream,
    target: String,
    options: ViewOptions,
    camera: PinholeCamera,
    /// The image size the pinhole was logged with.
    image_size: Option<(u32, u32)>,
    /// Timestamps of the frames seen, by index.
    timestamps: HashMap<FrameIndex, f64>,
    last_frame: Option<(FrameIndex, f64)>,
    /// Tracked camera centres so far.
    centres: Vec<[f32; 3]>,
    /// Keyframes as tracked: SLAM id → (timestamp, centre).
    keyframes: BTreeMap<usize, (f64, [f32; 3])>,
    /// Loop closures: (keyframe, matched), SLAM ids.
    loops: Vec<(usize, usize)>,
    failures: usize,
    first_failure: Option<String>,
}

impl std::fmt::Debug for RerunView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RerunView")
            .field("target", &self.target)
            .field("options", &self.options)
            .finish_non_exhaustive()
    }
}

impl RerunView {
    /// A view saved to `path` (an `.rrd` file, created or replaced) of a run of `sequence`
    /// whose segmenter predicts `labels`.
    pub fn save(
        path: impl AsRef<Path>,
        sequence: &Sequence,
        labels: &LabelSet,
        options: ViewOptions,
    ) -> Result<Self, ViewerError> {
        let path: PathBuf = path.as_ref().to_path_buf();
        let target = path.display().to_string();
        let stream = RecordingStreamBuilder::new(APPLICATION_ID)
            .save(&path)
            .map_err(|e| ViewerError::Start {
                target: target.clone(),
                message: e.to_string(),
            })?;
        Self::start(stream, target, sequence, labels, options)
    }

    /// A view streamed to a running viewer at `address` (a rerun proxy address such as
    /// [`DEFAULT_ADDRESS`]). Data logged before the viewer answers is buffered.
    pub fn connect(
        address: &str,
        sequence: &Sequence,
        labels: &LabelSet,
        options: ViewOptions,
    ) -> Result<Self, ViewerError> {
        let stream = RecordingStreamBuilder::new(APPLICATION_ID)
            .connect_grpc_opts(address)
            .map_err(|e| ViewerError::Start {
                target: address.to_string(),
                message: e.to_string(),
            })?;
        Self::start(stream, address.to_string(), sequence, labels, options)
    }

    fn start(
        stream: RecordingStream,
        target: String,
        sequence: &Sequence,
        labels: &LabelSet,
        mut options: ViewOptions,
    ) -> Result<Self, ViewerError> {
        options.jpeg_quality = options.jpeg_quality.clamp(1, 100);
        let mut view = Self {
            stream,
            target,
            options,
            camera: *sequence.camera(),
            image_size: None,
            timestamps: HashMap::new(),
            last_frame: None,
            centres: Vec::new(),
            keyframes: BTreeMap::new(),
            loops: Vec::new(),
            failures: 0,
            first_failure: None,
        };
        let classes: Vec<(u16, &str, Rgba32)> = labels
            .classes()
            .iter()
            .map(|c| {
                let [r, g, b] = c.color;
                (c.id, c.name.as_str(), Rgba32::from_rgb(r, g, b))
            })
            .collect();
        view.log_static("world", &AnnotationContext::new(classes));
        if let Err(e) = layout().send(&view.stream, BlueprintActivation::default()) {
            view.failed(format!("the layout: {e}"));
        }
        if view.failures > 0 {
            return Err(view.log_error());
        }
        Ok(view)
    }

    /// Logs the finished run: the final trajectory and keyframes, the loop closures between
    /// them, the map's points and its semantic mesh (where the map can be meshed; otherwise
    /// a `log` line says why), then flushes. Returns the first failed log call, if any.
    pub fn finish(mut self, outcome: &RunOutcome) -> Result<(), ViewerError> {
        if let Some((frame, timestamp_s)) = self.last_frame {
            self.set_time(frame, timestamp_s);
        }
        let output = &outcome.output;
        let centres: Vec<[f32; 3]> = output
            .trajectory
            .poses()
            .iter()
            .map(|p| centre(&p.world_from_camera))
            .collect();
        self.log("world/trajectory", &trajectory(&centres));
        let finals: HashMap<u64, [f32; 3]> = output
            .keyframes
            .iter()
            .map(|k| (k.timestamp_s.to_bits(), centre(&k.world_from_camera)))
            .collect();
        let points: Vec<[f32; 3]> = output
            .keyframes
            .iter()
            .map(|k| centre(&k.world_from_camera))
            .collect();
        self.log("world/keyframes", &keyframe_points(&points));
        let lines = self.loop_lines(|timestamp_s, _| finals.get(&timestamp_s.to_bits()).copied());
        self.log("world/loop_closures", &loop_strips(lines));

        let voxels = output.map.voxels();
        let radius = 0.5 * output.map.config().voxel_size_m;
        self.log(
            "world/map/points",
            &Points3D::new(
                voxels
                    .iter()
                    .map(|v| [v.position.x, v.position.y, v.position.z]),
            )
            .with_class_ids(voxels.iter().map(|v| v.label))
            .with_radii([radius]),
        );
        match outcome.semantic_mesh() {
            Ok(mesh) => {
                self.log(
                    "world/map/mesh",
                    &Mesh3D::new(mesh.mesh.positions.iter().copied())
                        .with_vertex_normals(mesh.mesh.normals.iter().copied())
                        .with_triangle_indices(mesh.mesh.triangles.iter().copied())
                        .with_class_ids(mesh.labels.iter().copied()),
                );
            }
            Err(e) => self.text(TextLogLevel::WARN, format!("no mesh: {e}")),
        }
        if let Err(e) = self.stream.flush_blocking() {
            self.failed(e.to_string());
        }
        match self.failures {
            0 => Ok(()),
            _ => Err(self.log_error()),
        }
    }

    /// The loop closures as segments, each keyframe placed by `place(timestamp, centre as
    /// tracked)`; closures to keyframes this view never saw (before a resume) are left out.
    fn loop_lines(&self, place: impl Fn(f64, [f32; 3]) -> Option<[f32; 3]>) -> Vec<[[f32; 3]; 2]> {
        let at = |id: usize| {
            self.keyframes
                .get(&id)
                .and_then(|&(timestamp_s, c)| place(timestamp_s, c))
        };
        self.loops
            .iter()
            .filter_map(|&(a, b)| Some([at(a)?, at(b)?]))
            .collect()
    }

    fn set_time(&self, frame: FrameIndex, timestamp_s: f64) {
        self.stream.set_time_sequence("frame", frame.0 as i64);
        self.stream.set_duration_secs("time", timestamp_s);
    }

    fn log(&mut self, entity: &str, data: &impl AsComponents) {
        if let Err(e) = self.stream.log(entity, data) {
            self.failed(format!("{entity}: {e}"));
        }
    }

    fn log_static(&mut self, entity: &str, data: &impl AsComponents) {
        if let Err(e) = self.stream.log_static(entity, data) {
            self.failed(format!("{entity}: {e}"));
        }
    }

    fn text(&mut self, level: &str, text: String) {
        self.log("log", &TextLog::new(text).with_level(level));
    }

    fn failed(&mut self, message: String) {
        if self.failures == 0 {
            tracing::warn!("rerun {}: {message}", self.target);
            self.first_failure = Some(message);
        }
        self.failures += 1;
    }

    fn log_error(&self) -> ViewerError {
        ViewerError::Log {
            target: self.target.clone(),
            count: self.failures,
            first: self.first_failure.clone().unwrap_or_default(),
        }
    }

    fn log_images(&mut self, frame: &RgbdFrame) {
        let (width, height) = frame.rgb.dimensions();
        let mut jpeg = Vec::new();
        // JPEG holds at most 65535 × 65535 pixels.
        let encoded = match (u16::try_from(width), u16::try_from(height)) {
            (Ok(w), Ok(h)) => jpeg_encoder::Encoder::new(&mut jpeg, self.options.jpeg_quality)
                .encode(
                    frame.rgb.as_slice().as_flattened(),
                    w,
                    h,
                    jpeg_encoder::ColorType::Rgb,
                )
                .map_err(|e| e.to_string()),
            _ => Err(format!("{width}x{height} is too large for JPEG")),
        };
        match encoded {
            Ok(()) => self.log(
                "world/camera/image/rgb",
                &EncodedImage::new(jpeg).with_media_type(MediaType::jpeg()),
            ),
            Err(e) => self.failed(format!("world/camera/image/rgb: JPEG: {e}")),
        }
        let depth_mm: Vec<u8> = frame
            .depth_m
            .to_raw_u16(1000.0)
            .iter()
            .flat_map(|d| d.to_le_bytes())
            .collect();
        let (width, height) = frame.depth_m.dimensions();
        self.log(
            "world/camera/image/depth",
            &DepthImage::from_data_type_and_bytes(depth_mm, [width, height], ChannelDatatype::U16)
                .with_meter(1000.0),
        );
    }
}

impl RerunView {
    /// A keyframe's labels (or why it has none), at the keyframe's own frame: the worker
    /// answers a few frames later, or while the pipeline finishes. Leaves the time there.
    fn log_segmentation(&mut self, event: &Event) {
        match event {
            Event::Segmented {
                frame,
                labels: Some(labels),
                ..
            } => {
                let Some(&t) = self.timestamps.get(frame) else {
                    return;
                };
                self.set_time(*frame, t);
                let bytes: Vec<u8> = labels
                    .as_slice()
                    .iter()
                    .flat_map(|l| l.to_le_bytes())
                    .collect();
                let (width, height) = labels.dimensions();
                self.log(
                    "world/camera/image/labels",
                    &SegmentationImage::new(
                        bytes,
                        ImageFormat::segmentation([width, height], ChannelDatatype::U16),
                    ),
                );
            }
            Event::SegmentationFailed {
                observation,
                message,
            } => {
                self.text(
                    TextLogLevel::WARN,
                    format!("keyframe {observation} not segmented: {message}"),
                );
            }
            _ => {}
        }
    }
}

impl RunObserver for RerunView {
    fn finished(&mut self, events: &[Event]) {
        for event in events {
            self.log_segmentation(event);
        }
    }

    fn frame(&mut self, index: FrameIndex, frame: &RgbdFrame) {
        self.timestamps.insert(index, frame.timestamp_s);
        self.last_frame = Some((index, frame.timestamp_s));
        // The pinhole with the frames' size (static: again only if a frame's size changes).
        if self.image_size != Some(frame.rgb.dimensions()) {
            self.image_size = Some(frame.rgb.dimensions());
            let pinhole = pinhole(&self.camera, frame.rgb.dimensions());
            self.log_static("world/camera/image", &pinhole);
        }
        self.set_time(index, frame.timestamp_s);
        if index.0.is_multiple_of(self.options.image_every.get()) {
            self.log_images(frame);
        }
    }

    fn progress(&mut self, progress: &Progress<'_>) {
        let index = progress.frame;
        let Some(&timestamp_s) = self.timestamps.get(&index) else {
            // A frame that could not be loaded: nothing happened on it to show.
            return;
        };
        self.set_time(index, timestamp_s);
        let mut new_keyframe = false;
        // Poses and keyframes first: a loop closure of this frame's keyframe needs its place.
        for event in progress.events {
            match event {
                Event::Tracked {
                    world_from_camera, ..
                } => {
                    self.log(
                        "world/camera",
                        &Transform3D::from_translation(centre(world_from_camera))
                            .with_quaternion(quaternion(world_from_camera)),
                    );
                    if self.centres.is_empty() {
                        let axes = ViewCoordinates::new(upright(world_from_camera));
                        self.log_static("world", &axes);
                    }
                    self.centres.push(centre(world_from_camera));
                }
                Event::Keyframe { id, frame } => {
                    if let Some(&c) = self.centres.last() {
                        self.keyframes.insert(id.0, (timestamp_s, c));
                    }
                    self.text(
                        TextLogLevel::DEBUG,
                        format!("frame {frame}: keyframe {}", id.0),
                    );
                    new_keyframe = true;
                }
                _ => {}
            }
        }
        let mut new_loop = false;
        for event in progress.events {
            match event {
                Event::LoopClosure { keyframe, matched } => {
                    self.loops.push((keyframe.0, matched.0));
                    self.text(
                        TextLogLevel::INFO,
                        format!(
                            "frame {index}: loop closure, keyframe {} to keyframe {}",
                            keyframe.0, matched.0
                        ),
                    );
                    new_loop = true;
                }
                Event::Lost { reason, .. } => {
                    self.text(
                        TextLogLevel::WARN,
                        format!("frame {index}: lost ({reason})"),
                    );
                }
                Event::Segmented { .. } | Event::SegmentationFailed { .. } => {
                    self.log_segmentation(event);
                    self.set_time(index, timestamp_s);
                }
                _ => {}
            }
        }
        if new_keyframe || new_loop {
            let strip = trajectory(&self.centres);
            self.log("world/trajectory", &strip);
            let points: Vec<[f32; 3]> = self.keyframes.values().map(|&(_, c)| c).collect();
            self.log("world/keyframes", &keyframe_points(&points));
        }
        if new_loop {
            let lines = self.loop_lines(|_, c| Some(c));
            self.log("world/loop_closures", &loop_strips(lines));
        }
    }
}

/// The viewer's layout: the 3D world (map, mesh, trajectory, the camera with its images and
/// depth as points) beside the camera's images (colour, labels over it, depth) above the log.
fn layout() -> Blueprint {
    let camera = Spatial2DView::new("camera").with_origin("world/camera/image");
    let log = TextLogView::new("log").with_origin("log");
    let side = Vertical::new([camera.into(), log.into()]).with_row_shares([3.0, 1.0]);
    let world = Spatial3DView::new("world").with_origin("world");
    Blueprint::new(
        Horizontal::new([world.into(), ContainerLike::from(side)]).with_column_shares([2.0, 1.0]),
    )
}

/// The camera centre of a pose, world frame.
fn centre(world_from_camera: &Se3) -> [f32; 3] {
    let t = world_from_camera.translation.vector;
    [t.x as f32, t.y as f32, t.z as f32]
}

/// The right-handed world axes with the axis nearest the camera's up (its −y in the world) as
/// up, the other two as rerun's conventions for that up axis.
fn upright(world_from_camera: &Se3) -> Axes {
    let up = world_from_camera.rotation * nalgebra::Vector3::new(0.0, -1.0, 0.0);
    let axis = up.iamax();
    match (axis, up[axis] >= 0.0) {
        (0, true) => Axes::RIGHT_HAND_X_UP,
        (0, false) => Axes::RIGHT_HAND_X_DOWN,
        (1, true) => Axes::RIGHT_HAND_Y_UP,
        (1, false) => Axes::RIGHT_HAND_Y_DOWN,
        (_, true) => Axes::RIGHT_HAND_Z_UP,
        (_, false) => Axes::RIGHT_HAND_Z_DOWN,
    }
}

/// The rotation of a pose as rerun's `xyzw` quaternion.
fn quaternion(world_from_camera: &Se3) -> Quaternion {
    let q = world_from_camera.rotation.coords;
    Quaternion::from_xyzw([q.x as f32, q.y as f32, q.z as f32, q.w as f32])
}

/// The camera's pinhole (rerun's matrix is column-major: the columns are listed).
fn pinhole(camera: &PinholeCamera, (width, height): (u32, u32)) -> Pinhole {
    let (fx, fy, cx, cy) = (
        camera.fx as f32,
        camera.fy as f32,
        camera.cx as f32,
        camera.cy as f32,
    );
    Pinhole::new([[fx, 0.0, 0.0], [0.0, fy, 0.0], [cx, cy, 1.0]])
        .with_resolution([width as f32, height as f32])
}

/// The camera path: one strip.
fn trajectory(centres: &[[f32; 3]]) -> LineStrips3D {
    LineStrips3D::new([centres.to_vec()]).with_colors([Rgba32::from_rgb(255, 170, 0)])
}

fn keyframe_points(centres: &[[f32; 3]]) -> Points3D {
    Points3D::new(centres.iter().copied())
        .with_colors([Rgba32::from_rgb(0, 160, 255)])
        .with_radii([0.02])
}

fn loop_strips(lines: Vec<[[f32; 3]; 2]>) -> LineStrips3D {
    LineStrips3D::new(lines.into_iter().map(|l| l.to_vec()))
        .with_colors([Rgba32::from_rgb(255, 0, 200)])
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    use super::*;

    #[test]
    fn the_view_is_upright_along_the_axis_nearest_the_cameras_up() {
        // Expect the identity camera (y down) to give Y-down axes, and a camera looking along
        // +x in a z-up world (its y axis along world −z) to give Z-up axes.
        let identity = Se3::identity();
        assert_eq!(upright(&identity), Axes::RIGHT_HAND_Y_DOWN);
        // Columns: camera x → world −y, camera y → world −z, camera z → world +x.
        let rotation = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        let level = Se3::from_parts(
            Translation3::new(1.0, 2.0, 1.5),
            UnitQuaternion::from_rotation_matrix(&rotation),
        );
        assert_eq!(upright(&level), Axes::RIGHT_HAND_Z_UP);
        // Tilted 20° about the optical axis: still Z up.
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 20f64.to_radians());
        let tilted = Se3::from_parts(level.translation, level.rotation * tilt);
        assert_eq!(upright(&tilted), Axes::RIGHT_HAND_Z_UP);
    }
}
