//! The Redwood / ICL-NUIM layout: `color/` and `depth/` (optionally `rgbd.match`), synthesised
//! timestamps, `trajectory.log` or `pose.txt`.

use std::path::{Path, PathBuf};

use super::{
    check_exists, numbered_images, per_frame_trajectory, FrameEntry, ImageSource, Scan,
    SequenceLayout, SequenceOptions, MILLIMETRE_DEPTH_FACTOR,
};
use crate::error::{Error, Result};
use crate::io::text::{data_lines, parse_numbers, read_text, Skips};
use crate::se3::{self, Se3};
use crate::trajectory::read_log;

pub(super) fn scan(root: &Path, options: &SequenceOptions, skips: &mut Skips<'_>) -> Result<Scan> {
    let match_path = root.join("rgbd.match");
    let pairs: Vec<(PathBuf, PathBuf)> = if match_path.is_file() {
        // Lines `depth/NNNNN.png color/NNNNN.jpg`.
        let text = read_text(&match_path)?;
        let mut pairs = Vec::new();
        for (line_no, line) in data_lines(&text) {
            let fields: Vec<&str> = line.split_whitespace().collect();
            let [depth, color] = fields.as_slice() else {
                skips.skip(Error::parse(
                    &match_path,
                    line_no,
                    "expected 2 columns (depth_path color_path)",
                ))?;
                continue;
            };
            let (depth, color) = (root.join(depth), root.join(color));
            if check_exists(&depth, &match_path, line_no, skips)?
                && check_exists(&color, &match_path, line_no, skips)?
            {
                pairs.push((color, depth));
            }
        }
        pairs
    } else {
        let colors = numbered_images(&root.join("color"), &["png", "jpg", "jpeg"])?;
        let depths = numbered_images(&root.join("depth"), &["png"])?;
        if colors.len() != depths.len() {
            return Err(Error::format(
                root,
                format!(
                    "color/ has {} images but depth/ has {}; pair them in rgbd.match",
                    colors.len(),
                    depths.len()
                ),
            ));
        }
        colors.into_iter().zip(depths).collect()
    };
    let entries: Vec<FrameEntry> = pairs
        .into_iter()
        .enumerate()
        .map(|(i, (rgb_path, depth_path))| FrameEntry {
            timestamp_s: i as f64 / options.frame_rate_hz,
            depth_timestamp_s: None,
            rgb: ImageSource::File(rgb_path),
            depth: ImageSource::File(depth_path),
        })
        .collect();

    let log_path = root.join("trajectory.log");
    let pose_path = root.join("pose.txt");
    let poses: Option<Vec<(usize, Se3)>> = if log_path.is_file() {
        let mut poses = Vec::new();
        for e in read_log(&log_path)? {
            let frame = e.metadata[1];
            if frame < 0 {
                return Err(Error::format(
                    &log_path,
                    format!("frame id {frame} is negative"),
                ));
            }
            poses.push((frame as usize, e.world_from_camera));
        }
        Some(poses)
    } else if pose_path.is_file() {
        let text = read_text(&pose_path)?;
        let mut poses = Vec::new();
        for (i, (line_no, line)) in data_lines(&text).enumerate() {
            let v = parse_numbers::<7>(&pose_path, line_no, line, "tx ty tz qx qy qz qw")?;
            let pose = se3::pose_from_tum(v).map_err(|m| Error::parse(&pose_path, line_no, m))?;
            poses.push((i, pose));
        }
        Some(poses)
    } else {
        None
    };
    let ground_truth = poses
        .map(|p| per_frame_trajectory(&p, options.frame_rate_hz, root))
        .transpose()?;
    Ok(Scan {
        root: root.to_path_buf(),
        layout: SequenceLayout::Redwood,
        entries,
        ground_truth,
        layout_camera: None,
        layout_camera_topic: None,
        layout_distortion: None,
        frame_size: None,
        default_depth_factor: MILLIMETRE_DEPTH_FACTOR,
        timestamps_synthesised: true,
        unpaired: 0,
        rotation_deviation: None,
        color_to_depth: None,
    })
}
