//! Descriptor matching by Hamming distance: brute force with a ratio test and cross-check, and
//! guided matching that searches only near where a predicted pose projects each 3D point.

use nalgebra::Point3;
use pvmap_core::PinholeCamera;

use crate::features::{hamming, Descriptor, FrameFeatures};
use crate::lie::Se3;

/// A match between feature `query` of one set and feature `train` of another.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Match {
    /// Index into the first (query) set.
    pub query: usize,
    /// Index into the second (train) set.
    pub train: usize,
    /// Hamming distance.
    pub distance: u32,
}

/// Matching thresholds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatchConfig {
    /// Largest accepted Hamming distance (of 256 bits).
    pub max_distance: u32,
    /// Best distance must be below this fraction of the second best.
    pub ratio: f32,
    /// Guided search radius at octave 0, pixels (grows with the octave's scale).
    pub radius_px: f32,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            max_distance: 64,
            ratio: 0.85,
            radius_px: 12.0,
        }
    }
}

/// Best and second-best distances and the best index.
#[inline]
fn best_two(
    d: &Descriptor,
    candidates: impl Iterator<Item = usize>,
    set: &[Descriptor],
) -> (u32, u32, usize) {
    let (mut best, mut second, mut arg) = (u32::MAX, u32::MAX, usize::MAX);
    for j in candidates {
        let h = hamming(d, &set[j]);
        if h < best {
            second = best;
            best = h;
            arg = j;
        } else if h < second {
            second = h;
        }
    }
    (best, second, arg)
}

fn passes(best: u32, second: u32, config: &MatchConfig) -> bool {
    best <= config.max_distance
        && (second == u32::MAX || (best as f32) < config.ratio * second as f32)
}

/// Brute-force matching of `query` against `train`: ratio test, then a cross-check (the train
/// descriptor's own best match must be the query descriptor).
pub fn match_brute_force(
    query: &[Descriptor],
    train: &[Descriptor],
    config: &MatchConfig,
) -> Vec<Match> {
    if query.is_empty() || train.is_empty() {
        return Vec::new();
    }
    // Reverse best for the cross-check.
    let reverse: Vec<usize> = train
        .iter()
        .map(|t| best_two(t, 0..query.len(), query).2)
        .collect();
    query
        .iter()
        .enumerate()
        .filter_map(|(i, q)| {
            let (best, second, j) = best_two(q, 0..train.len(), train);
            (passes(best, second, config) && reverse[j] == i).then_some(Match {
                query: i,
                train: j,
                distance: best,
            })
        })
        .collect()
}

/// Guided matching: each reference feature with a 3D point is moved into the current camera by
/// `current_from_reference`, projected, and matched against current features near its
/// projection on nearby octaves. One-to-one: a current feature claimed twice keeps the closer.
pub fn match_guided(
    reference: &FrameFeatures,
    current: &FrameFeatures,
    current_from_reference: &Se3,
    camera: &PinholeCamera,
    scale_factor: f32,
    config: &MatchConfig,
) -> Vec<Match> {
    let mut claimed: Vec<Option<(u32, usize)>> = vec![None; current.len()];
    let mut candidates: Vec<usize> = Vec::with_capacity(32);
    for (i, point) in reference.points_in_camera.iter().enumerate() {
        let Some(p) = point else { continue };
        let p =
            current_from_reference * Point3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z));
        let Some(pixel) = camera.project(&p) else {
            continue;
        };
        if !camera.contains(&pixel) {
            continue;
        }
        let octave = reference.keypoints[i].octave;
        let radius = config.radius_px * scale_factor.powi(i32::from(octave));
        let (px, py) = (pixel.x as f32, pixel.y as f32);
        candidates.clear();
        current.grid.for_each_near(px, py, radius, |j| {
            let k = &current.keypoints[j];
            if k.octave.abs_diff(octave) <= 1
                && (k.x - px).abs() <= radius
                && (k.y - py).abs() <= radius
            {
                candidates.push(j);
            }
        });
        let (best, second, j) = best_two(
            &reference.descriptors[i],
            candidates.iter().copied(),
            &current.descriptors,
        );
        if j == usize::MAX || !passes(best, second, config) {
            continue;
        }
        match claimed[j] {
            Some((d, _)) if d <= best => {}
            _ => claimed[j] = Some((best, i)),
        }
    }
    claimed
        .iter()
        .enumerate()
        .filter_map(|(j, c)| {
            c.map(|(distance, i)| Match {
                query: i,
                train: j,
                distance,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvmap_core::rng::Rng;

    fn random_descriptor(rng: &mut Rng) -> Descriptor {
        [
            rng.next_u64(),
            rng.next_u64(),
            rng.next_u64(),
            rng.next_u64(),
        ]
    }

    fn flip_bits(d: &Descriptor, n: usize, rng: &mut Rng) -> Descriptor {
        let mut out = *d;
        let mut flipped = std::collections::BTreeSet::new();
        while flipped.len() < n {
            flipped.insert(rng.below(256));
        }
        for b in flipped {
            out[b / 64] ^= 1 << (b % 64);
        }
        out
    }

    /// Noisy copies (20 of 256 bits flipped) of a shuffled set are matched back to their
    /// originals, and unrelated descriptors are not matched.
    #[test]
    fn brute_force_recovers_a_permutation() {
        let mut rng = Rng::new(4);
        let train: Vec<Descriptor> = (0..300).map(|_| random_descriptor(&mut rng)).collect();
        let perm: Vec<usize> = (0..300).map(|i| (i * 7 + 3) % 300).collect();
        let mut query: Vec<Descriptor> = perm
            .iter()
            .map(|&j| flip_bits(&train[j], 20, &mut rng))
            .collect();
        query.extend((0..50).map(|_| random_descriptor(&mut rng)));
        let matches = match_brute_force(&query, &train, &MatchConfig::default());
        assert_eq!(matches.len(), 300);
        for m in &matches {
            assert_eq!(m.train, perm[m.query]);
            assert_eq!(m.distance, 20);
        }
    }
}
