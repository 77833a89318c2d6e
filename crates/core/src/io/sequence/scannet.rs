//! ScanNet's exported frames, and the resampling of a colour camera into the depth camera.
//!
//! The layout `SensReader` writes (ScanNet v2's `reader.py --export_*`):
//!
//! ```text
//! scene0000_00/
//!   color/0.jpg 1.jpg …          1296×968 JPEG
//!   depth/0.png 1.png …          640×480 uint16, millimetres (0 = no measurement)
//!   pose/0.txt 1.txt …           4×4 camera-to-world, row-major, metres; -inf: no pose
//!   intrinsic/intrinsic_color.txt, intrinsic_depth.txt   4×4 (K in the upper-left 3×3)
//! ```
//!
//! The two cameras see the same scene through different intrinsics (ScanNet's export already
//! registers them: the colour-to-depth extrinsic is the identity). A frame's colour is
//! resampled into the depth camera by the homography `K_color K_depth⁻¹` (bilinear), so the
//! sequence's frames are depth-sized and its camera is the depth camera. Without
//! `intrinsic_color.txt` the colour must already have the depth images' size.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4};

use super::{
    frame_number, numbered_images, per_frame_trajectory, read_matrix, FrameEntry, ImageSource,
    Scan, SequenceLayout, SequenceOptions, MILLIMETRE_DEPTH_FACTOR,
};
use crate::error::{Error, Result};
use crate::io::color_to_depth::ColorToDepth;
use crate::io::text::{data_lines, read_text};
use crate::se3;

/// Whether `root` looks like a ScanNet export: `color/`, `depth/`, and `intrinsic/` or `pose/`.
pub(super) fn is_scannet(root: &Path) -> bool {
    root.join("color").is_dir()
        && root.join("depth").is_dir()
        && (root.join("intrinsic").is_dir() || root.join("pose").is_dir())
}

/// A ScanNet pose file: the 4×4 matrix, or `None` where ScanNet marks the frame as having no
/// pose (any entry `-inf`). NaN and `+inf` are errors naming the file and line.
fn read_pose(path: &Path) -> Result<Option<Matrix4<f64>>> {
    let text = read_text(path)?;
    let rows: Vec<(usize, &str)> = data_lines(&text).collect();
    if rows.len() != 4 {
        return Err(Error::format(
            path,
            format!("expected a 4x4 matrix, found {} rows", rows.len()),
        ));
    }
    let mut m = Matrix4::zeros();
    let mut no_pose = false;
    for (r, (line_no, line)) in rows.into_iter().enumerate() {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 4 {
            return Err(Error::parse(
                path,
                line_no,
                format!("expected 4 columns, found {}", fields.len()),
            ));
        }
        for (c, field) in fields.into_iter().enumerate() {
            let v: f64 = field
                .parse()
                .map_err(|_| Error::parse(path, line_no, format!("{field:?} is not a number")))?;
            if v == f64::NEG_INFINITY {
                no_pose = true;
            } else if !v.is_finite() {
                return Err(Error::parse(
                    path,
                    line_no,
                    format!(
                        "pose entry {v} is NaN or +inf (ScanNet marks a frame without a pose \
                         by -inf)"
                    ),
                ));
            }
            m[(r, c)] = v;
        }
    }
    Ok((!no_pose).then_some(m))
}

/// The 3×3 K of a ScanNet 4×4 intrinsic file.
fn read_intrinsic(path: &Path) -> Result<Matrix3<f64>> {
    let rows = read_matrix::<4, 4>(path)?;
    let k = Matrix3::from_fn(|r, c| rows[r][c]);
    if !(k.iter().all(|v| v.is_finite()) && k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0) {
        return Err(Error::format(
            path,
            format!("the upper-left 3x3 {k} is not a camera matrix"),
        ));
    }
    Ok(k)
}

fn image_size(path: &Path) -> Result<(u32, u32)> {
    image::image_dimensions(path).map_err(|e| Error::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Scans a ScanNet export at `root`.
pub(super) fn scan(root: &Path, options: &SequenceOptions) -> Result<Scan> {
    let colors = numbered_images(&root.join("color"), &["jpg", "jpeg", "png"])?;
    let depth_dir = root.join("depth");
    let pose_dir = root.join("pose");
    let number = |p: &PathBuf| {
        p.file_name()
            .and_then(|n| frame_number(&n.to_string_lossy()))
    };
    let mut entries = Vec::with_capacity(colors.len());
    let mut poses = Vec::new();
    let mut rotation_deviation: Option<f64> = None;
    for rgb_path in colors {
        let Some(n) = number(&rgb_path) else {
            return Err(Error::format(
                &rgb_path,
                "a ScanNet colour image is named by its frame number (N.jpg)",
            ));
        };
        let depth_path = depth_dir.join(format!("{n}.png"));
        if !depth_path.is_file() {
            return Err(Error::MissingFile {
                path: depth_path,
                referenced_by: None,
            });
        }
        let index = entries.len();
        if pose_dir.is_dir() {
            let pose_path = pose_dir.join(format!("{n}.txt"));
            if !pose_path.is_file() {
                return Err(Error::MissingFile {
                    path: pose_path,
                    referenced_by: None,
                });
            }
            // ScanNet writes -inf where its reconstruction has no pose for the frame.
            if let Some(m) = read_pose(&pose_path)? {
                let (pose, deviation) = se3::pose_from_matrix_with_deviation(&m)
                    .map_err(|msg| Error::format(&pose_path, msg))?;
                rotation_deviation = Some(rotation_deviation.unwrap_or(0.0).max(deviation));
                poses.push((index, pose));
            }
        }
        entries.push(FrameEntry {
            timestamp_s: index as f64 / options.frame_rate_hz,
            depth_timestamp_s: None,
            rgb: ImageSource::File(rgb_path),
            depth: ImageSource::File(depth_path),
        });
    }
    let depth_intrinsic = root.join("intrinsic").join("intrinsic_depth.txt");
    let color_intrinsic = root.join("intrinsic").join("intrinsic_color.txt");
    let layout_camera = if depth_intrinsic.is_file() {
        Some((depth_intrinsic.clone(), read_intrinsic(&depth_intrinsic)?))
    } else {
        None
    };
    let color_to_depth = match (entries.first(), &layout_camera) {
        (Some(first), Some((_, depth_k))) if color_intrinsic.is_file() => {
            let color_size = image_size(first.rgb.path())?;
            let depth_size = image_size(first.depth.path())?;
            let color_k = read_intrinsic(&color_intrinsic)?;
            if color_size == depth_size && color_k == *depth_k {
                None
            } else {
                Some(ColorToDepth::new(
                    &color_k, color_size, depth_k, depth_size,
                )?)
            }
        }
        _ => None,
    };
    let ground_truth = if pose_dir.is_dir() && !poses.is_empty() {
        Some(per_frame_trajectory(&poses, options.frame_rate_hz, root)?)
    } else {
        None
    };
    Ok(Scan {
        root: root.to_path_buf(),
        layout: SequenceLayout::ScanNet,
        entries,
        ground_truth,
        layout_camera,
        layout_camera_topic: None,
        layout_distortion: None,
        frame_size: None,
        default_depth_factor: MILLIMETRE_DEPTH_FACTOR,
        timestamps_synthesised: true,
        unpaired: 0,
        rotation_deviation,
        color_to_depth,
    })
}
