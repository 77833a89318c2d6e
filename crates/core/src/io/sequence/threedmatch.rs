//! The 3DMatch / 7-Scenes layout: `frame-NNNNNN.color.{png,jpg}` with `.depth.png` and
//! `.pose.txt`, flat or in `seq-NN/`; `camera-intrinsics.txt`.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use super::{
    numbered_images, per_frame_trajectory, read_matrix, FrameEntry, ImageSource, Scan,
    SequenceLayout, SequenceOptions, MILLIMETRE_DEPTH_FACTOR,
};
use crate::error::{Error, Result};
use crate::io::color_to_depth;
use crate::se3;

/// The colour-image suffixes of the 3DMatch / 7-Scenes layout (7-Scenes ships PNG, copies
/// passed around are often JPEG).
const THREEDMATCH_COLOR_SUFFIXES: [&str; 3] = [".color.png", ".color.jpg", ".color.jpeg"];

/// `frame-000003` for `frame-000003.color.jpg`; `None` for other names.
fn threedmatch_stem(name: &str) -> Option<&str> {
    THREEDMATCH_COLOR_SUFFIXES
        .iter()
        .find_map(|suffix| name.strip_suffix(suffix))
}

/// The `seq-NN` folder to read: `path` itself if it holds frames, else its only `seq-*` child.
pub(super) fn find_sequence(path: &Path) -> Result<Option<PathBuf>> {
    let has_frames = |dir: &Path| -> Result<bool> {
        Ok(std::fs::read_dir(dir)
            .map_err(|e| Error::io(dir, e))?
            .filter_map(|e| e.ok())
            .any(|e| threedmatch_stem(&e.file_name().to_string_lossy()).is_some()))
    };
    if has_frames(path)? {
        return Ok(Some(path.to_path_buf()));
    }
    let mut seqs: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::io(path, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("seq-"))
        })
        .collect();
    seqs.sort();
    match seqs.len() {
        0 => Ok(None),
        1 => Ok(seqs.pop()),
        _ => Err(Error::UnknownLayout {
            path: path.to_path_buf(),
            reason: format!(
                "a 3DMatch scene with {} sequences ({}); open one seq-NN folder",
                seqs.len(),
                seqs.iter()
                    .filter_map(|s| s.file_name().map(|n| n.to_string_lossy().into_owned()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }),
    }
}

/// The size of the first frame's depth image, if there is a frame.
fn first_depth_size(entries: &[FrameEntry]) -> Result<Option<(u32, u32)>> {
    let Some(first) = entries.first() else {
        return Ok(None);
    };
    let size = image::image_dimensions(first.depth.path()).map_err(|e| Error::Decode {
        path: first.depth.path().to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(Some(size))
}

pub(super) fn scan(seq_dir: &Path, options: &SequenceOptions) -> Result<Scan> {
    let colors: Vec<PathBuf> = numbered_images(seq_dir, &["png", "jpg", "jpeg"])?
        .into_iter()
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| threedmatch_stem(&n.to_string_lossy()).is_some())
        })
        .collect();
    let mut entries = Vec::with_capacity(colors.len());
    let mut poses = Vec::new();
    let mut any_pose_file = false;
    let mut rotation_deviation: Option<f64> = None;
    for (i, rgb_path) in colors.into_iter().enumerate() {
        let name = rgb_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let stem = threedmatch_stem(&name).unwrap_or(&name);
        if entries.last().is_some_and(|e: &FrameEntry| {
            e.depth.path() == seq_dir.join(format!("{stem}.depth.png"))
        }) {
            return Err(Error::format(
                seq_dir,
                format!("frame {stem} has colour images of two types; keep one"),
            ));
        }
        let depth_path = seq_dir.join(format!("{stem}.depth.png"));
        if !depth_path.is_file() {
            return Err(Error::MissingFile {
                path: depth_path,
                referenced_by: None,
            });
        }
        let pose_path = seq_dir.join(format!("{stem}.pose.txt"));
        if pose_path.is_file() {
            any_pose_file = true;
            let rows = read_matrix::<4, 4>(&pose_path)?;
            let m = Matrix4::from_fn(|r, c| rows[r][c]);
            // 3DMatch marks frames without a pose by non-finite matrices: skip those.
            if m.iter().all(|v| v.is_finite()) {
                let (pose, deviation) = se3::pose_from_matrix_with_deviation(&m)
                    .map_err(|msg| Error::format(&pose_path, msg))?;
                rotation_deviation = Some(rotation_deviation.unwrap_or(0.0).max(deviation));
                poses.push((i, pose));
            }
        }
        entries.push(FrameEntry {
            timestamp_s: i as f64 / options.frame_rate_hz,
            depth_timestamp_s: None,
            rgb: ImageSource::File(rgb_path),
            depth: ImageSource::File(depth_path),
        });
    }
    let intrinsics = [seq_dir.join("camera-intrinsics.txt")]
        .into_iter()
        .chain(seq_dir.parent().map(|p| p.join("camera-intrinsics.txt")))
        .find(|p| p.is_file());
    let layout_camera = match intrinsics {
        Some(path) => {
            let k = read_matrix::<3, 3>(&path)?;
            Some((path, nalgebra::Matrix3::from_fn(|r, c| k[r][c])))
        }
        None => None,
    };
    // 7-Scenes' colour is not registered to its depth: resample it with the Kinect calibration
    // (a camera.toml with a `[color]` table overrides this).
    let color_to_depth = match (&layout_camera, first_depth_size(&entries)?) {
        (Some((_, k)), Some(size)) => color_to_depth::seven_scenes(k, size),
        _ => None,
    };
    let ground_truth = if any_pose_file {
        Some(per_frame_trajectory(
            &poses,
            options.frame_rate_hz,
            seq_dir,
        )?)
    } else {
        None
    };
    Ok(Scan {
        root: seq_dir.to_path_buf(),
        layout: SequenceLayout::ThreeDMatch,
        entries,
        ground_truth,
        color_to_depth,
        layout_camera,
        layout_camera_topic: None,
        layout_distortion: None,
        frame_size: None,
        default_depth_factor: MILLIMETRE_DEPTH_FACTOR,
        timestamps_synthesised: true,
        unpaired: 0,
        rotation_deviation,
    })
}
