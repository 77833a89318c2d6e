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

use crate::error::{Error, Result};
use crate::image::RgbImage;
use crate::io::sequence::{
    frame_number, numbered_images, per_frame_trajectory, read_matrix, FrameEntry, Scan,
    SequenceLayout, SequenceOptions, MILLIMETRE_DEPTH_FACTOR,
};
use crate::se3;

/// Whether `root` looks like a ScanNet export: `color/`, `depth/`, and `intrinsic/` or `pose/`.
pub(super) fn is_scannet(root: &Path) -> bool {
    root.join("color").is_dir()
        && root.join("depth").is_dir()
        && (root.join("intrinsic").is_dir() || root.join("pose").is_dir())
}

/// Maps colour pixels of one camera into the pixel grid of another that looks along the same
/// axis (same centre and orientation, other intrinsics and size): the resampling of ScanNet's
/// colour into its depth camera.
#[derive(Debug, Clone, PartialEq)]
pub struct ColorToDepth {
    color_size: (u32, u32),
    depth_size: (u32, u32),
    /// The colour column read for each depth column (the homography is axis-aligned).
    source_u: Vec<f32>,
    /// The colour row read for each depth row.
    source_v: Vec<f32>,
}

impl ColorToDepth {
    /// The resampling from a colour camera `color_k` of `color_size` into a depth camera
    /// `depth_k` of `depth_size` (both K matrices without skew).
    pub fn new(
        color_k: &Matrix3<f64>,
        color_size: (u32, u32),
        depth_k: &Matrix3<f64>,
        depth_size: (u32, u32),
    ) -> Result<Self> {
        for (name, k) in [("colour", color_k), ("depth", depth_k)] {
            if !(k.iter().all(|v| v.is_finite()) && k[(0, 0)] != 0.0 && k[(1, 1)] != 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "{name} intrinsics {k} are not a camera"
                )));
            }
        }
        let source_u = (0..depth_size.0)
            .map(|u| {
                let x = (f64::from(u) - depth_k[(0, 2)]) / depth_k[(0, 0)];
                (color_k[(0, 0)] * x + color_k[(0, 2)]) as f32
            })
            .collect();
        let source_v = (0..depth_size.1)
            .map(|v| {
                let y = (f64::from(v) - depth_k[(1, 2)]) / depth_k[(1, 1)];
                (color_k[(1, 1)] * y + color_k[(1, 2)]) as f32
            })
            .collect();
        Ok(Self {
            color_size,
            depth_size,
            source_u,
            source_v,
        })
    }

    /// The colour images' size this resampling expects.
    pub fn color_size(&self) -> (u32, u32) {
        self.color_size
    }

    /// The size of the images it makes (the depth camera's).
    pub fn depth_size(&self) -> (u32, u32) {
        self.depth_size
    }

    /// Where depth pixel `(u, v)` reads the colour image.
    pub fn source(&self, u: u32, v: u32) -> Option<(f32, f32)> {
        Some((
            *self.source_u.get(u as usize)?,
            *self.source_v.get(v as usize)?,
        ))
    }

    /// The colour image `rgb` (read from `path`, named in errors) seen by the depth camera:
    /// bilinear, black outside the colour image.
    pub fn resample(&self, rgb: &RgbImage, path: &Path) -> Result<RgbImage> {
        if rgb.dimensions() != self.color_size {
            return Err(Error::format(
                path,
                format!(
                    "colour image is {}x{}, but the colour intrinsics are for {}x{}",
                    rgb.width(),
                    rgb.height(),
                    self.color_size.0,
                    self.color_size.1
                ),
            ));
        }
        let (w, h) = (self.color_size.0 as usize, self.color_size.1 as usize);
        let pixels = rgb.as_slice();
        // Per column: the left neighbour and its weight (None: outside the colour image).
        let column = |s: f32, n: usize| -> Option<(usize, usize, f32)> {
            if !(s > -0.5 && s < n as f32 - 0.5) {
                return None;
            }
            let s = s.clamp(0.0, (n - 1) as f32);
            let i = (s.floor() as usize).min(n.saturating_sub(2));
            Some((i, (i + 1).min(n - 1), s - i as f32))
        };
        let columns: Vec<_> = self.source_u.iter().map(|&s| column(s, w)).collect();
        let mut out = Vec::with_capacity(self.depth_size.0 as usize * self.depth_size.1 as usize);
        for &sv in &self.source_v {
            let Some((r0, r1, av)) = column(sv, h) else {
                out.extend(std::iter::repeat_n([0u8; 3], columns.len()));
                continue;
            };
            for c in &columns {
                let Some((c0, c1, au)) = *c else {
                    out.push([0; 3]);
                    continue;
                };
                let (p00, p01) = (pixels[r0 * w + c0], pixels[r0 * w + c1]);
                let (p10, p11) = (pixels[r1 * w + c0], pixels[r1 * w + c1]);
                let mut px = [0u8; 3];
                for k in 0..3 {
                    let top = f32::from(p00[k]) * (1.0 - au) + f32::from(p01[k]) * au;
                    let bottom = f32::from(p10[k]) * (1.0 - au) + f32::from(p11[k]) * au;
                    px[k] = (top * (1.0 - av) + bottom * av).round().clamp(0.0, 255.0) as u8;
                }
                out.push(px);
            }
        }
        RgbImage::from_vec(self.depth_size.0, self.depth_size.1, out)
    }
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
            let rows = read_matrix::<4, 4>(&pose_path)?;
            let m = Matrix4::from_fn(|r, c| rows[r][c]);
            // ScanNet writes -inf where its reconstruction has no pose for the frame.
            if m.iter().all(|v| v.is_finite()) {
                let (pose, deviation) = se3::pose_from_matrix_with_deviation(&m)
                    .map_err(|msg| Error::format(&pose_path, msg))?;
                rotation_deviation = Some(rotation_deviation.unwrap_or(0.0).max(deviation));
                poses.push((index, pose));
            } else if m.iter().any(|v| v.is_nan() || *v == f64::INFINITY) {
                return Err(Error::format(
                    &pose_path,
                    "pose has NaN or +inf entries (ScanNet marks a frame without a pose by -inf)",
                ));
            }
        }
        entries.push(FrameEntry {
            timestamp_s: index as f64 / options.frame_rate_hz,
            depth_timestamp_s: None,
            rgb_path,
            depth_path,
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
            let color_size = image_size(&first.rgb_path)?;
            let depth_size = image_size(&first.depth_path)?;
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
        default_depth_factor: MILLIMETRE_DEPTH_FACTOR,
        timestamps_synthesised: true,
        unpaired: 0,
        rotation_deviation,
        color_to_depth,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ScanNet's own intrinsics: the resampling maps the depth principal point onto the colour
    /// principal point and scales by the focal-length ratio, and a colour pattern that is a
    /// linear function of the colour pixel comes back as that function of the mapped pixel.
    #[test]
    fn resampling_follows_the_homography() {
        let color_k = Matrix3::new(1170.19, 0.0, 647.75, 0.0, 1170.19, 483.75, 0.0, 0.0, 1.0);
        let depth_k = Matrix3::new(577.59, 0.0, 318.91, 0.0, 578.73, 242.68, 0.0, 0.0, 1.0);
        let map = ColorToDepth::new(&color_k, (1296, 968), &depth_k, (640, 480)).unwrap();
        let (su, sv) = map.source(100, 200).unwrap();
        let expect_u = 1170.19 * (100.0 - 318.91) / 577.59 + 647.75;
        let expect_v = 1170.19 * (200.0 - 242.68) / 578.73 + 483.75;
        assert!((f64::from(su) - expect_u).abs() < 1e-3);
        assert!((f64::from(sv) - expect_v).abs() < 1e-3);
        // Red = column / 6, green = row / 4: linear, so bilinear sampling is exact up to rounding.
        let rgb = RgbImage::from_fn(1296, 968, |u, v| [(u / 6) as u8, (v / 4) as u8, 7]);
        let out = map.resample(&rgb, Path::new("c.jpg")).unwrap();
        assert_eq!(out.dimensions(), (640, 480));
        for (u, v) in [(10u32, 10u32), (320, 240), (630, 470), (100, 200)] {
            let (su, sv) = map.source(u, v).unwrap();
            let px = out.get(u, v).unwrap();
            assert!(
                (f32::from(px[0]) - su / 6.0).abs() <= 1.5,
                "{u} {v}: {px:?} {su}"
            );
            assert!(
                (f32::from(px[1]) - sv / 4.0).abs() <= 1.5,
                "{u} {v}: {px:?} {sv}"
            );
            assert_eq!(px[2], 7);
        }
        // Depth pixel (0, 0) sees above the colour image's first row: black.
        assert!(map.source(0, 0).unwrap().1 < -0.5);
        assert_eq!(out.get(0, 0).unwrap(), &[0, 0, 0]);
        // A colour image of another size is refused, naming it.
        let e = map
            .resample(&RgbImage::filled(640, 480, [0; 3]), Path::new("c.jpg"))
            .unwrap_err();
        assert!(
            e.to_string().contains("c.jpg") && e.to_string().contains("1296x968"),
            "{e}"
        );
    }
}
