//! The TUM RGB-D benchmark layout: `rgb.txt`, `depth.txt`, optional `associations.txt` and
//! `groundtruth.txt`, images in `rgb/` and `depth/`.
//!
//! Colour and depth are paired by nearest timestamp within a maximum difference, exactly as
//! the benchmark's `associate.py` does: every candidate pair closer than the limit is ranked
//! by time difference, pairs are taken greedily from the closest, each image used once, and
//! the result is sorted by colour timestamp.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::camera::PinholeCamera;
use crate::distortion::BrownConrady;
use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use crate::io::camera_file::{CameraFile, CAMERA_FILE_NAME};
use crate::io::images::{write_depth_png, write_rgb_png};
use crate::io::text::{data_lines, parse_f64, read_text, write_atomic, Skips};
use crate::trajectory::Trajectory;

/// The benchmark's default maximum colour–depth time difference, in seconds.
pub const DEFAULT_MAX_TIME_DIFFERENCE_S: f64 = 0.02;
/// The TUM depth factor: raw units per metre.
pub const TUM_DEPTH_FACTOR: f32 = 5000.0;

/// One line of `rgb.txt` or `depth.txt`.
#[derive(Debug, Clone, PartialEq)]
pub struct ListEntry {
    /// Timestamp in seconds.
    pub timestamp_s: f64,
    /// The image path, relative to the sequence folder as written in the list.
    pub relative_path: PathBuf,
    /// The 1-based line of the list that named it.
    pub line: usize,
}

/// Parses an image list (`timestamp filename` per line); timestamps must increase strictly.
pub fn parse_image_list(text: &str, path: &Path) -> Result<Vec<ListEntry>> {
    parse_image_list_with(text, path, &mut Skips::strict())
}

/// [`parse_image_list`] that, given a sink, records bad lines (unparsable, or a timestamp not
/// after the last kept one) there and leaves them out.
pub(crate) fn parse_image_list_with(
    text: &str,
    path: &Path,
    skips: &mut Skips<'_>,
) -> Result<Vec<ListEntry>> {
    let mut entries: Vec<ListEntry> = Vec::new();
    for (line_no, line) in data_lines(text) {
        match parse_list_line(path, line_no, line, entries.last()) {
            Ok(entry) => entries.push(entry),
            Err(e) => skips.skip(e)?,
        }
    }
    Ok(entries)
}

fn parse_list_line(
    path: &Path,
    line_no: usize,
    line: &str,
    previous: Option<&ListEntry>,
) -> Result<ListEntry> {
    let mut fields = line.split_whitespace();
    let (Some(stamp), Some(file)) = (fields.next(), fields.next()) else {
        return Err(Error::parse(
            path,
            line_no,
            "missing column 2 of 2 (timestamp filename)",
        ));
    };
    if let Some(extra) = fields.next() {
        return Err(Error::parse(
            path,
            line_no,
            format!("unexpected extra column {extra:?}: expected `timestamp filename`"),
        ));
    }
    let timestamp_s = parse_f64(path, line_no, stamp)?;
    if let Some(prev) = previous {
        if timestamp_s <= prev.timestamp_s {
            return Err(Error::TimestampOrder {
                path: path.to_path_buf(),
                line: line_no,
                timestamp_s,
                previous_s: prev.timestamp_s,
            });
        }
    }
    Ok(ListEntry {
        timestamp_s,
        relative_path: PathBuf::from(file),
        line: line_no,
    })
}

/// Reads an image list file.
pub fn read_image_list(path: impl AsRef<Path>) -> Result<Vec<ListEntry>> {
    let path = path.as_ref();
    parse_image_list(&read_text(path)?, path)
}

/// Pairs colour and depth entries (both sorted by time) by nearest timestamp, at most
/// `max_difference_s` apart; returns `(rgb_index, depth_index)` sorted by colour time.
pub fn associate(
    rgb: &[ListEntry],
    depth: &[ListEntry],
    max_difference_s: f64,
) -> Vec<(usize, usize)> {
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    for (i, r) in rgb.iter().enumerate() {
        let lo = depth.partition_point(|d| d.timestamp_s < r.timestamp_s - max_difference_s);
        for (j, d) in depth.iter().enumerate().skip(lo) {
            let diff = (d.timestamp_s - r.timestamp_s).abs();
            if d.timestamp_s > r.timestamp_s + max_difference_s {
                break;
            }
            if diff < max_difference_s {
                candidates.push((diff, i, j));
            }
        }
    }
    // Stable order for ties: by difference, then colour index, then depth index.
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut rgb_used = vec![false; rgb.len()];
    let mut depth_used = vec![false; depth.len()];
    let mut pairs = Vec::new();
    for (_, i, j) in candidates {
        if !rgb_used[i] && !depth_used[j] {
            rgb_used[i] = true;
            depth_used[j] = true;
            pairs.push((i, j));
        }
    }
    pairs.sort_unstable();
    pairs
}

/// One line of `associations.txt`: `t_rgb rgb_path t_depth depth_path`.
#[derive(Debug, Clone, PartialEq)]
pub struct Association {
    /// Colour image.
    pub rgb: ListEntry,
    /// Depth image.
    pub depth: ListEntry,
}

/// Parses `associations.txt` (`t_rgb rgb_path t_depth depth_path`, as written by
/// `associate.py rgb.txt depth.txt`; a file written depth-first, recognisable by its
/// `depth/`… and `rgb/`… paths, is read too).
pub fn parse_associations(text: &str, path: &Path) -> Result<Vec<Association>> {
    parse_associations_with(text, path, &mut Skips::strict())
}

/// [`parse_associations`] that, given a sink, records bad lines there and leaves them out.
pub(crate) fn parse_associations_with(
    text: &str,
    path: &Path,
    skips: &mut Skips<'_>,
) -> Result<Vec<Association>> {
    let mut out: Vec<Association> = Vec::new();
    for (line_no, line) in data_lines(text) {
        match parse_association_line(path, line_no, line, out.last()) {
            Ok(a) => out.push(a),
            Err(e) => skips.skip(e)?,
        }
    }
    Ok(out)
}

fn parse_association_line(
    path: &Path,
    line_no: usize,
    line: &str,
    previous: Option<&Association>,
) -> Result<Association> {
    let fields: Vec<&str> = line.split_whitespace().collect();
    if fields.len() != 4 {
        return Err(Error::parse(
            path,
            line_no,
            format!(
                "expected 4 columns (t_rgb rgb_path t_depth depth_path), found {}",
                fields.len()
            ),
        ));
    }
    let a = parse_f64(path, line_no, fields[0])?;
    let b = parse_f64(path, line_no, fields[2])?;
    let entry = |t: f64, p: &str| ListEntry {
        timestamp_s: t,
        relative_path: PathBuf::from(p),
        line: line_no,
    };
    let depth_first = fields[1].starts_with("depth") && fields[3].starts_with("rgb");
    let (rgb, depth) = if depth_first {
        (entry(b, fields[3]), entry(a, fields[1]))
    } else {
        (entry(a, fields[1]), entry(b, fields[3]))
    };
    if let Some(prev) = previous {
        if rgb.timestamp_s <= prev.rgb.timestamp_s {
            return Err(Error::TimestampOrder {
                path: path.to_path_buf(),
                line: line_no,
                timestamp_s: rgb.timestamp_s,
                previous_s: prev.rgb.timestamp_s,
            });
        }
    }
    Ok(Association { rgb, depth })
}

/// Writes frames as a TUM-format sequence folder: `rgb/`, `depth/`, `rgb.txt`, `depth.txt`,
/// `associations.txt`, `camera.toml` and, when given, `groundtruth.txt`.
///
/// Image names are the timestamps with six decimals, as in the benchmark; colour and depth of
/// a frame share the frame's timestamp.
#[derive(Debug)]
pub struct TumWriter {
    root: PathBuf,
    camera: PinholeCamera,
    depth_factor: f32,
    rgb_lines: String,
    depth_lines: String,
    association_lines: String,
    last_timestamp_s: Option<f64>,
    frames: usize,
    distortion: Option<BrownConrady>,
}

impl TumWriter {
    /// Records that the images are distorted by `distortion` (written to `camera.toml`, so that
    /// a reader undistorts them).
    pub fn with_distortion(mut self, distortion: Option<BrownConrady>) -> Self {
        self.distortion = distortion.filter(|d| !d.is_zero());
        self
    }

    /// Creates the folder (and `rgb/`, `depth/`) and prepares to write frames.
    pub fn create(
        root: impl AsRef<Path>,
        camera: PinholeCamera,
        depth_factor: f32,
    ) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        camera.validate()?;
        if !(depth_factor.is_finite() && depth_factor > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "depth factor must be finite and positive, got {depth_factor}"
            )));
        }
        for sub in ["rgb", "depth"] {
            let dir = root.join(sub);
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        let header = |what: &str| format!("# {what}\n# written by pvmap\n# timestamp filename\n");
        Ok(Self {
            root,
            camera,
            depth_factor,
            rgb_lines: header("color images"),
            depth_lines: header("depth maps"),
            association_lines: String::new(),
            last_timestamp_s: None,
            frames: 0,
            distortion: None,
        })
    }

    /// Writes one frame's images; timestamps must increase and sizes match the camera.
    pub fn push(&mut self, frame: &RgbdFrame) -> Result<()> {
        let name = self.write_images(frame)?;
        self.record(frame.timestamp_s, &name)
    }

    /// The image file name of a frame at `timestamp_s` (the same in `rgb/` and `depth/`).
    pub fn image_name(timestamp_s: f64) -> String {
        format!("{timestamp_s:.6}.png")
    }

    /// Writes a frame's colour and depth images without listing them, and returns their file
    /// name; safe to call from several threads at once. Follow with [`TumWriter::record`] in
    /// time order.
    pub fn write_images(&self, frame: &RgbdFrame) -> Result<String> {
        let t = frame.timestamp_s;
        if !t.is_finite() {
            return Err(Error::InvalidArgument(format!(
                "frame timestamp {t} is not finite"
            )));
        }
        if (frame.width(), frame.height()) != (self.camera.width, self.camera.height) {
            return Err(Error::InvalidArgument(format!(
                "frame is {}x{} but the camera is {}x{}",
                frame.width(),
                frame.height(),
                self.camera.width,
                self.camera.height
            )));
        }
        let name = Self::image_name(t);
        write_rgb_png(self.root.join("rgb").join(&name), &frame.rgb)?;
        write_depth_png(
            self.root.join("depth").join(&name),
            &frame.depth_m,
            self.depth_factor,
        )?;
        Ok(name)
    }

    /// Lists a frame whose images [`TumWriter::write_images`] wrote; timestamps must increase.
    pub fn record(&mut self, timestamp_s: f64, name: &str) -> Result<()> {
        let t = timestamp_s;
        if let Some(prev) = self.last_timestamp_s {
            if t.is_nan() || t <= prev {
                return Err(Error::InvalidArgument(format!(
                    "frame timestamp {t} does not follow {prev}"
                )));
            }
        }
        // The listed timestamp keeps full precision; the file name has six decimals.
        let _ = writeln!(self.rgb_lines, "{t} rgb/{name}");
        let _ = writeln!(self.depth_lines, "{t} depth/{name}");
        let _ = writeln!(self.association_lines, "{t} rgb/{name} {t} depth/{name}");
        self.last_timestamp_s = Some(t);
        self.frames += 1;
        Ok(())
    }

    /// The sequence folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Number of frames written so far.
    pub fn len(&self) -> usize {
        self.frames
    }

    /// Whether no frame has been written.
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// Writes the lists, the camera file and the ground truth; returns the folder.
    pub fn finish(self, ground_truth: Option<&Trajectory>) -> Result<PathBuf> {
        write_atomic(&self.root.join("rgb.txt"), self.rgb_lines.as_bytes())?;
        write_atomic(&self.root.join("depth.txt"), self.depth_lines.as_bytes())?;
        write_atomic(
            &self.root.join("associations.txt"),
            self.association_lines.as_bytes(),
        )?;
        let mut camera_file =
            CameraFile::from(&self.camera).with_distortion(self.distortion.as_ref());
        camera_file.depth_factor = Some(self.depth_factor);
        camera_file.write(self.root.join(CAMERA_FILE_NAME))?;
        if let Some(gt) = ground_truth {
            gt.write_tum(self.root.join("groundtruth.txt"))?;
        }
        Ok(self.root)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn list(stamps: &[f64]) -> Vec<ListEntry> {
        stamps
            .iter()
            .enumerate()
            .map(|(i, &t)| ListEntry {
                timestamp_s: t,
                relative_path: PathBuf::from(format!("{i}.png")),
                line: i + 1,
            })
            .collect()
    }

    /// Greedy nearest pairing: each image used once, pairs over the limit rejected.
    #[test]
    fn association_follows_the_benchmark_rule() {
        let rgb = list(&[0.000, 0.033, 0.066, 0.200]);
        let depth = list(&[0.010, 0.030, 0.034, 0.150]);
        // 0.033↔0.034 (0.001) first, then 0.000↔0.010 (0.010); 0.066 has only 0.034 left
        // (0.032 > 0.02) and 0.200's nearest is 0.150 (too far).
        assert_eq!(associate(&rgb, &depth, 0.02), vec![(0, 0), (1, 2)]);
        assert_eq!(associate(&rgb, &depth, 0.0), Vec::<(usize, usize)>::new());
    }

    /// Brute force over all pairs agrees with the windowed search on random lists.
    #[test]
    fn association_matches_brute_force() {
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut rgb_t = vec![0.0];
        let mut depth_t = vec![0.005];
        for _ in 0..300 {
            rgb_t.push(rgb_t.last().unwrap() + 0.01 + 0.04 * next());
            depth_t.push(depth_t.last().unwrap() + 0.01 + 0.04 * next());
        }
        let (rgb, depth) = (list(&rgb_t), list(&depth_t));
        let mut brute: Vec<(f64, usize, usize)> = Vec::new();
        for (i, r) in rgb.iter().enumerate() {
            for (j, d) in depth.iter().enumerate() {
                let diff = (r.timestamp_s - d.timestamp_s).abs();
                if diff < 0.02 {
                    brute.push((diff, i, j));
                }
            }
        }
        brute.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let (mut ru, mut du) = (vec![false; rgb.len()], vec![false; depth.len()]);
        let mut expected = Vec::new();
        for (_, i, j) in brute {
            if !ru[i] && !du[j] {
                ru[i] = true;
                du[j] = true;
                expected.push((i, j));
            }
        }
        expected.sort_unstable();
        assert!(!expected.is_empty());
        assert_eq!(associate(&rgb, &depth, 0.02), expected);
    }

    /// Lists: comments skipped, bad lines named, order enforced.
    #[test]
    fn list_parsing() {
        let p = Path::new("rgb.txt");
        let ok = parse_image_list("# a\n# b\n# c\n1.0 rgb/1.png\n2.0 rgb/2.png\n", p).unwrap();
        assert_eq!(ok.len(), 2);
        assert_eq!(ok[1].line, 5);
        let e = parse_image_list("1.0\n", p).unwrap_err().to_string();
        assert!(e.starts_with("rgb.txt:1: missing column 2"), "{e}");
        let e = parse_image_list("x1.0 a.png\n", p).unwrap_err().to_string();
        assert!(e.starts_with("rgb.txt:1: \"x1.0\" is not a number"), "{e}");
        let e = parse_image_list("2 a.png\n2 b.png\n", p).unwrap_err();
        assert!(matches!(e, Error::TimestampOrder { line: 2, .. }));
    }

    /// associations.txt is read in either column order.
    #[test]
    fn associations_either_order() {
        let p = Path::new("associations.txt");
        let a = parse_associations("1 rgb/a.png 1.01 depth/a.png\n", p).unwrap();
        let b = parse_associations("1.01 depth/a.png 1 rgb/a.png\n", p).unwrap();
        assert_eq!(a, b);
        assert!(parse_associations("1 rgb/a.png 1.01\n", p).is_err());
    }
}
