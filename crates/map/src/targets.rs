//! The fused map's labels projected into a frame, as training targets.
//!
//! A map fuses many views, so its labels are better targets than any one frame's prediction
//! (the consensus that adaptation work on semantic maps trains from). Each pixel with valid
//! depth is back-projected at the frame's pose; the voxel holding that point gives its label if
//! it is confident enough ([`TargetRule`]: its fused probability and its observation count),
//! else the pixel stays void (0). What was kept and why the rest was not is counted
//! ([`LabelTargets`]).
//!
//! ```
//! use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame, Se3};
//! use pvmap_map::targets::{project_labels, TargetRule};
//! use pvmap_map::{MapConfig, SemanticVoxelMap};
//! use pvmap_semantics::ProbabilityImage;
//! // A flat wall 2 m away, seen three times as class 1 with probability 0.9.
//! let camera = CameraPreset::PrimeSense.camera().scaled_to(32, 24)?;
//! let frame = RgbdFrame::new(0.0, RgbImage::filled(32, 24, [9; 3]), DepthImage::filled(32, 24, 2.0))?;
//! let probabilities = ProbabilityImage::new(32, 24, 2, [0.1, 0.9].repeat(32 * 24))?;
//! let mut map = SemanticVoxelMap::new(MapConfig::default(), 2)?;
//! for k in 0..3 {
//!     map.integrate(pvmap_map::ObservationId(k), &Se3::identity(), &frame, &camera, &probabilities)?;
//! }
//! let targets = project_labels(&map, &frame.depth_m, &camera, &Se3::identity(), &TargetRule::default())?;
//! assert!(targets.kept_pixels > 0);
//! assert!(targets.labels.as_slice().iter().all(|&l| l == 0 || l == 1));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::Point3;
use pvmap_core::{is_valid_depth, DepthImage, LabelImage, PinholeCamera, Se3};
use rayon::prelude::*;

use crate::{MapError, Result, SemanticVoxelMap};

/// Which voxels' labels become targets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetRule {
    /// The least fused probability of the voxel's label.
    pub min_confidence: f32,
    /// The fewest observations fused into the voxel.
    pub min_observations: u16,
    /// The map's void id, never a target (`None`: every class may be).
    pub void: Option<u16>,
}

impl Default for TargetRule {
    /// Probability ≥ 0.6 over at least 3 observations; id 0 is void.
    fn default() -> Self {
        Self {
            min_confidence: 0.6,
            min_observations: 3,
            void: Some(0),
        }
    }
}

/// A frame's targets and what became of its pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelTargets {
    /// The map's label per pixel where kept, else 0.
    pub labels: LabelImage,
    /// Pixels given a target.
    pub kept_pixels: usize,
    /// Pixels with valid depth.
    pub depth_pixels: usize,
    /// Pixels with depth whose point falls in no observed voxel.
    pub unobserved_pixels: usize,
    /// Pixels whose voxel is void or fails [`TargetRule`].
    pub rejected_pixels: usize,
}

impl LabelTargets {
    /// The share of pixels with a target that `labels` (e.g. the teacher's own single-frame
    /// prediction, at the frame's size) gives another class; `None` where none was kept or the
    /// sizes differ.
    pub fn disagreement(&self, labels: &LabelImage) -> Option<f64> {
        let differ = self.differing_pixels(labels)?;
        (self.kept_pixels > 0).then(|| differ as f64 / self.kept_pixels as f64)
    }

    /// Pixels with a target that `labels` gives another class; `None` where the sizes differ.
    pub fn differing_pixels(&self, labels: &LabelImage) -> Option<usize> {
        (labels.dimensions() == self.labels.dimensions()).then(|| {
            self.labels
                .as_slice()
                .iter()
                .zip(labels.as_slice())
                .filter(|(&t, &l)| t != 0 && t != l)
                .count()
        })
    }
}

/// What one pixel became.
#[derive(Clone, Copy)]
enum Fate {
    NoDepth,
    Unobserved,
    Rejected,
    Kept(u16),
}

/// Projects `map`'s labels into a frame of depth `depth` seen by `camera` at
/// `world_from_camera` (module doc). The depth image must be the camera's size.
pub fn project_labels(
    map: &SemanticVoxelMap,
    depth: &DepthImage,
    camera: &PinholeCamera,
    world_from_camera: &Se3,
    rule: &TargetRule,
) -> Result<LabelTargets> {
    let (w, h) = depth.dimensions();
    if (w, h) != (camera.width, camera.height) {
        return Err(MapError::Shape(format!(
            "a {w}x{h} depth image for a {}x{} camera",
            camera.width, camera.height
        )));
    }
    let (min_depth_m, max_depth_m) = (map.config().min_depth_m, map.config().max_depth_m);
    // The rays the map's observations use, so a pixel lands in the voxel it was fused into.
    let (ray_x, ray_y) = camera.ray_tables();
    let fates: Vec<Fate> = depth
        .as_slice()
        .par_iter()
        .enumerate()
        .map(|(i, &d)| {
            if !is_valid_depth(d) || d < min_depth_m || d > max_depth_m {
                return Fate::NoDepth;
            }
            let (u, v) = (i % w as usize, i / w as usize);
            let point_in_camera = Point3::new(
                f64::from(ray_x[u] * d),
                f64::from(ray_y[v] * d),
                f64::from(d),
            );
            let p = world_from_camera * point_in_camera;
            let Some(voxel) = map.query(&Point3::new(p.x as f32, p.y as f32, p.z as f32)) else {
                return Fate::Unobserved;
            };
            let good = voxel.confidence >= rule.min_confidence
                && voxel.count >= rule.min_observations
                && Some(voxel.label) != rule.void;
            if good {
                Fate::Kept(voxel.label)
            } else {
                Fate::Rejected
            }
        })
        .collect();
    let mut targets = LabelTargets {
        labels: LabelImage::filled(w, h, 0),
        kept_pixels: 0,
        depth_pixels: 0,
        unobserved_pixels: 0,
        rejected_pixels: 0,
    };
    let labels: Vec<u16> = fates
        .iter()
        .map(|fate| match *fate {
            Fate::NoDepth => 0,
            Fate::Unobserved => {
                targets.depth_pixels += 1;
                targets.unobserved_pixels += 1;
                0
            }
            Fate::Rejected => {
                targets.depth_pixels += 1;
                targets.rejected_pixels += 1;
                0
            }
            Fate::Kept(label) => {
                targets.depth_pixels += 1;
                targets.kept_pixels += 1;
                label
            }
        })
        .collect();
    targets.labels = LabelImage::from_vec(w, h, labels)?;
    Ok(targets)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{MapConfig, ObservationId};
    use pvmap_core::{CameraPreset, RgbImage, RgbdFrame};
    use pvmap_semantics::ProbabilityImage;

    /// A 160x120 view of a wall 1.5 m away whose left half is class 1 and right half class 2
    /// (probability `p`), and its depth.
    fn halves(p: f32) -> (RgbdFrame, PinholeCamera, ProbabilityImage) {
        let camera = CameraPreset::PrimeSense
            .camera()
            .scaled_to(160, 120)
            .unwrap();
        let mut depth = DepthImage::filled(160, 120, 1.5);
        if let Some(d) = depth.get_mut(3, 4) {
            *d = f32::NAN;
        }
        let frame = RgbdFrame::new(0.0, RgbImage::filled(160, 120, [50; 3]), depth).unwrap();
        let mut data = Vec::with_capacity(160 * 120 * 3);
        for _y in 0..120 {
            for x in 0..160 {
                let rest = (1.0 - p) / 2.0;
                data.extend(if x < 80 {
                    [rest, p, rest]
                } else {
                    [rest, rest, p]
                });
            }
        }
        (
            frame,
            camera,
            ProbabilityImage::new(160, 120, 3, data).unwrap(),
        )
    }

    fn mapped(times: u64, p: f32) -> (SemanticVoxelMap, RgbdFrame, PinholeCamera) {
        let (frame, camera, probabilities) = halves(p);
        let mut map = SemanticVoxelMap::new(
            MapConfig {
                pixel_stride: 1,
                ..MapConfig::default()
            },
            3,
        )
        .unwrap();
        for k in 0..times {
            map.integrate(
                ObservationId(k),
                &Se3::identity(),
                &frame,
                &camera,
                &probabilities,
            )
            .unwrap();
        }
        (map, frame, camera)
    }

    #[test]
    fn targets_give_back_the_labels_a_map_fused() {
        // Expect: after three views, the kept targets equal the labels the views gave (left
        // half 1, right half 2) away from the seam, most pixels are kept, the pixel without
        // depth is not counted, and the counts add up.
        let (map, frame, camera) = mapped(3, 0.8);
        let t = project_labels(
            &map,
            &frame.depth_m,
            &camera,
            &Se3::identity(),
            &TargetRule::default(),
        )
        .unwrap();
        assert_eq!(t.depth_pixels, 160 * 120 - 1);
        assert_eq!(
            t.kept_pixels + t.unobserved_pixels + t.rejected_pixels,
            t.depth_pixels
        );
        assert!(
            t.kept_pixels > t.depth_pixels * 95 / 100,
            "{} of {} kept",
            t.kept_pixels,
            t.depth_pixels
        );
        for y in 0..120 {
            for x in (0..76).chain(84..160) {
                let got = *t.labels.get(x, y).unwrap();
                let want = if x < 80 { 1 } else { 2 };
                assert!(got == 0 || got == want, "({x}, {y}): {got}");
            }
        }
        assert_eq!(*t.labels.get(3, 4).unwrap(), 0);
    }

    #[test]
    fn the_rule_rejects_voxels_seen_too_few_times_or_unsure() {
        // Expect: two views fail a rule of three observations; labels of probability 0.4 (the
        // fused posterior stays below 0.99) fail a 0.99 confidence rule; a teacher that says
        // class 1 everywhere disagrees with the targets on about half of the kept pixels.
        let (map, frame, camera) = mapped(2, 0.8);
        let t = project_labels(
            &map,
            &frame.depth_m,
            &camera,
            &Se3::identity(),
            &TargetRule::default(),
        )
        .unwrap();
        assert_eq!(t.kept_pixels, 0);
        assert_eq!(t.disagreement(&LabelImage::filled(160, 120, 1)), None);
        let (map, frame, camera) = mapped(3, 0.4);
        let strict = TargetRule {
            min_confidence: 0.99,
            ..TargetRule::default()
        };
        let t = project_labels(&map, &frame.depth_m, &camera, &Se3::identity(), &strict).unwrap();
        assert_eq!(t.kept_pixels, 0);
        let (map, frame, camera) = mapped(3, 0.8);
        let t = project_labels(
            &map,
            &frame.depth_m,
            &camera,
            &Se3::identity(),
            &TargetRule::default(),
        )
        .unwrap();
        let d = t.disagreement(&LabelImage::filled(160, 120, 1)).unwrap();
        assert!((0.4..0.6).contains(&d), "disagreement {d}");
        let wrong = DepthImage::filled(20, 15, 1.5);
        assert!(project_labels(
            &map,
            &wrong,
            &camera,
            &Se3::identity(),
            &TargetRule::default()
        )
        .is_err());
    }
}
