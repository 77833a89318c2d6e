//! Features lifted to 3D with the frame's depth, and the rolling-shutter correction of
//! keypoints.

use super::{Descriptor, FeatureExtractor, FeatureGrid, GreyImage, Keypoint};
use nalgebra::Point3;
use pvmap_core::image::{is_valid_depth, DepthImage, RgbImage};
use pvmap_core::PinholeCamera;

/// Keypoints of one frame with their descriptors and, where depth is valid, their 3D points.
#[derive(Debug, Clone, Default)]
pub struct FrameFeatures {
    /// The keypoints.
    pub keypoints: Vec<Keypoint>,
    /// Their descriptors.
    pub descriptors: Vec<Descriptor>,
    /// Their points in the camera frame, metres (`None` without valid, consistent depth).
    pub points_in_camera: Vec<Option<Point3<f32>>>,
    /// A grid over the image for radius searches.
    pub grid: FeatureGrid,
}

/// A rolling-shutter colour camera in motion: row `v` of an image of height `h` is read at
/// `readout_s · (v / h − ½)` after the frame's timestamp, while the camera turns at
/// `angular_velocity_rad_s` (in its own frame, `camera_t_from_camera_{t+δ} = Exp(ω δ)`).
///
/// Only rotation is compensated: at hand-held speeds it moves pixels by an order of magnitude
/// more than translation does during a readout (80 °/s over 15 ms: 11 px at 525 px focal
/// length; 0.4 m/s at 2 m: 1.6 px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollingShutter {
    /// Time from the first row to the last, seconds.
    pub readout_s: f64,
    /// Angular velocity in the camera frame, radians per second.
    pub angular_velocity_rad_s: nalgebra::Vector3<f64>,
}

impl RollingShutter {
    /// Where a pixel observed at `(x, y)` by the moving shutter would be seen at the frame's
    /// timestamp.
    pub fn to_frame_time(&self, camera: &PinholeCamera, x: f32, y: f32) -> (f32, f32) {
        let delta_s = self.readout_s * (f64::from(y) / f64::from(camera.height.max(1)) - 0.5);
        let rotation = nalgebra::Rotation3::new(self.angular_velocity_rad_s * delta_s);
        let ray = nalgebra::Vector3::new(
            (f64::from(x) - camera.cx) / camera.fx,
            (f64::from(y) - camera.cy) / camera.fy,
            1.0,
        );
        let r = rotation * ray;
        if r.z <= 1e-9 {
            return (x, y);
        }
        (
            (camera.fx * r.x / r.z + camera.cx) as f32,
            (camera.fy * r.y / r.z + camera.cy) as f32,
        )
    }
}

/// Depth settings for lifting keypoints to 3D.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthRange {
    /// Nearest depth used, metres.
    pub min_depth_m: f32,
    /// Farthest depth used, metres.
    pub max_depth_m: f32,
    /// A keypoint's 3×3 depth neighbourhood may spread by at most this fraction of its depth
    /// (corners on depth edges are ambiguous).
    pub max_spread_ratio: f32,
}

impl Default for DepthRange {
    fn default() -> Self {
        Self {
            min_depth_m: 0.3,
            max_depth_m: 6.0,
            max_spread_ratio: 0.03,
        }
    }
}

impl FrameFeatures {
    /// Extracts features from a frame and lifts them to 3D with its depth.
    pub fn from_frame(
        extractor: &mut dyn FeatureExtractor,
        rgb: &RgbImage,
        depth_m: &DepthImage,
        camera: &PinholeCamera,
        range: &DepthRange,
    ) -> Self {
        Self::from_frame_with_shutter(extractor, rgb, depth_m, camera, range, None)
    }

    /// [`FrameFeatures::from_frame`] for a colour camera with a rolling shutter: each keypoint
    /// is moved to where the camera at the frame's timestamp (the depth image's) would have
    /// seen it, before it is lifted to 3D and used.
    pub fn from_frame_with_shutter(
        extractor: &mut dyn FeatureExtractor,
        rgb: &RgbImage,
        depth_m: &DepthImage,
        camera: &PinholeCamera,
        range: &DepthRange,
        shutter: Option<&RollingShutter>,
    ) -> Self {
        let grey = GreyImage::from_rgb(rgb);
        let (mut keypoints, descriptors) = extractor.extract(&grey);
        if let Some(shutter) = shutter {
            for k in &mut keypoints {
                (k.x, k.y) = shutter.to_frame_time(camera, k.x, k.y);
            }
        }
        let points_in_camera = keypoints
            .iter()
            .map(|k| lift(k, depth_m, camera, range))
            .collect();
        let grid = FeatureGrid::new(&keypoints, grey.width() as usize, grey.height() as usize);
        Self {
            keypoints,
            descriptors,
            points_in_camera,
            grid,
        }
    }

    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Keypoints with a 3D point.
    pub fn with_depth(&self) -> usize {
        self.points_in_camera.iter().filter(|p| p.is_some()).count()
    }
}

/// The 3D point of a keypoint: depth at its pixel if the 3×3 neighbourhood is valid and
/// consistent.
fn lift(
    k: &Keypoint,
    depth_m: &DepthImage,
    camera: &PinholeCamera,
    range: &DepthRange,
) -> Option<Point3<f32>> {
    let (w, h) = (depth_m.width() as i64, depth_m.height() as i64);
    let (u, v) = (k.x.round() as i64, k.y.round() as i64);
    if u < 1 || v < 1 || u + 1 >= w || v + 1 >= h {
        return None;
    }
    let d = *depth_m.get(u as u32, v as u32)?;
    if !is_valid_depth(d) || d < range.min_depth_m || d > range.max_depth_m {
        return None;
    }
    let (mut lo, mut hi) = (d, d);
    for dy in -1..=1 {
        for dx in -1..=1 {
            let n = *depth_m.get((u + dx) as u32, (v + dy) as u32)?;
            if !is_valid_depth(n) {
                return None;
            }
            lo = lo.min(n);
            hi = hi.max(n);
        }
    }
    if hi - lo > range.max_spread_ratio * d {
        return None;
    }
    let p = camera.back_project(
        &nalgebra::Point2::new(f64::from(k.x), f64::from(k.y)),
        f64::from(d),
    );
    Some(Point3::new(p.x as f32, p.y as f32, p.z as f32))
}
