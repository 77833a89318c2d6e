//! Timestamped camera trajectories, and their file formats.
//!
//! - TUM: one pose a line, `timestamp tx ty tz qx qy qz qw` of `world_from_camera`; `#` comments.
//! - Redwood / Open3D `.log`: five lines a pose, `i j n` then the four rows of the 4×4
//!   `world_from_camera` matrix. It has no timestamps; pvmap keeps the frame id `j`.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Matrix4;

use crate::error::{Error, Result};
use crate::io::text::{data_lines, parse_numbers, read_text, write_atomic, Skips};
use crate::se3::{self, Se3};

/// One pose of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedPose {
    /// Time in seconds (TUM: since the Unix epoch).
    pub timestamp_s: f64,
    /// The camera's pose.
    pub world_from_camera: Se3,
}

/// A trajectory: poses with strictly increasing, finite timestamps.
///
/// A file that repeats a timestamp (the official TUM fr2/desk ground truth has two poses at
/// 1311868229.576) keeps the first pose of each timestamp, as `evo` does, and counts the others
/// in [`Trajectory::repeated_timestamps_dropped`]. A timestamp that goes backwards is an error.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    poses: Vec<StampedPose>,
    repeated_dropped: usize,
}

impl Trajectory {
    /// A trajectory from poses; fails unless timestamps are finite and strictly increasing.
    pub fn new(poses: Vec<StampedPose>) -> Result<Self> {
        if let Some(p) = poses.iter().find(|p| !p.timestamp_s.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "trajectory timestamp {} is not finite",
                p.timestamp_s
            )));
        }
        for (i, pair) in poses.windows(2).enumerate() {
            if pair[1].timestamp_s <= pair[0].timestamp_s {
                return Err(Error::InvalidArgument(format!(
                    "trajectory timestamps must increase: pose {} at {} s follows {} s",
                    i + 1,
                    pair[1].timestamp_s,
                    pair[0].timestamp_s
                )));
            }
        }
        Ok(Self {
            poses,
            repeated_dropped: 0,
        })
    }

    /// Poses left out when the trajectory was read because their timestamp repeated the one
    /// before (the first pose of a timestamp is kept).
    pub fn repeated_timestamps_dropped(&self) -> usize {
        self.repeated_dropped
    }

    /// The poses, in time order.
    pub fn poses(&self) -> &[StampedPose] {
        &self.poses
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether there are no poses.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Time from the first to the last pose, in seconds (0 for fewer than two poses).
    pub fn duration_s(&self) -> f64 {
        match (self.poses.first(), self.poses.last()) {
            (Some(a), Some(b)) => b.timestamp_s - a.timestamp_s,
            _ => 0.0,
        }
    }

    /// The pose at `timestamp_s`, interpolated between its neighbours; `None` outside the
    /// trajectory's time span, or across a gap longer than `max_gap_s` between the neighbours.
    pub fn interpolate(&self, timestamp_s: f64, max_gap_s: f64) -> Option<Se3> {
        let next = self.poses.partition_point(|p| p.timestamp_s < timestamp_s);
        let after = self.poses.get(next)?;
        if after.timestamp_s == timestamp_s {
            return Some(after.world_from_camera);
        }
        let before = self.poses.get(next.checked_sub(1)?)?;
        let gap = after.timestamp_s - before.timestamp_s;
        if gap > max_gap_s {
            return None;
        }
        let alpha = (timestamp_s - before.timestamp_s) / gap;
        Some(se3::interpolate(
            &before.world_from_camera,
            &after.world_from_camera,
            alpha,
        ))
    }

    /// The pose nearest in time to `timestamp_s`, if within `max_difference_s`.
    pub fn nearest(&self, timestamp_s: f64, max_difference_s: f64) -> Option<&StampedPose> {
        let next = self.poses.partition_point(|p| p.timestamp_s < timestamp_s);
        let candidates = [next.checked_sub(1), Some(next)];
        candidates
            .into_iter()
            .flatten()
            .filter_map(|i| self.poses.get(i))
            .map(|p| ((p.timestamp_s - timestamp_s).abs(), p))
            .filter(|(d, _)| *d <= max_difference_s)
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, p)| p)
    }

    /// Parses TUM trajectory text; `path` names the source in errors.
    pub fn parse_tum(text: &str, path: &Path) -> Result<Self> {
        Self::parse_tum_with(text, path, &mut Skips::strict())
    }

    /// [`Trajectory::parse_tum`] that, given a sink, records bad lines there and leaves them
    /// out.
    pub(crate) fn parse_tum_with(text: &str, path: &Path, skips: &mut Skips<'_>) -> Result<Self> {
        let mut poses: Vec<StampedPose> = Vec::new();
        let mut repeated_dropped = 0;
        for (line_no, line) in data_lines(text) {
            match parse_tum_line(path, line_no, line, poses.last()) {
                Ok(p) if poses.last().is_some_and(|q| q.timestamp_s == p.timestamp_s) => {
                    repeated_dropped += 1;
                }
                Ok(p) => poses.push(p),
                Err(e) => skips.skip(e)?,
            }
        }
        Ok(Self {
            poses,
            repeated_dropped,
        })
    }

    /// Reads a TUM trajectory file.
    pub fn read_tum(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::parse_tum(&read_text(path)?, path)
    }

    /// The trajectory as TUM text, with a comment header. Numbers use the shortest
    /// representation that reads back to the same `f64`, so write → read is exact.
    pub fn to_tum_string(&self) -> String {
        let mut out = String::from("# timestamp tx ty tz qx qy qz qw\n");
        for p in &self.poses {
            let v = se3::tum_from_pose(&p.world_from_camera);
            // Writing to a String cannot fail.
            let _ = writeln!(
                out,
                "{} {} {} {} {} {} {} {}",
                p.timestamp_s, v[0], v[1], v[2], v[3], v[4], v[5], v[6]
            );
        }
        out
    }

    /// Writes a TUM trajectory file atomically.
    pub fn write_tum(&self, path: impl AsRef<Path>) -> Result<()> {
        write_atomic(path.as_ref(), self.to_tum_string().as_bytes())
    }
}

/// One entry of a Redwood/Open3D `.log` file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogEntry {
    /// The metadata line `i j n`: for a trajectory, `j` is the frame index.
    pub metadata: [i64; 3],
    /// The 4×4 camera-to-world transform.
    pub world_from_camera: Se3,
}

/// Parses Redwood/Open3D `.log` text; `path` names the source in errors.
pub fn parse_log(text: &str, path: &Path) -> Result<Vec<LogEntry>> {
    let lines: Vec<(usize, &str)> = data_lines(text).collect();
    if !lines.len().is_multiple_of(5) {
        let last = lines.last().map(|l| l.0).unwrap_or(0);
        return Err(Error::parse(
            path,
            last,
            format!(
                "a .log file has five lines per pose, but {} data lines is not a multiple of five \
                 (truncated file?)",
                lines.len()
            ),
        ));
    }
    lines
        .chunks_exact(5)
        .map(|chunk| {
            let (meta_line, meta) = chunk[0];
            let ids = parse_numbers::<3>(path, meta_line, meta, "i j n")?;
            let mut metadata = [0i64; 3];
            for (slot, v) in metadata.iter_mut().zip(ids) {
                if v.fract() != 0.0 {
                    return Err(Error::parse(
                        path,
                        meta_line,
                        format!("frame id {v} is not an integer"),
                    ));
                }
                *slot = v as i64;
            }
            let mut m = Matrix4::zeros();
            for (row, &(line_no, line)) in chunk[1..].iter().enumerate() {
                let values = parse_numbers::<4>(path, line_no, line, "one matrix row")?;
                for (col, v) in values.into_iter().enumerate() {
                    m[(row, col)] = v;
                }
            }
            let world_from_camera =
                se3::pose_from_matrix(&m).map_err(|msg| Error::parse(path, chunk[1].0, msg))?;
            Ok(LogEntry {
                metadata,
                world_from_camera,
            })
        })
        .collect()
}

/// Reads a Redwood/Open3D `.log` file.
pub fn read_log(path: impl AsRef<Path>) -> Result<Vec<LogEntry>> {
    let path = path.as_ref();
    parse_log(&read_text(path)?, path)
}

/// Writes a Redwood/Open3D `.log` file atomically.
pub fn write_log(path: impl AsRef<Path>, entries: &[LogEntry]) -> Result<()> {
    let mut out = String::new();
    for e in entries {
        let [i, j, n] = e.metadata;
        let _ = writeln!(out, "{i} {j} {n}");
        let m = e.world_from_camera.to_homogeneous();
        for row in 0..4 {
            let _ = writeln!(
                out,
                "{} {} {} {}",
                m[(row, 0)],
                m[(row, 1)],
                m[(row, 2)],
                m[(row, 3)]
            );
        }
    }
    write_atomic(path.as_ref(), out.as_bytes())
}

fn parse_tum_line(
    path: &Path,
    line_no: usize,
    line: &str,
    previous: Option<&StampedPose>,
) -> Result<StampedPose> {
    let [t, tx, ty, tz, qx, qy, qz, qw] =
        parse_numbers::<8>(path, line_no, line, "timestamp tx ty tz qx qy qz qw")?;
    if let Some(prev) = previous {
        // An equal timestamp is a repeat the caller drops; only going backwards is an error.
        if t < prev.timestamp_s {
            return Err(Error::TimestampOrder {
                path: path.to_path_buf(),
                line: line_no,
                timestamp_s: t,
                previous_s: prev.timestamp_s,
            });
        }
    }
    let world_from_camera = se3::pose_from_tum([tx, ty, tz, qx, qy, qz, qw])
        .map_err(|m| Error::parse(path, line_no, m))?;
    Ok(StampedPose {
        timestamp_s: t,
        world_from_camera,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    fn traj(stamps: &[f64]) -> Trajectory {
        Trajectory::new(
            stamps
                .iter()
                .map(|&t| StampedPose {
                    timestamp_s: t,
                    world_from_camera: Isometry3::new(
                        Vector3::new(t, 2.0 * t, 0.0),
                        Vector3::new(0.0, 0.0, 0.1 * t),
                    ),
                })
                .collect(),
        )
        .unwrap()
    }

    /// Interpolation is exact on a pose that moves linearly in translation and angle.
    #[test]
    fn interpolation_matches_linear_motion() {
        let t = traj(&[0.0, 1.0, 2.0]);
        let p = t.interpolate(1.25, 2.0).unwrap();
        assert!((p.translation.vector - Vector3::new(1.25, 2.5, 0.0)).norm() < 1e-12);
        assert!((p.rotation.angle() - 0.125).abs() < 1e-12);
        assert!(t.interpolate(-0.1, 2.0).is_none());
        assert!(t.interpolate(2.1, 2.0).is_none());
        assert!(
            t.interpolate(0.5, 0.5).is_none(),
            "gap of 1 s exceeds 0.5 s"
        );
        assert_eq!(
            t.interpolate(2.0, 2.0),
            Some(t.poses()[2].world_from_camera)
        );
    }

    /// Nearest pose respects the maximum difference.
    #[test]
    fn nearest_pose() {
        let t = traj(&[0.0, 1.0, 2.0]);
        assert_eq!(t.nearest(1.4, 0.5).unwrap().timestamp_s, 1.0);
        assert_eq!(t.nearest(1.6, 0.5).unwrap().timestamp_s, 2.0);
        assert!(t.nearest(5.0, 0.5).is_none());
    }

    /// Timestamps out of order are refused in `new` and in files, naming the line.
    #[test]
    fn out_of_order_timestamps() {
        assert!(
            Trajectory::new(traj(&[1.0, 2.0]).poses().iter().rev().copied().collect()).is_err()
        );
        let text = "# c\n1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n";
        let e = Trajectory::parse_tum(text, Path::new("gt.txt")).unwrap_err();
        assert!(matches!(e, Error::TimestampOrder { line: 3, .. }), "{e}");
    }

    /// A repeated timestamp (as in TUM fr2/desk's ground truth) keeps the first pose and is
    /// counted; the poses after it still read.
    #[test]
    fn repeated_timestamps_keep_the_first_pose() {
        let text =
            "1 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 1\n2 5 0 0 0 0 0 1\n2 6 0 0 0 0 0 1\n3 2 0 0 0 0 0 1\n";
        let t = Trajectory::parse_tum(text, Path::new("gt.txt")).unwrap();
        assert_eq!(t.len(), 3);
        assert_eq!(t.repeated_timestamps_dropped(), 2);
        assert_eq!(t.poses()[1].world_from_camera.translation.vector.x, 1.0);
        assert_eq!(t.poses()[2].timestamp_s, 3.0);
    }

    /// A truncated .log file is refused.
    #[test]
    fn truncated_log() {
        let text = "0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n";
        assert!(parse_log(text, Path::new("t.log")).is_err());
    }
}
