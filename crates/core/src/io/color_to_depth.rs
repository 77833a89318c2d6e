//! Colour cameras that are not the depth camera: resampling colour into the depth camera's
//! pixel grid when a frame is loaded, so that every frame pvmap hands on is registered.
//!
//! Two cases occur in real data. ScanNet's export shares the cameras' centre (its colour and
//! depth differ in intrinsics and size only): a homography. A raw Kinect v1 (7-Scenes) has its
//! colour camera about 2.5 cm beside the infrared one: each depth pixel with a measurement
//! reads the colour where its 3D point projects (parallax), one without reads along its ray.
//!
//! The depth camera stays the sequence's camera: depth is never resampled, and poses (and a
//! dataset's ground truth, which for 7-Scenes comes from depth-only KinectFusion) are the depth
//! camera's.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4};

use crate::error::{Error, Result};
use crate::image::{is_valid_depth, DepthImage, RgbImage};
use crate::se3::{self, Se3};

/// The 7-Scenes depth camera (`camera-intrinsics.txt` of every 7-Scenes scene: fx = fy = 585,
/// principal point (320, 240), 640×480).
pub const SEVEN_SCENES_DEPTH_K: [f64; 4] = [585.0, 585.0, 320.0, 240.0];
/// The 7-Scenes colour camera, as used by the visual relocalisation literature (DSAC*, ACE;
/// fx = fy = 525, principal point (320, 240)).
pub const SEVEN_SCENES_COLOR_K: [f64; 4] = [525.0, 525.0, 320.0, 240.0];
/// `color_from_depth` of the Kinect v1 in 7-Scenes, row-major: the LIRIS Kinect calibration
/// (projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html), the one DSAC* and
/// ACE use to register 7-Scenes' colour and depth. The colour camera is 2.56 cm along −x.
pub const SEVEN_SCENES_COLOR_FROM_DEPTH: [[f64; 4]; 4] = [
    [
        9.999_651_801_256_764e-1,
        2.676_512_646_895_034e-3,
        -7.904_101_231_300_09e-3,
        -2.555_894_317_815_254e-2,
    ],
    [
        -2.740_931_128_131_67e-3,
        9.999_630_280_302_759e-1,
        -8.150_452_077_801_329e-3,
        1.010_963_626_806_171e-4,
    ],
    [
        7.881_994_213_044_533e-3,
        8.171_832_877_189_063e-3,
        9.999_355_455_801_403e-1,
        2.031_832_172_948_704e-3,
    ],
    [0.0, 0.0, 0.0, 1.0],
];

/// The resampling of 7-Scenes' unregistered colour into its depth camera, if `depth_k` (at
/// `size`) is the 7-Scenes depth camera.
pub fn seven_scenes(depth_k: &Matrix3<f64>, size: (u32, u32)) -> Option<ColorToDepth> {
    let [fx, fy, cx, cy] = SEVEN_SCENES_DEPTH_K;
    let is_seven_scenes =
        size == (640, 480) && depth_k == &Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
    if !is_seven_scenes {
        return None;
    }
    let [cfx, cfy, ccx, ccy] = SEVEN_SCENES_COLOR_K;
    let color_k = Matrix3::new(cfx, 0.0, ccx, 0.0, cfy, ccy, 0.0, 0.0, 1.0);
    let m = Matrix4::from_fn(|r, c| SEVEN_SCENES_COLOR_FROM_DEPTH[r][c]);
    let extrinsic = se3::pose_from_matrix(&m).ok()?;
    ColorToDepth::with_extrinsic(&color_k, size, depth_k, size, extrinsic).ok()
}

/// Maps colour pixels of one camera into the pixel grid of the depth camera: the resampling
/// of ScanNet's colour into its depth camera (same centre and orientation, other intrinsics
/// and size), and of an unregistered Kinect's colour (7-Scenes: another centre too).
///
/// With a `color_from_depth` extrinsic, a depth pixel with a measurement reads the colour
/// where its 3D point projects; a pixel without one reads along its ray at infinity (the
/// rotation-only homography `K_c R K_d⁻¹`). Without an extrinsic, the cameras share their
/// centre and every pixel uses `K_c K_d⁻¹`.
#[derive(Debug, Clone, PartialEq)]
pub struct ColorToDepth {
    color_size: (u32, u32),
    depth_size: (u32, u32),
    /// The colour column read for each depth column (the homography is axis-aligned).
    source_u: Vec<f32>,
    /// The colour row read for each depth row.
    source_v: Vec<f32>,
    /// `(K_color, K_depth, color_from_depth)` where the centres differ.
    parallax: Option<Parallax>,
}

#[derive(Debug, Clone, PartialEq)]
struct Parallax {
    color_k: Matrix3<f64>,
    depth_k: Matrix3<f64>,
    color_from_depth: Se3,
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
            parallax: None,
        })
    }

    /// The resampling of a colour camera whose centre and orientation differ from the depth
    /// camera's by `color_from_depth` (a point in depth-camera coordinates, in colour-camera
    /// coordinates).
    pub fn with_extrinsic(
        color_k: &Matrix3<f64>,
        color_size: (u32, u32),
        depth_k: &Matrix3<f64>,
        depth_size: (u32, u32),
        color_from_depth: Se3,
    ) -> Result<Self> {
        let mut map = Self::new(color_k, color_size, depth_k, depth_size)?;
        map.parallax = Some(Parallax {
            color_k: *color_k,
            depth_k: *depth_k,
            color_from_depth,
        });
        Ok(map)
    }

    /// The colour images' size this resampling expects.
    pub fn color_size(&self) -> (u32, u32) {
        self.color_size
    }

    /// The size of the images it makes (the depth camera's).
    pub fn depth_size(&self) -> (u32, u32) {
        self.depth_size
    }

    /// Where depth pixel `(u, v)` reads the colour image when it has no depth (with no
    /// extrinsic: always).
    pub fn source(&self, u: u32, v: u32) -> Option<(f32, f32)> {
        Some((
            *self.source_u.get(u as usize)?,
            *self.source_v.get(v as usize)?,
        ))
    }

    /// The colour image `rgb` (read from `path`, named in errors) seen by the depth camera
    /// whose depth image is `depth_m`: bilinear, black outside the colour image.
    pub fn resample(&self, rgb: &RgbImage, depth_m: &DepthImage, path: &Path) -> Result<RgbImage> {
        match &self.parallax {
            None => self.resample_homography(rgb, path),
            Some(p) => self.resample_parallax(rgb, depth_m, p, path),
        }
    }

    fn resample_parallax(
        &self,
        rgb: &RgbImage,
        depth_m: &DepthImage,
        p: &Parallax,
        path: &Path,
    ) -> Result<RgbImage> {
        self.check_color(rgb, path)?;
        if depth_m.dimensions() != self.depth_size {
            return Err(Error::format(
                path,
                format!(
                    "depth image is {}x{}, but the depth intrinsics are for {}x{}",
                    depth_m.width(),
                    depth_m.height(),
                    self.depth_size.0,
                    self.depth_size.1
                ),
            ));
        }
        let (w, h) = (self.color_size.0 as usize, self.color_size.1 as usize);
        let pixels = rgb.as_slice();
        let rotation = p
            .color_from_depth
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let translation = p.color_from_depth.translation.vector;
        let (fxd, fyd, cxd, cyd) = (
            p.depth_k[(0, 0)],
            p.depth_k[(1, 1)],
            p.depth_k[(0, 2)],
            p.depth_k[(1, 2)],
        );
        let (fxc, fyc, cxc, cyc) = (
            p.color_k[(0, 0)],
            p.color_k[(1, 1)],
            p.color_k[(0, 2)],
            p.color_k[(1, 2)],
        );
        let dw = self.depth_size.0 as usize;
        let depths = depth_m.as_slice();
        // Each column's and row's ray component, computed once as each pixel computed it.
        let ray_x: Vec<f64> = (0..dw).map(|u| (u as f64 - cxd) / fxd).collect();
        // Rows are independent: in parallel, each written in place (no index division per
        // pixel), so the image is the same as a sequential pass.
        use rayon::prelude::*;
        let mut out = vec![[0u8; 3]; depths.len()];
        let camera = ColorCamera {
            rotation,
            translation,
            k: [fxc, fyc, cxc, cyc],
        };
        out.par_chunks_mut(dw)
            .zip(depths.par_chunks(dw))
            .enumerate()
            .for_each(|(v, (row, zs))| {
                let ray_y = (v as f64 - cyd) / fyd;
                parallax_row((pixels, w, h), &camera, &ray_x, ray_y, zs, row);
            });
        RgbImage::from_vec(self.depth_size.0, self.depth_size.1, out)
    }

    fn check_color(&self, rgb: &RgbImage, path: &Path) -> Result<()> {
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
        Ok(())
    }

    fn resample_homography(&self, rgb: &RgbImage, path: &Path) -> Result<RgbImage> {
        self.check_color(rgb, path)?;
        let (w, h) = (self.color_size.0 as usize, self.color_size.1 as usize);
        let pixels = rgb.as_slice();
        // The homography is axis-aligned: each pixel reads (its column's u, its row's v).
        use rayon::prelude::*;
        // Rows in parallel; rayon's collect keeps their order.
        let out = self
            .source_v
            .par_iter()
            .flat_map_iter(|&sv| {
                self.source_u
                    .iter()
                    .map(move |&su| bilinear(pixels, w, h, su, sv))
            })
            .collect();
        RgbImage::from_vec(self.depth_size.0, self.depth_size.1, out)
    }
}

/// The colour camera as seen from the depth camera: `color_from_depth` and `K_color`
/// (`[fx, fy, cx, cy]`).
struct ColorCamera {
    rotation: nalgebra::Matrix3<f64>,
    translation: nalgebra::Vector3<f64>,
    k: [f64; 4],
}

// One row of the parallax resampling (`image`: the colour pixels, width and height), compiled for AVX2 too (`multiversion!`; the same IEEE
// operations, no fused multiply-add, so the same image to the bit).
crate::multiversion! {
    fn parallax_row(
        image: (&[[u8; 3]], usize, usize),
        camera: &ColorCamera,
        ray_x: &[f64],
        ray_y: f64,
        zs: &[f32],
        row: &mut [[u8; 3]],
    ) {
        let [fxc, fyc, cxc, cyc] = camera.k;
        let (pixels, w, h) = image;
        for ((px, &z), &ray_x) in row.iter_mut().zip(zs).zip(ray_x) {
            let ray = nalgebra::Vector3::new(ray_x, ray_y, 1.0);
            let q = if is_valid_depth(z) {
                camera.rotation * (ray * f64::from(z)) + camera.translation
            } else {
                camera.rotation * ray
            };
            if q.z > 0.0 {
                *px = bilinear(
                    pixels,
                    w,
                    h,
                    (fxc * q.x / q.z + cxc) as f32,
                    (fyc * q.y / q.z + cyc) as f32,
                );
            }
        }
    }
}

/// Bilinear colour at `(su, sv)` of a `w × h` image; black outside.
#[inline(always)]
fn bilinear(pixels: &[[u8; 3]], w: usize, h: usize, su: f32, sv: f32) -> [u8; 3] {
    if !(su > -0.5 && sv > -0.5 && su < w as f32 - 0.5 && sv < h as f32 - 0.5) {
        return [0; 3];
    }
    let (su, sv) = (su.clamp(0.0, (w - 1) as f32), sv.clamp(0.0, (h - 1) as f32));
    // Both are ≥ 0 here, so truncation is the floor (without `floorf`, a libm call in the
    // baseline x86-64 build).
    let (c0, r0) = (
        (su as usize).min(w.saturating_sub(2)),
        (sv as usize).min(h.saturating_sub(2)),
    );
    let (c1, r1) = ((c0 + 1).min(w - 1), (r0 + 1).min(h - 1));
    let (au, av) = (su - c0 as f32, sv - r0 as f32);
    let (p00, p01) = (pixels[r0 * w + c0], pixels[r0 * w + c1]);
    let (p10, p11) = (pixels[r1 * w + c0], pixels[r1 * w + c1]);
    let mut px = [0u8; 3];
    for k in 0..3 {
        let top = f32::from(p00[k]) * (1.0 - au) + f32::from(p01[k]) * au;
        let bottom = f32::from(p10[k]) * (1.0 - au) + f32::from(p11[k]) * au;
        // A mean of values in 0–255, so ≥ 0: adding ½ and truncating rounds half away from
        // zero as `f32::round` does, except that the largest float below each half (k + ½ −
        // 2⁻²⁵·…, where the sum rounds up to k + 1) also goes up; `as u8` saturates at 255.
        // Kept as it is: the frames it made are the registered frames of every run so far.
        px[k] = (top * (1.0 - av) + bottom * av + 0.5) as u8;
    }
    px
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
        let depth = DepthImage::filled(640, 480, 1.0);
        let out = map.resample(&rgb, &depth, Path::new("c.jpg")).unwrap();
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
            .resample(
                &RgbImage::filled(640, 480, [0; 3]),
                &depth,
                Path::new("c.jpg"),
            )
            .unwrap_err();
        assert!(
            e.to_string().contains("c.jpg") && e.to_string().contains("1296x968"),
            "{e}"
        );
    }
}
