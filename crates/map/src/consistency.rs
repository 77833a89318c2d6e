//! Multi-view consistency: how far a map's keyframes agree with what the map made of them.
//!
//! Every stored observation cell (a keyframe's pixels aggregated in one camera-frame cell,
//! [`crate::observation`]) is one vote of its keyframe for its own most likely class, cast in
//! the voxel its mean point lands in at the keyframe's current pose. A voxel's consistency is
//! the share of its votes that name its fused label; the map's is the mean over voxels with
//! at least [`Consistency::min_votes`] votes. A segmenter whose single-frame labels agree
//! across views scores high; one whose labels flicker from view to view scores low, however
//! the map fuses them. Frozen keyframes ([`crate::MapConfig::max_kept_keyframes`]) have no
//! stored observations and cast no votes.

use rustc_hash::FxHashMap as HashMap;

use nalgebra::Point3;

use crate::SemanticVoxelMap;

/// A map's multi-view consistency (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Consistency {
    /// Mean over the voxels counted of the share of their votes naming their fused label.
    pub mean_voxel_agreement: f64,
    /// Share of all votes naming their voxel's fused label.
    pub vote_agreement: f64,
    /// Voxels counted.
    pub voxels: usize,
    /// Votes cast in them.
    pub votes: usize,
    /// The fewest votes a voxel needs to be counted.
    pub min_votes: usize,
}

/// The consistency of `map` over voxels with at least `min_votes` votes (`None` where none
/// has).
pub fn consistency(map: &SemanticVoxelMap, min_votes: usize) -> Option<Consistency> {
    let size = map.config().voxel_size_m;
    // Voxel → (votes, agreeing votes, fused label).
    // Fx hashing: the tally's order, so the mean's rounding, is the same on every run.
    let mut tally: HashMap<[i64; 3], (usize, usize)> = HashMap::default();
    let mut distribution = vec![0.0f32; map.classes()];
    for kept in map.observations.values() {
        let (pose, observation) = (&kept.world_from_camera, &kept.observation);
        for (cell, p) in observation.points_in_camera.iter().enumerate() {
            let q = pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let point = Point3::new(q.x as f32, q.y as f32, q.z as f32);
            let Some(voxel) = map.query(&point) else {
                continue;
            };
            observation.distribution(cell, &mut distribution);
            let own = distribution
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(k, _)| k);
            let key = [point.x, point.y, point.z].map(|v| (v / size).floor() as i64);
            let entry = tally.entry(key).or_default();
            entry.0 += 1;
            entry.1 += usize::from(own == usize::from(voxel.label));
        }
    }
    let counted: Vec<&(usize, usize)> =
        tally.values().filter(|t| t.0 >= min_votes.max(1)).collect();
    if counted.is_empty() {
        return None;
    }
    let votes: usize = counted.iter().map(|t| t.0).sum();
    let agreeing: usize = counted.iter().map(|t| t.1).sum();
    Some(Consistency {
        mean_voxel_agreement: counted.iter().map(|t| t.1 as f64 / t.0 as f64).sum::<f64>()
            / counted.len() as f64,
        vote_agreement: agreeing as f64 / votes as f64,
        voxels: counted.len(),
        votes,
        min_votes: min_votes.max(1),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame, Se3};
    use pvmap_semantics::ProbabilityImage;

    #[test]
    fn agreeing_views_score_one_and_a_dissenting_view_lowers_every_voxel_it_sees() {
        // Expect: three views of a wall labelled class 1 score 1.0; a fourth view labelling it
        // class 0 (outvoted: the fused label stays 1) makes every voxel 3 of 4 votes = 0.75.
        let camera = CameraPreset::PrimeSense.camera().scaled_to(32, 24).unwrap();
        let frame = RgbdFrame::new(
            0.0,
            RgbImage::filled(32, 24, [9; 3]),
            DepthImage::filled(32, 24, 2.0),
        )
        .unwrap();
        let one = ProbabilityImage::new(32, 24, 2, [0.1, 0.9].repeat(32 * 24)).unwrap();
        let zero = ProbabilityImage::new(32, 24, 2, [0.8, 0.2].repeat(32 * 24)).unwrap();
        let mut map = SemanticVoxelMap::new(crate::MapConfig::default(), 2).unwrap();
        for k in 0..3 {
            map.integrate(
                crate::ObservationId(k),
                &Se3::identity(),
                &frame,
                &camera,
                &one,
            )
            .unwrap();
        }
        let c = consistency(&map, 1).unwrap();
        assert!((c.mean_voxel_agreement - 1.0).abs() < 1e-12, "{c:?}");
        map.integrate(
            crate::ObservationId(3),
            &Se3::identity(),
            &frame,
            &camera,
            &zero,
        )
        .unwrap();
        let c = consistency(&map, 4).unwrap();
        assert!((c.mean_voxel_agreement - 0.75).abs() < 1e-9, "{c:?}");
        assert!((c.vote_agreement - 0.75).abs() < 1e-9, "{c:?}");
        assert!(consistency(&map, 5).is_none());
    }

    #[test]
    fn the_scores_are_the_same_to_the_bit_on_every_call() {
        // Expect: voxels with different shares of agreeing votes (per-pixel labels that vary
        // by view) give one mean, bit for bit, however often it is computed (the tally's
        // order does not depend on a per-process hash seed).
        let camera = CameraPreset::PrimeSense.camera().scaled_to(64, 48).unwrap();
        let frame = RgbdFrame::new(
            0.0,
            RgbImage::filled(64, 48, [9; 3]),
            DepthImage::filled(64, 48, 1.0),
        )
        .unwrap();
        let mut map = SemanticVoxelMap::new(crate::MapConfig::default(), 3).unwrap();
        for k in 0..5u64 {
            let p: Vec<f32> = (0..64 * 48)
                .flat_map(|i| {
                    let label = (i as u64 * (k + 1) / 7 + k) % 3;
                    (0..3u64).map(move |c| if c == label { 0.8 } else { 0.1 })
                })
                .collect();
            let probabilities = ProbabilityImage::new(64, 48, 3, p).unwrap();
            map.integrate(
                crate::ObservationId(k),
                &Se3::identity(),
                &frame,
                &camera,
                &probabilities,
            )
            .unwrap();
        }
        let first = consistency(&map, 1).unwrap();
        assert!(
            first.mean_voxel_agreement < 0.99 && first.voxels > 100,
            "{first:?}"
        );
        for _ in 0..8 {
            let again = consistency(&map, 1).unwrap();
            assert_eq!(
                again.mean_voxel_agreement.to_bits(),
                first.mean_voxel_agreement.to_bits()
            );
        }
    }
}
