//! The pinhole camera model.
//!
//! Convention: the camera frame has x right, y down, z forward (the optical frame). Pixel
//! coordinates `(u, v)` have `u` along image columns and `v` along rows, with the centre of
//! the top-left pixel at `(0, 0)` (the convention of the TUM benchmark and OpenCV, where
//! `cx = 319.5` is the middle of a 640-pixel row).
//!
//! ```text
//! u = fx · x / z + cx        x = (u − cx) · z / fx
//! v = fy · y / z + cy        y = (v − cy) · z / fy
//! ```
//!
//! Focal lengths may be negative: ICL-NUIM publishes `fy = −480`, which flips the image's
//! vertical axis relative to the camera's y. They must be finite and non-zero.

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::distortion::BrownConrady;
use crate::error::{Error, Result};

/// A pinhole camera without distortion: focal lengths and principal point in pixels, and the
/// image size it was calibrated for.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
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
}

/// A named set of intrinsics that pvmap knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraPreset {
    /// TUM RGB-D freiburg1 colour camera (517.3, 516.5, 318.6, 255.3).
    Freiburg1,
    /// TUM RGB-D freiburg2 colour camera (520.9, 521.0, 325.1, 249.7).
    Freiburg2,
    /// TUM RGB-D freiburg3 colour camera (535.4, 539.2, 320.1, 247.6).
    Freiburg3,
    /// The PrimeSense / Kinect default (525, 525, 319.5, 239.5), also the TUM registered-depth
    /// intrinsics and the Redwood intrinsics.
    PrimeSense,
}

impl CameraPreset {
    /// Every preset, in a stable order.
    pub const ALL: [CameraPreset; 4] = [
        CameraPreset::Freiburg1,
        CameraPreset::Freiburg2,
        CameraPreset::Freiburg3,
        CameraPreset::PrimeSense,
    ];

    /// The preset's name as accepted by [`CameraPreset::from_name`].
    pub fn name(self) -> &'static str {
        match self {
            CameraPreset::Freiburg1 => "freiburg1",
            CameraPreset::Freiburg2 => "freiburg2",
            CameraPreset::Freiburg3 => "freiburg3",
            CameraPreset::PrimeSense => "primesense",
        }
    }

    /// Parses a preset name (`freiburg1`, `fr1`, `freiburg2`, `fr2`, `freiburg3`, `fr3`,
    /// `primesense`, `kinect`), case-insensitively.
    pub fn from_name(name: &str) -> Option<Self> {
        match name.to_ascii_lowercase().as_str() {
            "freiburg1" | "fr1" => Some(CameraPreset::Freiburg1),
            "freiburg2" | "fr2" => Some(CameraPreset::Freiburg2),
            "freiburg3" | "fr3" => Some(CameraPreset::Freiburg3),
            "primesense" | "kinect" | "default" => Some(CameraPreset::PrimeSense),
            _ => None,
        }
    }

    /// The preset a TUM sequence name implies (`rgbd_dataset_freiburg1_desk` → freiburg1).
    pub fn from_sequence_name(name: &str) -> Option<Self> {
        let lower = name.to_ascii_lowercase();
        [
            ("freiburg1", CameraPreset::Freiburg1),
            ("freiburg2", CameraPreset::Freiburg2),
            ("freiburg3", CameraPreset::Freiburg3),
        ]
        .into_iter()
        .find(|(key, _)| lower.contains(key))
        .map(|(_, preset)| preset)
    }

    /// The lens distortion the TUM benchmark publishes for the preset's colour camera
    /// (freiburg1 and freiburg2; freiburg3's images are already undistorted, and the
    /// PrimeSense default has none).
    pub fn distortion(self) -> Option<BrownConrady> {
        let coefficients = match self {
            CameraPreset::Freiburg1 => [0.2624, -0.9531, -0.0054, 0.0026, 1.1633],
            CameraPreset::Freiburg2 => [0.2312, -0.7849, -0.0033, -0.0001, 0.9172],
            CameraPreset::Freiburg3 | CameraPreset::PrimeSense => return None,
        };
        Some(BrownConrady {
            k1: coefficients[0],
            k2: coefficients[1],
            p1: coefficients[2],
            p2: coefficients[3],
            k3: coefficients[4],
        })
    }

    /// The preset's 640×480 intrinsics.
    pub fn camera(self) -> PinholeCamera {
        let (fx, fy, cx, cy) = match self {
            CameraPreset::Freiburg1 => (517.3, 516.5, 318.6, 255.3),
            CameraPreset::Freiburg2 => (520.9, 521.0, 325.1, 249.7),
            CameraPreset::Freiburg3 => (535.4, 539.2, 320.1, 247.6),
            CameraPreset::PrimeSense => (525.0, 525.0, 319.5, 239.5),
        };
        PinholeCamera {
            fx,
            fy,
            cx,
            cy,
            width: 640,
            height: 480,
        }
    }
}

impl PinholeCamera {
    /// A validated camera.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Result<Self> {
        let camera = Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        };
        camera.validate()?;
        Ok(camera)
    }

    /// Checks that the focal lengths are finite and non-zero, the principal point finite and
    /// the image non-empty.
    pub fn validate(&self) -> Result<()> {
        for (name, f) in [("fx", self.fx), ("fy", self.fy)] {
            if !f.is_finite() || f == 0.0 {
                return Err(Error::InvalidCamera(format!(
                    "{name} = {f} must be finite and non-zero"
                )));
            }
        }
        for (name, c) in [("cx", self.cx), ("cy", self.cy)] {
            if !c.is_finite() {
                return Err(Error::InvalidCamera(format!("{name} = {c} must be finite")));
            }
        }
        if self.width == 0 || self.height == 0 {
            return Err(Error::InvalidCamera(format!(
                "image size {}x{} must be non-empty",
                self.width, self.height
            )));
        }
        Ok(())
    }

    /// Projects a point in the camera frame to pixel coordinates; `None` if it is not in front
    /// of the camera (`z ≤ 0` or not finite).
    #[inline]
    pub fn project(&self, point_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        let z = point_in_camera.z;
        if !(z.is_finite() && z > 0.0) {
            return None;
        }
        Some(Point2::new(
            self.fx * point_in_camera.x / z + self.cx,
            self.fy * point_in_camera.y / z + self.cy,
        ))
    }

    /// Back-projects pixel `(u, v)` with depth `depth_m` (along z) to a point in the camera frame.
    #[inline]
    pub fn back_project(&self, pixel: &Point2<f64>, depth_m: f64) -> Point3<f64> {
        Point3::new(
            (pixel.x - self.cx) * depth_m / self.fx,
            (pixel.y - self.cy) * depth_m / self.fy,
            depth_m,
        )
    }

    /// Per-column `(u − cx) / fx` and per-row `(v − cy) / fy` at pixel centres, as f32: the
    /// camera-frame point of pixel `(u, v)` at depth `d` is `(x[u]·d, y[v]·d, d)`.
    pub fn ray_tables(&self) -> (Vec<f32>, Vec<f32>) {
        let x = (0..self.width)
            .map(|u| ((f64::from(u) - self.cx) / self.fx) as f32)
            .collect();
        let y = (0..self.height)
            .map(|v| ((f64::from(v) - self.cy) / self.fy) as f32)
            .collect();
        (x, y)
    }

    /// Whether pixel coordinates fall inside the image (pixel centres span `[-0.5, size - 0.5)`).
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= -0.5
            && pixel.y >= -0.5
            && pixel.x < f64::from(self.width) - 0.5
            && pixel.y < f64::from(self.height) - 0.5
    }

    /// The same camera for images resized to `width × height`.
    ///
    /// Focal lengths scale with the size ratio; the principal point scales about the image
    /// corner in the pixel-centre convention: `c' = (c + 0.5) · s − 0.5`.
    pub fn scaled_to(&self, width: u32, height: u32) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::InvalidArgument(format!(
                "cannot scale a camera to {width}x{height}"
            )));
        }
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Self::new(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        )
    }

    /// The 3×3 intrinsic matrix `K`.
    pub fn matrix(&self) -> nalgebra::Matrix3<f64> {
        nalgebra::Matrix3::new(
            self.fx, 0.0, self.cx, //
            0.0, self.fy, self.cy, //
            0.0, 0.0, 1.0,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Non-finite or zero focal lengths are refused; a negative one (ICL-NUIM) is accepted.
    #[test]
    fn validation() {
        assert!(PinholeCamera::new(481.2, -480.0, 319.5, 239.5, 640, 480).is_ok());
        assert!(PinholeCamera::new(0.0, 480.0, 319.5, 239.5, 640, 480).is_err());
        assert!(PinholeCamera::new(f64::NAN, 480.0, 319.5, 239.5, 640, 480).is_err());
        assert!(PinholeCamera::new(500.0, 480.0, f64::INFINITY, 239.5, 640, 480).is_err());
        assert!(PinholeCamera::new(500.0, 480.0, 319.5, 239.5, 0, 480).is_err());
    }

    /// Presets carry the published TUM numbers and names resolve to them.
    #[test]
    fn presets() {
        assert_eq!(CameraPreset::Freiburg1.camera().fx, 517.3);
        assert_eq!(CameraPreset::Freiburg3.camera().fy, 539.2);
        assert_eq!(
            CameraPreset::from_sequence_name("rgbd_dataset_freiburg2_desk"),
            Some(CameraPreset::Freiburg2)
        );
        assert_eq!(CameraPreset::from_sequence_name("livingroom"), None);
        for preset in CameraPreset::ALL {
            assert_eq!(CameraPreset::from_name(preset.name()), Some(preset));
            preset.camera().validate().unwrap();
        }
    }

    /// Halving the resolution maps pixel centres to pixel centres: (0,0)↔(−0.25,−0.25).
    #[test]
    fn scaling_keeps_the_ray_through_a_corner() {
        let cam = CameraPreset::PrimeSense.camera();
        let half = cam.scaled_to(320, 240).unwrap();
        assert_eq!(half.fx, 262.5);
        assert_eq!(half.cx, 159.5);
        // The ray through the left edge of the full image is the ray through the left edge
        // of the half image.
        let p_full = cam.back_project(&Point2::new(-0.5, -0.5), 1.0);
        let p_half = half.back_project(&Point2::new(-0.5, -0.5), 1.0);
        assert!((p_full - p_half).norm() < 1e-12);
    }

    fn camera_strategy() -> impl Strategy<Value = PinholeCamera> {
        (
            prop_oneof![100.0..1000.0f64, -1000.0..-100.0f64],
            prop_oneof![100.0..1000.0f64, -1000.0..-100.0f64],
            200.0..400.0f64,
            150.0..300.0f64,
        )
            .prop_map(|(fx, fy, cx, cy)| PinholeCamera {
                fx,
                fy,
                cx,
                cy,
                width: 640,
                height: 480,
            })
    }

    proptest! {
        /// project(back_project(pixel, depth)) returns the pixel, for any valid depth.
        #[test]
        fn project_inverts_back_project(
            camera in camera_strategy(),
            u in 0.0..640.0f64,
            v in 0.0..480.0f64,
            depth_m in 0.05..20.0f64,
        ) {
            let point = camera.back_project(&Point2::new(u, v), depth_m);
            prop_assert!((point.z - depth_m).abs() < 1e-12);
            let pixel = camera.project(&point).unwrap();
            prop_assert!((pixel.x - u).abs() < 1e-9 && (pixel.y - v).abs() < 1e-9);
        }

        /// back_project(project(point)) returns the point for any point in front of the camera.
        #[test]
        fn back_project_inverts_project(
            camera in camera_strategy(),
            x in -5.0..5.0f64, y in -5.0..5.0f64, z in 0.1..10.0f64,
        ) {
            let point = Point3::new(x, y, z);
            let pixel = camera.project(&point).unwrap();
            let back = camera.back_project(&pixel, z);
            prop_assert!((back - point).norm() < 1e-9);
        }
    }

    /// Points behind or on the camera plane do not project.
    #[test]
    fn behind_camera_does_not_project() {
        let cam = CameraPreset::PrimeSense.camera();
        assert!(cam.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        assert!(cam.project(&Point3::new(0.0, 0.0, 0.0)).is_none());
        assert!(cam.project(&Point3::new(0.0, 0.0, f64::NAN)).is_none());
    }
}
