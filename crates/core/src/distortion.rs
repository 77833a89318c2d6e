//! Lens distortion: the Brown–Conrady model (OpenCV's five coefficients `k1 k2 p1 p2 k3`), and
//! the undistortion of whole frames through a precomputed map.
//!
//! Convention (OpenCV's, and the TUM benchmark's): on normalised image coordinates
//! `(x, y) = ((u − cx) / fx, (v − cy) / fy)` of the ideal pinhole camera, with `r² = x² + y²`,
//!
//! ```text
//! x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)
//! y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y
//! ```
//!
//! and the sensor records `(u_d, v_d) = (fx x_d + cx, fy y_d + cy)`. The intrinsics are shared
//! by the distorted and the ideal image.
//!
//! How pvmap uses it: a sequence whose camera has distortion is undistorted once, when a frame
//! is loaded ([`UndistortionMap`]: colour bilinearly, depth by its nearest pixel so that no depth
//! is invented across an edge). Everything downstream (keypoints, the dense terms, the
//! segmenter, fusion) then sees an ideal pinhole frame and needs no distortion code of its own.
//! [`BrownConrady::undistort_pixel`] is there for keypoints detected on raw images (as
//! ORB-SLAM2 undistorts its keypoints) and for checking the map.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::PinholeCamera;
use crate::error::{Error, Result};
use crate::image::{is_valid_depth, DepthImage, RgbImage};

/// Brown–Conrady radial (`k1`, `k2`, `k3`) and tangential (`p1`, `p2`) coefficients, in
/// OpenCV's order and meaning (the module documentation gives the formula).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BrownConrady {
    /// Radial coefficient of r².
    pub k1: f64,
    /// Radial coefficient of r⁴.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
    /// Radial coefficient of r⁶.
    pub k3: f64,
}

/// Fixed-point iterations of [`BrownConrady::undistort`] at most (it stops when a step moves
/// less than [`UNDISTORT_TOLERANCE`]).
pub const UNDISTORT_MAX_ITERATIONS: usize = 50;
/// Convergence threshold of [`BrownConrady::undistort`], in normalised coordinates.
pub const UNDISTORT_TOLERANCE: f64 = 1e-12;

impl BrownConrady {
    /// Coefficients in OpenCV's order `[k1, k2, p1, p2, k3]`.
    pub fn new(coefficients: [f64; 5]) -> Result<Self> {
        if let Some(bad) = coefficients.iter().find(|c| !c.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "distortion coefficient {bad} is not finite"
            )));
        }
        let [k1, k2, p1, p2, k3] = coefficients;
        Ok(Self { k1, k2, p1, p2, k3 })
    }

    /// The coefficients in OpenCV's order `[k1, k2, p1, p2, k3]`.
    pub fn coefficients(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// Whether every coefficient is zero (no distortion).
    pub fn is_zero(&self) -> bool {
        self.coefficients().iter().all(|c| *c == 0.0)
    }

    /// Distorts normalised ideal coordinates.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        (
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Undistorts normalised distorted coordinates: the ideal `(x, y)` whose distortion is
    /// `(x_d, y_d)`, by the fixed-point iteration OpenCV's `undistortPoints` uses, run to
    /// convergence. `None` where it does not converge (far outside the calibrated field of
    /// view, where the polynomial folds over).
    pub fn undistort(&self, x_d: f64, y_d: f64) -> Option<(f64, f64)> {
        let (mut x, mut y) = (x_d, y_d);
        for _ in 0..UNDISTORT_MAX_ITERATIONS {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            if radial.abs() < 1e-9 {
                return None;
            }
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            let (nx, ny) = ((x_d - dx) / radial, (y_d - dy) / radial);
            let step = (nx - x).abs().max((ny - y).abs());
            (x, y) = (nx, ny);
            if !(x.is_finite() && y.is_finite()) {
                return None;
            }
            if step < UNDISTORT_TOLERANCE {
                let (cx, cy) = self.distort(x, y);
                // A fixed point of the iteration that does not reproduce the input is not one.
                return ((cx - x_d).abs().max((cy - y_d).abs()) < 1e-9).then_some((x, y));
            }
        }
        None
    }

    /// Undistorts a pixel of the distorted image: the pixel of the ideal image that shows the
    /// same ray.
    pub fn undistort_pixel(&self, camera: &PinholeCamera, u: f64, v: f64) -> Option<(f64, f64)> {
        let (x, y) = self.undistort((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy)?;
        Some((camera.fx * x + camera.cx, camera.fy * y + camera.cy))
    }

    /// Distorts a pixel of the ideal image: where the sensor records that ray.
    pub fn distort_pixel(&self, camera: &PinholeCamera, u: f64, v: f64) -> (f64, f64) {
        let (x, y) = self.distort((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy);
        (camera.fx * x + camera.cx, camera.fy * y + camera.cy)
    }
}

/// For every pixel of the ideal (undistorted) image, where to read the distorted one: built
/// once per camera, applied to every frame.
#[derive(Debug, Clone, PartialEq)]
pub struct UndistortionMap {
    width: u32,
    height: u32,
    /// Distorted-image coordinates `(u_d, v_d)` of each ideal pixel, row-major.
    source: Vec<[f32; 2]>,
}

impl UndistortionMap {
    /// The map for `camera`'s image size and `distortion`.
    pub fn new(camera: &PinholeCamera, distortion: &BrownConrady) -> Self {
        let mut source = Vec::with_capacity(camera.width as usize * camera.height as usize);
        for v in 0..camera.height {
            for u in 0..camera.width {
                let (ud, vd) = distortion.distort_pixel(camera, f64::from(u), f64::from(v));
                source.push([ud as f32, vd as f32]);
            }
        }
        Self {
            width: camera.width,
            height: camera.height,
            source,
        }
    }

    /// The image size the map is for.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Where ideal pixel `(u, v)` is read in the distorted image.
    pub fn source(&self, u: u32, v: u32) -> Option<[f32; 2]> {
        (u < self.width && v < self.height)
            .then(|| self.source[v as usize * self.width as usize + u as usize])
    }

    fn check(&self, dimensions: (u32, u32)) -> Result<()> {
        if dimensions != (self.width, self.height) {
            return Err(Error::InvalidArgument(format!(
                "undistortion map is for {}x{} images, got {}x{}",
                self.width, self.height, dimensions.0, dimensions.1
            )));
        }
        Ok(())
    }

    /// The undistorted colour image: bilinear between the four distorted pixels around each
    /// source point; black where the source falls outside the image.
    pub fn undistort_rgb(&self, rgb: &RgbImage) -> Result<RgbImage> {
        self.check(rgb.dimensions())?;
        let w = self.width as usize;
        let pixels = rgb.as_slice();
        let mut out = vec![[0u8; 3]; self.source.len()];
        out.par_chunks_mut(w.max(1))
            .zip(self.source.par_chunks(w.max(1)))
            .for_each(|(row, source)| {
                undistort_rgb_row(pixels, self.width, self.height, source, row)
            });
        RgbImage::from_vec(self.width, self.height, out)
    }

    /// The undistorted depth image: each ideal pixel takes its nearest distorted pixel's depth
    /// (interpolating depth would invent surfaces across edges); no measurement outside.
    pub fn undistort_depth(&self, depth_m: &DepthImage) -> Result<DepthImage> {
        self.check(depth_m.dimensions())?;
        let w = self.width as usize;
        let depths = depth_m.as_slice();
        let mut out = vec![0.0f32; self.source.len()];
        out.par_chunks_mut(w.max(1))
            .zip(self.source.par_chunks(w.max(1)))
            .for_each(|(row, source)| {
                undistort_depth_row(depths, self.width, self.height, source, row)
            });
        DepthImage::from_vec(self.width, self.height, out)
    }
}

// Rows of the undistortion, compiled for AVX2 too (`multiversion!`): there `floor` and `round`
// are instructions (SSE4.1's `roundss` and LLVM's exact expansion of round-half-away), where the
// baseline x86-64 build calls libm for each; the same IEEE operations either way, so the frames
// are the same to the bit (and rows in parallel change nothing: each is its own).
crate::multiversion! {
    fn undistort_rgb_row(pixels: &[[u8; 3]], width: u32, height: u32, source: &[[f32; 2]], row: &mut [[u8; 3]]) {
        let (w, h) = (width as usize, height as usize);
        for (px, &[su, sv]) in row.iter_mut().zip(source) {
            let (fu, fv) = (su.floor(), sv.floor());
            if !(fu >= 0.0 && fv >= 0.0 && (fu as usize) + 1 < w && (fv as usize) + 1 < h) {
                // On the last row or column, or outside: the nearest pixel if inside.
                let (nu, nv) = (su.round(), sv.round());
                *px = if nu >= 0.0 && nv >= 0.0 && (nu as usize) < w && (nv as usize) < h {
                    pixels[nv as usize * w + nu as usize]
                } else {
                    [0, 0, 0]
                };
                continue;
            }
            let (au, av) = (su - fu, sv - fv);
            let i = fv as usize * w + fu as usize;
            let (p00, p01, p10, p11) = (pixels[i], pixels[i + 1], pixels[i + w], pixels[i + w + 1]);
            for k in 0..3 {
                let top = f32::from(p00[k]) * (1.0 - au) + f32::from(p01[k]) * au;
                let bottom = f32::from(p10[k]) * (1.0 - au) + f32::from(p11[k]) * au;
                px[k] = (top * (1.0 - av) + bottom * av).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

crate::multiversion! {
    fn undistort_depth_row(depths: &[f32], width: u32, height: u32, source: &[[f32; 2]], row: &mut [f32]) {
        let (w, h) = (width as usize, height as usize);
        for (d, &[su, sv]) in row.iter_mut().zip(source) {
            let (nu, nv) = (su.round(), sv.round());
            *d = if nu >= 0.0 && nv >= 0.0 && (nu as usize) < w && (nv as usize) < h {
                let z = depths[nv as usize * w + nu as usize];
                if is_valid_depth(z) {
                    z
                } else {
                    0.0
                }
            } else {
                0.0
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraPreset;

    /// TUM's published freiburg1 coefficients.
    fn fr1() -> BrownConrady {
        BrownConrady::new([0.2624, -0.9531, -0.0054, 0.0026, 1.1633]).unwrap()
    }

    /// Undistorting a distorted point gives the point back, over the whole image of fr1.
    #[test]
    fn undistort_inverts_distort_over_the_image() {
        let camera = CameraPreset::Freiburg1.camera();
        let d = fr1();
        for v in (0..480).step_by(16) {
            for u in (0..640).step_by(16) {
                let (ud, vd) = d.distort_pixel(&camera, f64::from(u), f64::from(v));
                let (uu, vu) = d.undistort_pixel(&camera, ud, vd).unwrap();
                assert!((uu - f64::from(u)).abs() < 1e-6, "{u} {v}: {uu}");
                assert!((vu - f64::from(v)).abs() < 1e-6, "{u} {v}: {vu}");
            }
        }
    }

    /// A pure radial k1 moves a point on the x axis by k1 x³, analytically.
    #[test]
    fn radial_term_by_hand() {
        let d = BrownConrady::new([0.1, 0.0, 0.0, 0.0, 0.0]).unwrap();
        let (x, y) = d.distort(0.5, 0.0);
        assert!((x - (0.5 + 0.1 * 0.125)).abs() < 1e-15);
        assert_eq!(y, 0.0);
        // Tangential p1 alone at (0, y): y_d = y + 3 p1 y², x_d = 0.
        let d = BrownConrady::new([0.0, 0.0, 0.01, 0.0, 0.0]).unwrap();
        let (x, y) = d.distort(0.0, 0.4);
        assert!(x.abs() < 1e-15);
        assert!((y - (0.4 + 0.01 * 3.0 * 0.16)).abs() < 1e-15);
    }

    /// The map samples an image drawn in the distorted frame back to the ideal one: a pattern
    /// defined on ideal pixels, distorted by forward warping, comes back within interpolation.
    #[test]
    fn map_undoes_distortion_of_an_image() {
        let camera = CameraPreset::Freiburg1.camera();
        let d = fr1();
        // Smooth intensity of ideal coordinates; the distorted image shows it at undistort(p).
        let pattern = |u: f64, v: f64| 128.0 + 100.0 * (u / 37.0).sin() * (v / 29.0).cos();
        let distorted = RgbImage::from_fn(640, 480, |u, v| {
            let (iu, iv) = d
                .undistort_pixel(&camera, f64::from(u), f64::from(v))
                .unwrap();
            let g = pattern(iu, iv).round() as u8;
            [g, g, g]
        });
        let map = UndistortionMap::new(&camera, &d);
        let ideal = map.undistort_rgb(&distorted).unwrap();
        let mut worst = 0.0f64;
        for v in 40..440 {
            for u in 40..600 {
                let got = f64::from(ideal.get(u, v).unwrap()[0]);
                worst = worst.max((got - pattern(f64::from(u), f64::from(v))).abs());
            }
        }
        assert!(worst < 6.0, "worst {worst}");
        // Depth keeps only measured values, never a blend.
        let depth = DepthImage::from_fn(640, 480, |u, _| if u < 320 { 1.0 } else { 3.0 });
        let out = map.undistort_depth(&depth).unwrap();
        assert!(out
            .as_slice()
            .iter()
            .all(|&z| z == 0.0 || z == 1.0 || z == 3.0));
        assert!(map
            .undistort_rgb(&RgbImage::filled(10, 10, [0; 3]))
            .is_err());
    }

    /// Non-finite coefficients are refused.
    #[test]
    fn bad_coefficients_are_refused() {
        assert!(BrownConrady::new([f64::NAN, 0.0, 0.0, 0.0, 0.0]).is_err());
        assert!(BrownConrady::default().is_zero());
    }
}
