//! RANSAC as three traits — an [`Estimator`] (minimal-sample fits and residuals), a
//! [`Consensus`] (residuals → score and inlier mask) and a [`Sampler`] (seeded, so runs are
//! reproducible) — and a driver with an adaptive iteration count and local optimisation
//! (a refit on the inliers, kept when it scores better).
//!
//! [`RigidEstimator`] fits `camera_b_from_camera_a` to 3D–3D correspondences with Umeyama's
//! method; [`DepthScaledThreshold`] accepts a correspondence when its error is within a bound
//! that grows with the square of depth, as Kinect-class depth noise does.

use nalgebra::Point3;
use pvmap_core::rng::Rng;

use crate::align::umeyama;
use crate::lie::Se3;

/// Fits models to minimal samples and measures each datum against a model.
pub trait Estimator {
    /// A datum (e.g. a correspondence).
    type Datum;
    /// The model fitted.
    type Model: Clone;
    /// Data in a minimal sample.
    const SAMPLE_SIZE: usize;

    /// Fits models to a minimal sample, pushing them into `out` (which the driver clears). A
    /// degenerate sample leaves `out` empty.
    fn fit(&self, sample: &[&Self::Datum], out: &mut Vec<Self::Model>);

    /// The residual of one datum under a model (non-negative).
    fn residual(&self, model: &Self::Model, datum: &Self::Datum) -> f64;

    /// Refits on all inliers (local optimisation); `None` if that is degenerate.
    fn refit(&self, inliers: &[&Self::Datum]) -> Option<Self::Model>;
}

/// Turns residuals into a score (higher is better) and an inlier mask.
pub trait Consensus<D> {
    /// Scores residuals of `data`; writes the inlier mask.
    fn score(&self, data: &[D], residuals: &[f64], inliers: &mut Vec<bool>) -> f64;
}

/// Draws minimal samples.
pub trait Sampler {
    /// Writes `k` distinct indices below `n` into `out`.
    fn sample(&mut self, n: usize, k: usize, out: &mut Vec<usize>);
}

/// Uniform sampling from a seeded generator.
#[derive(Debug, Clone)]
pub struct UniformSampler {
    rng: Rng,
}

impl UniformSampler {
    /// A sampler from a seed.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Rng::new(seed),
        }
    }
}

impl Sampler for UniformSampler {
    fn sample(&mut self, n: usize, k: usize, out: &mut Vec<usize>) {
        out.clear();
        if k > n {
            return;
        }
        while out.len() < k {
            let i = self.rng.below(n);
            if !out.contains(&i) {
                out.push(i);
            }
        }
    }
}

/// RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacConfig {
    /// Iteration cap.
    pub max_iterations: usize,
    /// Probability of drawing at least one all-inlier sample, for the adaptive stop.
    pub confidence: f64,
    /// Fewest inliers a result may have.
    pub min_inliers: usize,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            max_iterations: 1000,
            confidence: 0.999,
            min_inliers: 6,
        }
    }
}

/// A RANSAC result.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult<M> {
    /// The best model.
    pub model: M,
    /// Which data are its inliers.
    pub inliers: Vec<bool>,
    /// Its consensus score.
    pub score: f64,
    /// Iterations run.
    pub iterations: usize,
}

impl<M> RansacResult<M> {
    /// Number of inliers.
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// Runs RANSAC; `None` if no model reaches `min_inliers`.
pub fn ransac<E, C, S>(
    estimator: &E,
    consensus: &C,
    sampler: &mut S,
    data: &[E::Datum],
    config: &RansacConfig,
) -> Option<RansacResult<E::Model>>
where
    E: Estimator,
    C: Consensus<E::Datum>,
    S: Sampler,
{
    let n = data.len();
    if n < E::SAMPLE_SIZE {
        return None;
    }
    let mut best: Option<RansacResult<E::Model>> = None;
    let mut indices = Vec::with_capacity(E::SAMPLE_SIZE);
    let mut models = Vec::new();
    let mut residuals = vec![0.0; n];
    let mut mask = Vec::with_capacity(n);
    let mut needed = config.max_iterations;
    let mut iteration = 0;
    let evaluate = |model: &E::Model, residuals: &mut Vec<f64>, mask: &mut Vec<bool>| -> f64 {
        for (r, d) in residuals.iter_mut().zip(data) {
            *r = estimator.residual(model, d);
        }
        consensus.score(data, residuals, mask)
    };
    while iteration < needed.min(config.max_iterations) {
        iteration += 1;
        sampler.sample(n, E::SAMPLE_SIZE, &mut indices);
        let sample: Vec<&E::Datum> = indices.iter().map(|&i| &data[i]).collect();
        models.clear();
        estimator.fit(&sample, &mut models);
        for model in &models {
            let score = evaluate(model, &mut residuals, &mut mask);
            if best.as_ref().is_none_or(|b| score > b.score) {
                // Local optimisation: refit on the inliers, keep it if it scores better.
                let inliers: Vec<&E::Datum> = data
                    .iter()
                    .zip(&mask)
                    .filter(|(_, &m)| m)
                    .map(|(d, _)| d)
                    .collect();
                let mut candidate = RansacResult {
                    model: model.clone(),
                    inliers: mask.clone(),
                    score,
                    iterations: iteration,
                };
                if let Some(refit) = estimator.refit(&inliers) {
                    let mut refit_mask = Vec::with_capacity(n);
                    let refit_score = evaluate(&refit, &mut residuals, &mut refit_mask);
                    if refit_score > score {
                        candidate = RansacResult {
                            model: refit,
                            inliers: refit_mask,
                            score: refit_score,
                            iterations: iteration,
                        };
                    }
                }
                let ratio = candidate.inlier_count() as f64 / n as f64;
                let p_all_inliers = ratio.powi(E::SAMPLE_SIZE as i32);
                if p_all_inliers >= 1.0 - 1e-12 {
                    needed = iteration;
                } else if p_all_inliers > 0.0 {
                    needed = ((1.0 - config.confidence).ln() / (1.0 - p_all_inliers).ln()).ceil()
                        as usize;
                }
                best = Some(candidate);
            }
        }
    }
    best.filter(|b| b.inlier_count() >= config.min_inliers)
        .map(|mut b| {
            b.iterations = iteration;
            b
        })
}

/// A 3D–3D correspondence: a point seen in camera a and the same point in camera b.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// The point in camera a.
    pub point_in_a: Point3<f64>,
    /// The point in camera b.
    pub point_in_b: Point3<f64>,
}

/// Fits `b_from_a` to three correspondences (Umeyama, no scale); residual `‖b − T a‖` metres.
#[derive(Debug, Clone, Copy, Default)]
pub struct RigidEstimator;

impl Estimator for RigidEstimator {
    type Datum = Correspondence;
    type Model = Se3;
    const SAMPLE_SIZE: usize = 3;

    fn fit(&self, sample: &[&Correspondence], out: &mut Vec<Se3>) {
        if let Some(m) = self.refit(sample) {
            out.push(m);
        }
    }

    fn residual(&self, model: &Se3, d: &Correspondence) -> f64 {
        (model * d.point_in_a - d.point_in_b).norm()
    }

    fn refit(&self, inliers: &[&Correspondence]) -> Option<Se3> {
        let a: Vec<Point3<f64>> = inliers.iter().map(|c| c.point_in_a).collect();
        let b: Vec<Point3<f64>> = inliers.iter().map(|c| c.point_in_b).collect();
        // Samples whose points are nearly collinear give unstable rotations.
        umeyama(&a, &b, false).map(|s| s.rigid)
    }
}

/// Inliers are correspondences with `residual ≤ base_m + per_m2 · z²` (z the depth of the
/// point in camera b); the score is the inlier count, ties broken by lower total residual.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthScaledThreshold {
    /// Threshold at zero depth, metres.
    pub base_m: f64,
    /// Growth with squared depth, metres per square metre.
    pub per_m2: f64,
}

impl Default for DepthScaledThreshold {
    fn default() -> Self {
        // About three σ of the Kinect's axial noise, 0.0012 + 0.0019 (z − 0.4)².
        Self {
            base_m: 0.01,
            per_m2: 0.006,
        }
    }
}

impl Consensus<Correspondence> for DepthScaledThreshold {
    fn score(&self, data: &[Correspondence], residuals: &[f64], inliers: &mut Vec<bool>) -> f64 {
        inliers.clear();
        let mut count = 0.0f64;
        let mut total = 0.0f64;
        for (d, &r) in data.iter().zip(residuals) {
            let z = d.point_in_b.z;
            let limit = self.base_m + self.per_m2 * z * z;
            let inlier = r <= limit;
            inliers.push(inlier);
            if inlier {
                count += 1.0;
                total += r / limit;
            }
        }
        // Each inlier adds one; the normalised residual sum (< count) only breaks ties.
        count + (1.0 - total / count.max(1.0)) * 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie;
    use nalgebra::Vector6;

    /// 60 inliers + 40 random outliers → the driver lands a model whose inlier count is 60 and
    /// which matches the true motion.
    #[test]
    fn rigid_ransac_with_outliers() {
        let mut rng = Rng::new(21);
        let truth = lie::exp(&Vector6::new(0.05, -0.02, 0.1, 0.02, -0.05, 0.03));
        let mut data = Vec::new();
        for k in 0..100 {
            let a = Point3::new(
                rng.range(-1.5, 1.5),
                rng.range(-1.0, 1.0),
                rng.range(0.8, 4.0),
            );
            let b = if k < 60 {
                truth * a + nalgebra::Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.001
            } else {
                Point3::new(
                    rng.range(-1.5, 1.5),
                    rng.range(-1.0, 1.0),
                    rng.range(0.8, 4.0),
                )
            };
            data.push(Correspondence {
                point_in_a: a,
                point_in_b: b,
            });
        }
        let result = ransac(
            &RigidEstimator,
            &DepthScaledThreshold::default(),
            &mut UniformSampler::new(1),
            &data,
            &RansacConfig::default(),
        )
        .unwrap();
        assert_eq!(result.inlier_count(), 60);
        assert!(result.inliers[..60].iter().all(|&b| b));
        let err = lie::log(&(truth.inverse() * result.model)).norm();
        assert!(err < 2e-3, "{err}");
        assert!(
            result.iterations < 200,
            "adaptive stop: {}",
            result.iterations
        );
        // Same seed, same result.
        let again = ransac(
            &RigidEstimator,
            &DepthScaledThreshold::default(),
            &mut UniformSampler::new(1),
            &data,
            &RansacConfig::default(),
        )
        .unwrap();
        assert_eq!(again, result);
    }

    /// Too few data, or only outliers, give no model.
    #[test]
    fn no_model_without_support() {
        let mut rng = Rng::new(2);
        let data: Vec<Correspondence> = (0..30)
            .map(|_| Correspondence {
                point_in_a: Point3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(1.0, 3.0),
                ),
                point_in_b: Point3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(1.0, 3.0),
                ),
            })
            .collect();
        let config = RansacConfig {
            min_inliers: 10,
            ..RansacConfig::default()
        };
        assert!(ransac(
            &RigidEstimator,
            &DepthScaledThreshold::default(),
            &mut UniformSampler::new(3),
            &data,
            &config
        )
        .is_none());
        assert!(ransac(
            &RigidEstimator,
            &DepthScaledThreshold::default(),
            &mut UniformSampler::new(3),
            &data[..2],
            &config
        )
        .is_none());
    }
}
