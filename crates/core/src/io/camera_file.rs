//! `camera.toml`: intrinsics (and optionally the depth factor) stored beside a sequence.
//!
//! ```toml
//! fx = 525.0
//! fy = 525.0
//! cx = 319.5
//! cy = 239.5
//! width = 640
//! height = 480
//! depth_factor = 5000.0   # optional: raw depth units per metre
//! # optional: Brown–Conrady lens distortion, OpenCV's order and meaning (pvmap_core::distortion)
//! k1 = 0.2624
//! k2 = -0.9531
//! p1 = -0.0054
//! p2 = 0.0026
//! k3 = 1.1633
//! ```
//!
//! Coefficients left out are zero; a file with none describes an undistorted camera.
//!
//! A sensor whose colour camera is not registered to its depth camera (a raw Kinect, as in
//! 7-Scenes) gives the colour camera in a `[color]` table; the top-level intrinsics are then
//! the depth camera's, and colour is resampled into it when frames are loaded
//! ([`crate::io::color_to_depth::ColorToDepth`]):
//!
//! ```toml
//! [color]
//! fx = 525.0
//! fy = 525.0
//! cx = 320.0
//! cy = 240.0
//! width = 640
//! height = 480
//! # optional: a point in depth-camera coordinates, in colour-camera coordinates (4×4,
//! # row-major); absent: the two share their centre and orientation
//! color_from_depth = [[1, 0, 0, -0.025], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::camera::PinholeCamera;
use crate::distortion::BrownConrady;
use crate::error::{Error, Result};
use crate::io::color_to_depth::ColorToDepth;
use crate::io::text::{read_text, write_atomic};

/// The file name pvmap looks for beside a sequence.
pub const CAMERA_FILE_NAME: &str = "camera.toml";

/// The contents of a `camera.toml`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraFile {
    /// Focal length along u, in pixels.
    pub fx: f64,
    /// Focal length along v, in pixels.
    pub fy: f64,
    /// Principal point u, in pixels.
    pub cx: f64,
    /// Principal point v, in pixels.
    pub cy: f64,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Raw depth units per metre, if the file says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_factor: Option<f32>,
    /// Radial distortion coefficient of r² (0 if absent).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub k1: f64,
    /// Radial distortion coefficient of r⁴ (0 if absent).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub k2: f64,
    /// First tangential distortion coefficient (0 if absent).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub p1: f64,
    /// Second tangential distortion coefficient (0 if absent).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub p2: f64,
    /// Radial distortion coefficient of r⁶ (0 if absent).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub k3: f64,
    /// The colour camera, where it is not the depth camera.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color: Option<ColorCamera>,
}

/// The `[color]` table: a colour camera distinct from the depth camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColorCamera {
    /// Focal length along u, in pixels.
    pub fx: f64,
    /// Focal length along v, in pixels.
    pub fy: f64,
    /// Principal point u, in pixels.
    pub cx: f64,
    /// Principal point v, in pixels.
    pub cy: f64,
    /// Colour image width in pixels.
    pub width: u32,
    /// Colour image height in pixels.
    pub height: u32,
    /// `color_from_depth` as a 4×4 row-major matrix; absent: the identity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color_from_depth: Option<[[f64; 4]; 4]>,
}

impl ColorCamera {
    /// The resampling of this colour camera into the depth camera `depth` (named `path` in
    /// errors).
    pub fn resampling(&self, depth: &PinholeCamera, path: &Path) -> Result<ColorToDepth> {
        let color = PinholeCamera::new(self.fx, self.fy, self.cx, self.cy, self.width, self.height)
            .map_err(|e| Error::format(path, format!("[color]: {e}")))?;
        let k = |c: &PinholeCamera| {
            nalgebra::Matrix3::new(c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0)
        };
        let sizes = ((color.width, color.height), (depth.width, depth.height));
        match self.color_from_depth {
            None => ColorToDepth::new(&k(&color), sizes.0, &k(depth), sizes.1),
            Some(rows) => {
                let m = nalgebra::Matrix4::from_fn(|r, c| rows[r][c]);
                let extrinsic = crate::se3::pose_from_matrix(&m).map_err(|msg| {
                    Error::format(path, format!("[color] color_from_depth: {msg}"))
                })?;
                ColorToDepth::with_extrinsic(&k(&color), sizes.0, &k(depth), sizes.1, extrinsic)
            }
        }
        .map_err(|e| Error::format(path, e.to_string()))
    }
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl CameraFile {
    /// The camera, validated.
    pub fn camera(&self) -> Result<PinholeCamera> {
        PinholeCamera::new(self.fx, self.fy, self.cx, self.cy, self.width, self.height)
    }

    /// The lens distortion the file states, if any coefficient is non-zero.
    pub fn distortion(&self) -> Result<Option<BrownConrady>> {
        let d = BrownConrady::new([self.k1, self.k2, self.p1, self.p2, self.k3])?;
        Ok((!d.is_zero()).then_some(d))
    }

    /// The same file with `distortion`'s coefficients (none: all zero).
    pub fn with_distortion(mut self, distortion: Option<&BrownConrady>) -> Self {
        let [k1, k2, p1, p2, k3] = distortion.map(|d| d.coefficients()).unwrap_or_default();
        (self.k1, self.k2, self.p1, self.p2, self.k3) = (k1, k2, p1, p2, k3);
        self
    }

    /// Reads and validates a camera file.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::parse(&read_text(path)?, path)
    }

    /// Parses and validates camera-file text; `path` names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let file: CameraFile = toml::from_str(text).map_err(|e| {
            let line = e
                .span()
                .map(|s| text[..s.start.min(text.len())].lines().count().max(1))
                .unwrap_or(0);
            Error::parse(path, line, e.message().to_string())
        })?;
        // A camera with a NaN or infinite field is not a camera (validated below); neither is
        // a non-positive depth factor.
        file.camera()
            .map_err(|e| Error::format(path, e.to_string()))?;
        file.distortion()
            .map_err(|e| Error::format(path, e.to_string()))?;
        if let Some(color) = &file.color {
            color.resampling(
                &file
                    .camera()
                    .map_err(|e| Error::format(path, e.to_string()))?,
                path,
            )?;
        }
        if let Some(f) = file.depth_factor {
            if !(f.is_finite() && f > 0.0) {
                return Err(Error::format(
                    path,
                    format!("depth_factor = {f} must be finite and positive"),
                ));
            }
        }
        Ok(file)
    }

    /// Writes the camera file atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let text = toml::to_string(self)
            .map_err(|e| Error::format(path, format!("cannot encode camera: {e}")))?;
        write_atomic(path, text.as_bytes())
    }
}

impl From<&PinholeCamera> for CameraFile {
    fn from(c: &PinholeCamera) -> Self {
        Self {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            width: c.width,
            height: c.height,
            depth_factor: None,
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
            k3: 0.0,
            color: None,
        }
    }
}
