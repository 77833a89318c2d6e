//! Labelled RGB-D datasets: what the network trains and is evaluated on.
//!
//! [`LabelledRgbdDataset`] is a list of frames, each an RGB-D image with its intrinsics and a
//! label image in the dataset's [`LabelSet`]. Readers:
//!
//! - [`SunRgbd`]: the SUN RGB-D layout, one folder per frame (found at any depth under the
//!   root, sorted by path):
//!   ```text
//!   <frame>/image/<name>.jpg        colour
//!   <frame>/depth/<name>.png        depth, uint16 millimetres rotated by 3 bits (SUN's
//!                                   toolbox: d = (raw >> 3 | raw << 13) / 1000 m);
//!                                   depth_bfx/ (the filled depth) when depth/ is absent
//!   <frame>/intrinsics.txt          the 3×3 matrix K, row-major, whitespace separated
//!   <frame>/label/<name>.png        class ids 0..=37 (0 void), 8- or 16-bit
//!   ```
//!   SUN RGB-D ships its 2D labels in `SUNRGBD2Dseg.mat`; the PNGs are the `seglabel` arrays
//!   (the 37 classes) exported per frame, as the widely used `sunrgbd-meta-data` release does.
//! - [`NyuV2`]: a flat NYUv2-style layout (as `nicr-scene-analysis-datasets` prepares it),
//!   frames matched by file stem:
//!   ```text
//!   rgb/<name>.png|jpg     depth/<name>.png (uint16, 1000 units per metre unless camera.toml
//!   says)                  semantic_40/<name>.png or semantic_13/<name>.png or labels/<name>.png
//!   camera.toml            optional intrinsics (default: NYUv2's Kinect calibration)
//!   ```
//! - The synthetic worlds: `pvmap::datasets::SyntheticRooms` in the umbrella crate (which
//!   knows the renderer).
//!
//! [`load_frames`] reads a dataset and leaves out, with a count and the reason, frames whose
//! depth is mostly invalid (the paper excludes 514 training and 558 test images of SUN RGB-D for
//! that) and, when asked, frames that cannot be read.

use std::path::{Path, PathBuf};

use pvmap_core::io::camera_file::{CameraFile, CAMERA_FILE_NAME};
use pvmap_core::io::images::{read_depth_raw, read_labels, read_rgb};
use pvmap_core::{DepthImage, LabelImage, PinholeCamera, RgbdFrame};
use pvmap_semantics::LabelSet;

use crate::{PvNetError, Result};

/// One labelled frame.
#[derive(Debug, Clone)]
pub struct LabelledFrame {
    /// Where it came from (a folder or file stem), for messages.
    pub name: String,
    /// Colour and depth (metres).
    pub frame: RgbdFrame,
    /// The intrinsics of `frame`.
    pub camera: PinholeCamera,
    /// Class ids in the dataset's label set, the frame's size.
    pub labels: LabelImage,
}

impl LabelledFrame {
    /// The fraction of pixels with a valid depth.
    pub fn valid_depth_fraction(&self) -> f32 {
        self.frame.depth_m.valid_fraction() as f32
    }
}

/// A list of labelled RGB-D frames. Frames load independently (in parallel in
/// [`load_frames_with`]), so readers are `Send + Sync`.
pub trait LabelledRgbdDataset: Send + Sync {
    /// The dataset's name, for messages and model cards.
    fn name(&self) -> &str;
    /// The classes of its label images.
    fn label_set(&self) -> &LabelSet;
    /// Number of frames.
    fn len(&self) -> usize;
    /// Whether there are no frames.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Reads frame `index` (`< len()`); an unreadable file is an error naming it.
    fn load(&self, index: usize) -> Result<LabelledFrame>;
}

/// How [`load_frames`] filters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoadOptions {
    /// Frames with a smaller fraction of valid depth pixels are left out (default 0.5:
    /// "mostly invalid").
    pub min_valid_depth: f32,
    /// Leave out frames that cannot be read (listed) instead of failing (default false).
    pub skip_unreadable: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            min_valid_depth: 0.5,
            skip_unreadable: false,
        }
    }
}

/// Frames read (or what was made of each), and those left out with why.
#[derive(Debug, Clone)]
pub struct LoadedFrames<T = LabelledFrame> {
    /// What was kept, in dataset order.
    pub frames: Vec<T>,
    /// Frames left out for mostly invalid depth: (name, valid fraction).
    pub invalid_depth: Vec<(String, f32)>,
    /// Frames left out because they could not be read: (index, error).
    pub unreadable: Vec<(usize, String)>,
}

/// Reads every frame of `dataset`, leaving out those [`LoadOptions`] says.
pub fn load_frames(
    dataset: &dyn LabelledRgbdDataset,
    options: &LoadOptions,
) -> Result<LoadedFrames> {
    load_frames_with(dataset, options, Ok)
}

/// [`load_frames`], keeping `make(frame)` instead of each frame (frames load and `make` runs
/// in parallel; only the results are held, so a large dataset need not fit in memory at full
/// resolution). An error of `make` is returned as is.
pub fn load_frames_with<T: Send>(
    dataset: &dyn LabelledRgbdDataset,
    options: &LoadOptions,
    make: impl Fn(LabelledFrame) -> Result<T> + Sync,
) -> Result<LoadedFrames<T>> {
    use rayon::prelude::*;
    enum Outcome<T> {
        Kept(T),
        InvalidDepth(String, f32),
        Unreadable(usize, String),
    }
    let outcomes: Vec<Outcome<T>> = (0..dataset.len())
        .into_par_iter()
        .map(|index| {
            let frame = match dataset.load(index) {
                Ok(f) => f,
                Err(e) if options.skip_unreadable => {
                    return Ok(Outcome::Unreadable(index, e.to_string()))
                }
                Err(e) => return Err(e),
            };
            let valid = frame.valid_depth_fraction();
            if valid < options.min_valid_depth {
                Ok(Outcome::InvalidDepth(frame.name, valid))
            } else {
                Ok(Outcome::Kept(make(frame)?))
            }
        })
        .collect::<Result<_>>()?;
    let mut out = LoadedFrames {
        frames: Vec::new(),
        invalid_depth: Vec::new(),
        unreadable: Vec::new(),
    };
    for o in outcomes {
        match o {
            Outcome::Kept(t) => out.frames.push(t),
            Outcome::InvalidDepth(name, valid) => out.invalid_depth.push((name, valid)),
            Outcome::Unreadable(index, e) => out.unreadable.push((index, e)),
        }
    }
    Ok(out)
}

fn dataset_error(path: &Path, message: impl Into<String>) -> PvNetError {
    PvNetError::Dataset {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn core_error(e: pvmap_core::Error) -> PvNetError {
    PvNetError::Input(e.to_string())
}

/// The image files of `dir` with one of `extensions` (lower case), sorted.
fn images_in(dir: &Path, extensions: &[&str]) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir)
        .map_err(|e| dataset_error(dir, format!("cannot list the folder: {e}")))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|x| x.to_str())
                    .is_some_and(|x| extensions.contains(&x.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// The single image of a SUN RGB-D frame's sub-folder.
fn single_image(dir: &Path, extensions: &[&str]) -> Result<PathBuf> {
    let mut files = images_in(dir, extensions)?;
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => Err(dataset_error(dir, "holds no image")),
        n => Err(dataset_error(
            dir,
            format!("holds {n} images; a SUN RGB-D frame folder has one"),
        )),
    }
}

/// Checks that `labels` fits `frame` and `set`.
fn check_labels(labels: &LabelImage, frame: &RgbdFrame, set: &LabelSet, path: &Path) -> Result<()> {
    if labels.dimensions() != (frame.width(), frame.height()) {
        return Err(dataset_error(
            path,
            format!(
                "labels are {}x{} but the frame is {}x{}",
                labels.width(),
                labels.height(),
                frame.width(),
                frame.height()
            ),
        ));
    }
    if let Some(bad) = labels
        .as_slice()
        .iter()
        .find(|&&l| usize::from(l) >= set.len())
    {
        return Err(dataset_error(
            path,
            format!(
                "label {bad} is outside the {} classes of {}",
                set.len(),
                set.name()
            ),
        ));
    }
    Ok(())
}

/// Builds a frame from colour and raw depth, checking their sizes.
fn make_frame(
    rgb_path: &Path,
    depth_path: &Path,
    depth_m: impl FnOnce(&[u16]) -> Vec<f32>,
) -> Result<RgbdFrame> {
    let rgb = read_rgb(rgb_path).map_err(core_error)?;
    let raw = read_depth_raw(depth_path).map_err(core_error)?;
    if (raw.width(), raw.height()) != (rgb.width(), rgb.height()) {
        return Err(dataset_error(
            depth_path,
            format!(
                "depth is {}x{} but the colour image {} is {}x{}",
                raw.width(),
                raw.height(),
                rgb_path.display(),
                rgb.width(),
                rgb.height()
            ),
        ));
    }
    let depth = DepthImage::from_vec(raw.width(), raw.height(), depth_m(raw.as_slice()))
        .map_err(core_error)?;
    RgbdFrame::new(0.0, rgb, depth).map_err(core_error)
}

/// SUN RGB-D depth: millimetres stored rotated right by 3 bits.
pub fn sun_rgbd_depth_m(raw: u16) -> f32 {
    f32::from(raw.rotate_right(3)) / 1000.0
}

/// SUN RGB-D (see the module documentation for the layout).
#[derive(Debug, Clone)]
pub struct SunRgbd {
    root: PathBuf,
    frames: Vec<PathBuf>,
    labels: LabelSet,
}

impl SunRgbd {
    /// Finds the frame folders under `root` (folders holding `intrinsics.txt` and `image/`).
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(dataset_error(&root, "is not a folder"));
        }
        let mut frames = Vec::new();
        let mut stack = vec![root.clone()];
        while let Some(dir) = stack.pop() {
            if dir.join("intrinsics.txt").is_file() && dir.join("image").is_dir() {
                frames.push(dir);
                continue;
            }
            let entries = std::fs::read_dir(&dir)
                .map_err(|e| dataset_error(&dir, format!("cannot list the folder: {e}")))?;
            stack.extend(
                entries
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.is_dir()),
            );
        }
        frames.sort();
        if frames.is_empty() {
            return Err(dataset_error(
                &root,
                "no SUN RGB-D frame folder (one holding intrinsics.txt and image/) below it",
            ));
        }
        Ok(Self {
            root,
            frames,
            labels: LabelSet::sun_rgbd_37(),
        })
    }

    /// The frame folders, sorted.
    pub fn frame_folders(&self) -> &[PathBuf] {
        &self.frames
    }

    /// Parses `intrinsics.txt`: nine numbers, K row-major.
    pub fn parse_intrinsics(
        text: &str,
        path: &Path,
        width: u32,
        height: u32,
    ) -> Result<PinholeCamera> {
        let values: Vec<f64> = text
            .split_whitespace()
            .map(|t| {
                t.parse::<f64>()
                    .map_err(|_| dataset_error(path, format!("{t:?} is not a number")))
            })
            .collect::<Result<_>>()?;
        if values.len() != 9 {
            return Err(dataset_error(
                path,
                format!(
                    "holds {} numbers; a 3×3 intrinsic matrix has 9",
                    values.len()
                ),
            ));
        }
        if values[1] != 0.0 || values[3] != 0.0 || values[6..] != [0.0, 0.0, 1.0] {
            return Err(dataset_error(
                path,
                "is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]",
            ));
        }
        PinholeCamera::new(values[0], values[4], values[2], values[5], width, height)
            .map_err(|e| dataset_error(path, e.to_string()))
    }
}

impl LabelledRgbdDataset for SunRgbd {
    fn name(&self) -> &str {
        "SUN RGB-D"
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn load(&self, index: usize) -> Result<LabelledFrame> {
        let dir = self
            .frames
            .get(index)
            .ok_or_else(|| dataset_error(&self.root, format!("no frame {index}")))?;
        let rgb_path = single_image(&dir.join("image"), &["jpg", "jpeg", "png"])?;
        let depth_dir = if dir.join("depth").is_dir() {
            dir.join("depth")
        } else {
            dir.join("depth_bfx")
        };
        let depth_path = single_image(&depth_dir, &["png"])?;
        let frame = make_frame(&rgb_path, &depth_path, |raw| {
            raw.iter().map(|&v| sun_rgbd_depth_m(v)).collect()
        })?;
        let k_path = dir.join("intrinsics.txt");
        let text = std::fs::read_to_string(&k_path)
            .map_err(|e| dataset_error(&k_path, format!("cannot read: {e}")))?;
        let camera = Self::parse_intrinsics(&text, &k_path, frame.width(), frame.height())?;
        let label_path = single_image(&dir.join("label"), &["png"])?;
        let labels = read_labels(&label_path).map_err(core_error)?;
        check_labels(&labels, &frame, &self.labels, &label_path)?;
        Ok(LabelledFrame {
            name: dir
                .strip_prefix(&self.root)
                .unwrap_or(dir)
                .display()
                .to_string(),
            frame,
            camera,
            labels,
        })
    }
}

/// NYUv2's Kinect colour calibration (640×480), used when a [`NyuV2`] folder has no
/// `camera.toml`.
pub fn nyuv2_camera() -> PinholeCamera {
    PinholeCamera {
        fx: 518.857_901,
        fy: 519.469_611,
        cx: 325.582_449,
        cy: 253.736_166,
        width: 640,
        height: 480,
    }
}

/// A flat NYUv2-style layout (see the module documentation).
#[derive(Debug, Clone)]
pub struct NyuV2 {
    root: PathBuf,
    /// (colour, depth, labels) per frame.
    frames: Vec<(PathBuf, PathBuf, PathBuf)>,
    labels: LabelSet,
    camera: PinholeCamera,
    /// Raw depth units per metre.
    depth_factor: f32,
    /// Where the intrinsics came from, for messages.
    camera_source: &'static str,
    /// Frames of `rgb/` without depth or labels.
    incomplete: Vec<String>,
}

impl NyuV2 {
    /// Opens `root` with label images in `labels` (NYUv2's 40 or 13 classes, or any set):
    /// `semantic_40/` or `semantic_13/` is picked by the set's size, else `labels/`.
    pub fn open(root: impl AsRef<Path>, labels: LabelSet) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(dataset_error(&root, "is not a folder"));
        }
        let label_dir = [
            format!("semantic_{}", labels.len().saturating_sub(1)),
            "labels".to_string(),
        ]
        .into_iter()
        .map(|d| root.join(d))
        .find(|d| d.is_dir())
        .ok_or_else(|| {
            dataset_error(
                &root,
                format!(
                    "has no label folder (semantic_{} or labels)",
                    labels.len().saturating_sub(1)
                ),
            )
        })?;
        let camera_path = root.join(CAMERA_FILE_NAME);
        let (camera, depth_factor, camera_source) = if camera_path.is_file() {
            let file = CameraFile::read(&camera_path).map_err(core_error)?;
            let camera = file.camera().map_err(core_error)?;
            (camera, file.depth_factor, "camera.toml")
        } else {
            (
                nyuv2_camera(),
                None,
                "NYUv2's calibration; add a camera.toml",
            )
        };
        let mut frames = Vec::new();
        let mut incomplete = Vec::new();
        for rgb in images_in(&root.join("rgb"), &["png", "jpg", "jpeg"])? {
            let Some(stem) = rgb.file_stem().and_then(|s| s.to_str()).map(String::from) else {
                continue;
            };
            let depth = root.join("depth").join(format!("{stem}.png"));
            let label = label_dir.join(format!("{stem}.png"));
            if depth.is_file() && label.is_file() {
                frames.push((rgb, depth, label));
            } else {
                incomplete.push(stem);
            }
        }
        if frames.is_empty() {
            return Err(dataset_error(
                &root,
                "no frame with colour (rgb/), depth (depth/) and labels",
            ));
        }
        Ok(Self {
            root,
            frames,
            labels,
            camera,
            depth_factor: depth_factor.unwrap_or(1000.0),
            camera_source,
            incomplete,
        })
    }

    /// Stems of colour images that have no depth or no label image (left out).
    pub fn incomplete(&self) -> &[String] {
        &self.incomplete
    }
}

impl LabelledRgbdDataset for NyuV2 {
    fn name(&self) -> &str {
        "NYUv2"
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn load(&self, index: usize) -> Result<LabelledFrame> {
        let (rgb_path, depth_path, label_path) = self
            .frames
            .get(index)
            .ok_or_else(|| dataset_error(&self.root, format!("no frame {index}")))?;
        let scale = 1.0 / self.depth_factor;
        let frame = make_frame(rgb_path, depth_path, |raw| {
            raw.iter().map(|&v| f32::from(v) * scale).collect()
        })?;
        if (frame.width(), frame.height()) != (self.camera.width, self.camera.height) {
            return Err(dataset_error(
                rgb_path,
                format!(
                    "is {}x{} but the camera is {}x{} ({})",
                    frame.width(),
                    frame.height(),
                    self.camera.width,
                    self.camera.height,
                    self.camera_source
                ),
            ));
        }
        let labels = read_labels(label_path).map_err(core_error)?;
        check_labels(&labels, &frame, &self.labels, label_path)?;
        Ok(LabelledFrame {
            name: rgb_path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or_default()
                .to_string(),
            frame,
            camera: self.camera,
            labels,
        })
    }
}
