//! The TUM RGB-D layout: `rgb.txt` and `depth.txt` (or `associations.txt`), timestamps from
//! the lists, `groundtruth.txt`.

use std::path::Path;

use super::{check_exists, FrameEntry, ImageSource, Scan, SequenceLayout, SequenceOptions};
use crate::error::{Error, Result};
use crate::io::text::{read_text, Skips};
use crate::io::tum::{associate, parse_associations_with, parse_image_list_with, TUM_DEPTH_FACTOR};
use crate::trajectory::Trajectory;

pub(super) fn scan(root: &Path, options: &SequenceOptions, skips: &mut Skips<'_>) -> Result<Scan> {
    let assoc_path = root.join("associations.txt");
    let rgb_path = root.join("rgb.txt");
    let depth_path = root.join("depth.txt");
    let mut entries = Vec::new();
    let mut unpaired = 0;
    if assoc_path.is_file() {
        for a in parse_associations_with(&read_text(&assoc_path)?, &assoc_path, skips)? {
            let rgb = root.join(&a.rgb.relative_path);
            let depth = root.join(&a.depth.relative_path);
            if !(check_exists(&rgb, &assoc_path, a.rgb.line, skips)?
                && check_exists(&depth, &assoc_path, a.depth.line, skips)?)
            {
                continue;
            }
            entries.push(FrameEntry {
                timestamp_s: a.rgb.timestamp_s,
                depth_timestamp_s: Some(a.depth.timestamp_s),
                rgb: ImageSource::File(rgb),
                depth: ImageSource::File(depth),
            });
        }
    } else {
        if !depth_path.is_file() {
            return Err(Error::MissingFile {
                path: depth_path,
                referenced_by: None,
            });
        }
        let rgb_list = parse_image_list_with(&read_text(&rgb_path)?, &rgb_path, skips)?;
        let depth_list = parse_image_list_with(&read_text(&depth_path)?, &depth_path, skips)?;
        for (list, entries) in [(&rgb_path, &rgb_list), (&depth_path, &depth_list)] {
            if entries.is_empty() {
                return Err(Error::EmptySequence {
                    path: root.to_path_buf(),
                    reason: format!("{} lists no images", list.display()),
                });
            }
        }
        let pairs = associate(&rgb_list, &depth_list, options.max_time_difference_s);
        unpaired = rgb_list.len() + depth_list.len() - 2 * pairs.len();
        for (i, j) in pairs {
            let (r, d) = (&rgb_list[i], &depth_list[j]);
            let rgb = root.join(&r.relative_path);
            let depth = root.join(&d.relative_path);
            if !(check_exists(&rgb, &rgb_path, r.line, skips)?
                && check_exists(&depth, &depth_path, d.line, skips)?)
            {
                continue;
            }
            entries.push(FrameEntry {
                timestamp_s: r.timestamp_s,
                depth_timestamp_s: Some(d.timestamp_s),
                rgb: ImageSource::File(rgb),
                depth: ImageSource::File(depth),
            });
        }
    }
    let gt_path = root.join("groundtruth.txt");
    let ground_truth = if gt_path.is_file() {
        Some(Trajectory::parse_tum_with(
            &read_text(&gt_path)?,
            &gt_path,
            skips,
        )?)
    } else {
        None
    };
    Ok(Scan {
        root: root.to_path_buf(),
        layout: SequenceLayout::Tum,
        entries,
        ground_truth,
        layout_camera: None,
        layout_camera_topic: None,
        layout_distortion: None,
        frame_size: None,
        default_depth_factor: TUM_DEPTH_FACTOR,
        timestamps_synthesised: false,
        unpaired,
        rotation_deviation: None,
        color_to_depth: None,
    })
}
