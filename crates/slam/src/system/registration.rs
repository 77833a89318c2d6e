//! One registration of a frame's features against a keyframe: matching (guided by a pose
//! guess, widened or brute force when it finds too few), RANSAC on the 3D–3D matches, and the
//! robust refinement on reprojection and depth errors. Tracking, keyframe reuse,
//! relocalisation, covisibility edges and loop verification all use it.

use nalgebra::Point3;
use pvmap_core::PinholeCamera;

use super::config::{
    SlamConfig, BRUTE_FORCE_BELOW_INLIER_MULTIPLE, DEPTHLESS_MATCH_GATE_SIGMA, REFINE_ITERATIONS,
    REFINE_ROUNDS, WIDE_SEARCH_BELOW_INLIER_MULTIPLE, WIDE_SEARCH_RADIUS_FACTOR,
};
use super::outcome::LostReason;
use crate::features::FrameFeatures;
use crate::lie::Se3;
use crate::matching::{match_brute_force, match_guided, Match, MatchConfig};
use crate::ransac::{ransac, Correspondence, RigidEstimator, UniformSampler};
use crate::refine::{refine_pose, Observation};

/// A relative-pose registration of the current frame against a keyframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    /// The keyframe's frame seen from the current one.
    pub current_from_keyframe: Se3,
    /// Descriptor matches.
    pub matches: usize,
    /// Inliers after refinement.
    pub inliers: usize,
}

/// What a registration needs besides the two feature sets.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Registrar<'a> {
    pub camera: &'a PinholeCamera,
    pub config: &'a SlamConfig,
    /// The feature pyramid's scale between octaves.
    pub scale_factor: f32,
}

fn to_f64(p: &Point3<f32>) -> Point3<f64> {
    Point3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z))
}

impl Registrar<'_> {
    /// Registers `features` (of frame `frame_index`) against `keyframe` (keyframe `kf`); with
    /// a guess (`current_from_keyframe`) matching is guided, else brute force. RANSAC draws
    /// from a generator seeded by the config's seed, the frame and the keyframe.
    pub fn register(
        &self,
        kf: usize,
        keyframe: &FrameFeatures,
        features: &FrameFeatures,
        guess: Option<&Se3>,
        frame_index: usize,
    ) -> Result<Registration, LostReason> {
        let config = self.config;
        let scale = self.scale_factor;
        let mut matches: Vec<Match> = Vec::new();
        if let Some(g) = guess {
            matches = match_guided(keyframe, features, g, self.camera, scale, &config.matching);
            if matches.len() < WIDE_SEARCH_BELOW_INLIER_MULTIPLE * config.min_inliers {
                let wide = MatchConfig {
                    radius_px: config.matching.radius_px * WIDE_SEARCH_RADIUS_FACTOR,
                    ..config.matching
                };
                let more = match_guided(keyframe, features, g, self.camera, scale, &wide);
                if more.len() > matches.len() {
                    matches = more;
                }
            }
        }
        if matches.len() < BRUTE_FORCE_BELOW_INLIER_MULTIPLE * config.min_inliers {
            let brute = match_brute_force(
                &keyframe.descriptors,
                &features.descriptors,
                &config.matching,
            );
            if brute.len() > matches.len() {
                matches = brute;
            }
        }
        if matches.len() < config.min_inliers {
            return Err(LostReason::TooFewMatches {
                matches: matches.len(),
            });
        }
        // RANSAC over matches with depth on both sides.
        let (data, index): (Vec<Correspondence>, Vec<usize>) = matches
            .iter()
            .enumerate()
            .filter_map(|(m, mt)| {
                let a = keyframe.points_in_camera[mt.query]?;
                let b = features.points_in_camera[mt.train]?;
                Some((
                    Correspondence {
                        point_in_a: to_f64(&a),
                        point_in_b: to_f64(&b),
                    },
                    m,
                ))
            })
            .unzip();
        let mut sampler = UniformSampler::new(
            config.seed ^ (frame_index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ kf as u64,
        );
        let Some(found) = ransac(
            &RigidEstimator,
            &config.threshold,
            &mut sampler,
            &data,
            &config.ransac,
        ) else {
            return Err(LostReason::TooFewInliers { inliers: 0 });
        };
        let mut ransac_inliers = vec![false; matches.len()];
        for (&m, &inl) in index.iter().zip(&found.inliers) {
            ransac_inliers[m] = inl;
        }
        let initial = found.model;
        let observations: Vec<Observation> = matches
            .iter()
            .zip(&ransac_inliers)
            .filter_map(|(mt, &inl)| {
                let p = keyframe.points_in_camera[mt.query]?;
                let k = &features.keypoints[mt.train];
                let depth = features.points_in_camera[mt.train].map(|q| f64::from(q.z));
                let sigma = f64::from(scale).powi(i32::from(k.octave));
                let obs = Observation {
                    point_in_reference: to_f64(&p),
                    pixel: [f64::from(k.x), f64::from(k.y)],
                    depth_m: depth,
                    sigma_px: sigma,
                };
                // RANSAC outliers with depth are dropped; matches without current depth are
                // kept if they reproject near their keypoint under the RANSAC pose.
                if depth.is_some() {
                    return inl.then_some(obs);
                }
                let q = initial * obs.point_in_reference;
                let px = self.camera.project(&q)?;
                let e = ((px.x - obs.pixel[0]).powi(2) + (px.y - obs.pixel[1]).powi(2)).sqrt();
                (e < DEPTHLESS_MATCH_GATE_SIGMA * sigma).then_some(obs)
            })
            .collect();
        let Some(refined) = refine_pose(
            &observations,
            &initial,
            self.camera,
            REFINE_ROUNDS,
            REFINE_ITERATIONS,
        ) else {
            return Err(LostReason::TooFewInliers { inliers: 0 });
        };
        let inliers = refined.inlier_count();
        if inliers < config.min_inliers {
            return Err(LostReason::TooFewInliers { inliers });
        }
        Ok(Registration {
            current_from_keyframe: refined.current_from_reference,
            matches: matches.len(),
            inliers,
        })
    }
}
