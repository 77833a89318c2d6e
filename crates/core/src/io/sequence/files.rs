//! File helpers the layouts share: existence checks, numbered image files, per-frame
//! trajectories, small text matrices.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::text::{data_lines, parse_numbers, read_text, Skips};
use crate::se3::Se3;
use crate::trajectory::{StampedPose, Trajectory};

/// Whether `path` exists; a missing one is skipped (`Ok(false)`) or an error.
pub(crate) fn check_exists(
    path: &Path,
    list: &Path,
    line: usize,
    skips: &mut Skips<'_>,
) -> Result<bool> {
    if path.is_file() {
        Ok(true)
    } else {
        skips.skip(Error::MissingFile {
            path: path.to_path_buf(),
            referenced_by: Some((list.to_path_buf(), line)),
        })?;
        Ok(false)
    }
}

/// The number in a file name (`00012.png` → 12, `frame-000003.color.png` → 3), for ordering.
pub(crate) fn frame_number(name: &str) -> Option<u64> {
    let digits: String = name
        .chars()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(|c| c.is_ascii_digit())
        .collect();
    digits.parse().ok()
}

/// Image files in `dir` with one of `extensions`, ordered by the number in their name, then
/// by name.
pub(crate) fn numbered_images(dir: &Path, extensions: &[&str]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for item in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let item = item.map_err(|e| Error::io(dir, e))?;
        let path = item.path();
        let matches = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| extensions.iter().any(|x| x.eq_ignore_ascii_case(e)));
        if matches && path.is_file() {
            files.push(path);
        }
    }
    files.sort_by_cached_key(|p| {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        (frame_number(&name), name)
    });
    Ok(files)
}

/// A trajectory from per-frame poses, stamped at the synthesised frame times.
pub(crate) fn per_frame_trajectory(
    poses: &[(usize, Se3)],
    frame_rate_hz: f64,
    root: &Path,
) -> Result<Trajectory> {
    let mut sorted: Vec<(usize, Se3)> = poses.to_vec();
    sorted.sort_by_key(|p| p.0);
    if let Some(w) = sorted.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(Error::format(
            root,
            format!("ground truth lists frame {} twice", w[0].0),
        ));
    }
    Trajectory::new(
        sorted
            .into_iter()
            .map(|(i, pose)| StampedPose {
                timestamp_s: i as f64 / frame_rate_hz,
                world_from_camera: pose,
            })
            .collect(),
    )
}

/// Reads a whitespace-separated matrix of `R × C` numbers.
pub(crate) fn read_matrix<const R: usize, const C: usize>(path: &Path) -> Result<[[f64; C]; R]> {
    let text = read_text(path)?;
    let rows: Vec<(usize, &str)> = data_lines(&text).collect();
    if rows.len() != R {
        return Err(Error::format(
            path,
            format!("expected a {R}x{C} matrix, found {} rows", rows.len()),
        ));
    }
    let mut out = [[0.0; C]; R];
    for (slot, (line_no, line)) in out.iter_mut().zip(rows) {
        *slot = parse_numbers::<C>(path, line_no, line, "one matrix row")?;
    }
    Ok(out)
}
