//! The run-time choice of vector instructions for the map's hot loops.
//!
//! The aggregation of a band of rows ([`crate::observe`]) and the fusion of a block are
//! compiled twice on x86-64: for the baseline (SSE2) and with AVX2 enabled, and chosen at run
//! time. Both paths perform the same IEEE operations in the same order (Rust never contracts
//! `a · b + c` into a fused multiply-add, and no FMA is enabled), so maps are bit-identical
//! across CPUs; the test below checks it. The Full update, the TopK update's choice of
//! untracked candidates and a pixel's probability sums are written with AVX2 intrinsics (in
//! `fusion`, and `add_assign_avx2` here), repeating the portable result (lane for lane, or the
//! same candidates in the same order); the rest is the portable code compiled for AVX2.
//!
//! The choice follows `pvmap_core::cpu`'s policy: the hot loops are generic over a
//! [`Simd`](pvmap_core::cpu::Simd) token, compiled once for `Portable` and once for `Avx2`
//! (inside a `#[target_feature(enable = "avx2")]` function), and an AVX2 kernel is reached only
//! through an [`Avx2`] token, which only detection makes.

use pvmap_core::cpu::Avx2;

#[cfg(test)]
use std::sync::atomic::{AtomicBool, Ordering};

/// Tests set this to run the portable path (the paths agree, so other tests are unaffected).
#[cfg(test)]
static PORTABLE_ONLY: AtomicBool = AtomicBool::new(false);

/// The AVX2 token where this CPU has AVX2 (detected once; always `None` off x86-64, where
/// only the portable path is compiled).
#[inline]
pub(crate) fn avx2() -> Option<Avx2> {
    #[cfg(test)]
    if PORTABLE_ONLY.load(Ordering::Relaxed) {
        return None;
    }
    Avx2::detect()
}

/// `acc[i] += add[i]` over the shorter of the two, on AVX2 (the token proves this CPU has it):
/// the same IEEE additions as the portable loop, one per element.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(unsafe_code)]
pub(crate) fn add_assign(avx2: Avx2, acc: &mut [f32], add: &[f32]) {
    let _ = avx2;
    // SAFETY: an `Avx2` token exists only where detection found AVX2.
    unsafe { add_assign_avx2(acc, add) }
}

/// `acc[i] += add[i]` over the shorter of the two, in 256-bit lanes: the same IEEE additions
/// as the portable loop, one per element.
///
/// # Safety
/// The CPU must have AVX2 (an [`Avx2`] token: [`add_assign`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code)]
unsafe fn add_assign_avx2(acc: &mut [f32], add: &[f32]) {
    use std::arch::x86_64::{
        _mm256_add_ps, _mm256_loadu_ps, _mm256_storeu_ps, _mm_add_ps, _mm_loadu_ps, _mm_storeu_ps,
    };
    let n = acc.len().min(add.len());
    let (a, b) = (acc.as_mut_ptr(), add.as_ptr());
    let mut i = 0;
    // SAFETY: every access is below `n`, within both slices; unaligned loads and stores.
    unsafe {
        while i + 8 <= n {
            _mm256_storeu_ps(
                a.add(i),
                _mm256_add_ps(_mm256_loadu_ps(a.add(i)), _mm256_loadu_ps(b.add(i))),
            );
            i += 8;
        }
        if i + 4 <= n {
            _mm_storeu_ps(
                a.add(i),
                _mm_add_ps(_mm_loadu_ps(a.add(i)), _mm_loadu_ps(b.add(i))),
            );
            i += 4;
        }
        while i < n {
            *a.add(i) += *b.add(i);
            i += 1;
        }
    }
}

/// For tests of an AVX2 kernel: the AVX2 token where this CPU has AVX2, saying so when it has
/// not (the test then has nothing to compare).
#[cfg(test)]
pub(crate) fn avx2_to_compare() -> Option<Avx2> {
    let token = Avx2::detect();
    if token.is_none() {
        eprintln!("this CPU has no AVX2: nothing to compare");
    }
    token
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{observe, LabelStorage, MapConfig, ObservationId, SemanticVoxelMap};
    use pvmap_semantics::ProbabilityImage;
    use pvmap_sim::{look_pose, render_with_sensor, ScenePreset, SynthConfig};

    /// The portable and the AVX2 paths give bit-identical observations and maps (Full and
    /// TopK(4), two overlapping frames of the synthetic living room with seeded random
    /// probabilities, every pixel and every second one).
    #[test]
    fn vector_paths_agree() {
        let config = SynthConfig::default();
        let scene = ScenePreset::LivingRoom.build(3);
        let poses = [
            look_pose(nalgebra::Vector3::new(2.5, 2.0, 1.4), 2.6, -0.2),
            look_pose(nalgebra::Vector3::new(2.3, 2.1, 1.4), 2.5, -0.25),
        ];
        let classes = 38;
        let mut rng = pvmap_core::rng::Rng::new(0x9E37_79B9_7F4A_7C15);
        let frames: Vec<_> = poses
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                let (_, frame) = render_with_sensor(&config, &scene, pose, pose, i);
                let n = (frame.width() * frame.height()) as usize;
                let mut probs = Vec::with_capacity(n * classes);
                for _ in 0..n {
                    let row: Vec<f32> = (0..classes)
                        .map(|_| (rng.uniform() as f32).powi(6))
                        .collect();
                    let total: f32 = row.iter().sum();
                    probs.extend(row.iter().map(|p| p / total));
                }
                let probabilities =
                    ProbabilityImage::new(frame.width(), frame.height(), classes, probs).unwrap();
                (frame, probabilities)
            })
            .collect();
        let run = |portable: bool, storage: LabelStorage, stride: usize| {
            PORTABLE_ONLY.store(portable, Ordering::Relaxed);
            let mut map = SemanticVoxelMap::new(
                MapConfig {
                    storage,
                    pixel_stride: stride,
                    ..MapConfig::default()
                },
                classes,
            )
            .unwrap();
            let mut observations = Vec::new();
            for (i, ((frame, probabilities), pose)) in frames.iter().zip(&poses).enumerate() {
                observations.push(
                    observe(frame, &config.camera, probabilities, 0.02, 0.1, 4.0, stride).unwrap(),
                );
                map.integrate(
                    ObservationId(i as u64),
                    pose,
                    frame,
                    &config.camera,
                    probabilities,
                )
                .unwrap();
            }
            PORTABLE_ONLY.store(false, Ordering::Relaxed);
            (observations, map)
        };
        if Avx2::detect().is_none() {
            eprintln!("this CPU has no AVX2: only the portable path runs");
        }
        for stride in [1, 2] {
            for storage in [LabelStorage::Full, LabelStorage::TopK(4)] {
                let (obs_portable, map_portable) = run(true, storage, stride);
                let (obs_vector, map_vector) = run(false, storage, stride);
                assert!(map_portable.voxel_count() > 10_000);
                assert!(
                    obs_portable == obs_vector,
                    "{storage:?}, stride {stride}: observations differ"
                );
                assert!(
                    map_portable == map_vector,
                    "{storage:?}, stride {stride}: maps differ"
                );
            }
        }
    }
}
