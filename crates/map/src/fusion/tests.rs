//! The label update against references: proptest laws, brute force, and the kernels bit for bit.

use super::candidates::Observed;
#[cfg(target_arch = "x86_64")]
use super::full::update_full_counts_avx2;
use super::full::update_full_counts_portable;
use pvmap_core::cpu::Portable;

use super::*;
use proptest::prelude::*;

fn distribution(c: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(0.001f32..1.0, c).prop_map(|v| {
        let s: f32 = v.iter().sum();
        v.into_iter().map(|x| x / s).collect()
    })
}

fn full_from(observations: &[Vec<f32>], c: usize) -> Vec<f32> {
    let mut post = vec![-(c as f32).ln(); c];
    let mut lq = vec![0.0; c];
    for o in observations {
        log_likelihood(o, 1e-3, &mut lq);
        update_full(&mut post, &lq);
    }
    post.iter().map(|l| l.exp()).collect()
}

proptest! {
    /// A uniform likelihood leaves the posterior unchanged (Full and TopK).
    #[test]
    fn uniform_likelihood_is_neutral(obs in distribution(6)) {
        let c = 6;
        let mut post = vec![-(c as f32).ln(); c];
        let mut lq = vec![0.0; c];
        log_likelihood(&obs, 1e-3, &mut lq);
        update_full(&mut post, &lq);
        let before = post.clone();
        log_likelihood(&vec![1.0 / c as f32; c], 1e-3, &mut lq);
        update_full(&mut post, &lq);
        for (a, b) in before.iter().zip(&post) {
            prop_assert!((a - b).abs() < 1e-5);
        }
        let mut entries = vec![TopKEntry::default(); 3];
        let mut residual = uniform_topk(3, c, &mut entries);
        update_topk(&mut entries, &mut residual, &obs, 1e-3);
        let mut before = vec![0.0; c];
        topk_distribution(&entries, residual, &mut before);
        update_topk(&mut entries, &mut residual, &vec![1.0 / c as f32; c], 1e-3);
        let mut after = vec![0.0; c];
        topk_distribution(&entries, residual, &mut after);
        for (a, b) in before.iter().zip(&after) {
            // Stored log-probabilities are quantised to 1/256 nat: ±0.4 % of each value.
            prop_assert!((a - b).abs() < 0.01 * a.max(*b) + 1e-4, "{:?} vs {:?}", before, after);
        }
    }

    /// The posterior sums to one (Full; TopK including its residual).
    #[test]
    fn posterior_sums_to_one(o1 in distribution(8), o2 in distribution(8)) {
        let p = full_from(&[o1.clone(), o2.clone()], 8);
        prop_assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        let mut entries = vec![TopKEntry::default(); 3];
        let mut residual = uniform_topk(3, 8, &mut entries);
        for o in [&o1, &o2] {
            update_topk(&mut entries, &mut residual, o, 1e-3);
        }
        let mass: f32 = entries.iter().map(|e| dequantise(e.log_prob).exp()).sum::<f32>() + dequantise(residual).exp();
        prop_assert!((mass - 1.0).abs() < 0.01, "{}", mass);
    }

    /// In Full mode the order of observations does not matter.
    #[test]
    fn order_does_not_matter(o1 in distribution(5), o2 in distribution(5), o3 in distribution(5)) {
        let a = full_from(&[o1.clone(), o2.clone(), o3.clone()], 5);
        let b = full_from(&[o3, o1, o2], 5);
        for (x, y) in a.iter().zip(&b) {
            prop_assert!((x - y).abs() < 1e-5);
        }
    }

    /// TopK(C) equals Full, to the quantisation of stored log-probabilities.
    #[test]
    fn topk_c_equals_full(obs in prop::collection::vec(distribution(6), 1..6)) {
        let full = full_from(&obs, 6);
        let mut entries = vec![TopKEntry::default(); 6];
        let mut residual = uniform_topk(6, 6, &mut entries);
        for o in &obs {
            update_topk(&mut entries, &mut residual, o, 1e-3);
        }
        let mut top = vec![0.0; 6];
        topk_distribution(&entries, residual, &mut top);
        for (x, y) in full.iter().zip(&top) {
            prop_assert!((x - y).abs() < 0.01, "{:?} vs {:?}", full, top);
        }
    }
}

/// Seeded posteriors (a few random Full updates from uniform) and quantised counts
/// (some all zero) for `c` classes.
fn posterior_and_counts(c: usize, seed: u64) -> (Vec<f32>, Vec<u8>) {
    let mut rng = pvmap_core::rng::Rng::new(seed);
    let mut post = vec![-(c as f32).ln(); c];
    let mut lq = vec![0.0; c];
    for _ in 0..3 {
        let p: Vec<f32> = (0..c).map(|_| (rng.uniform() as f32).powi(4)).collect();
        let total: f32 = p.iter().sum::<f32>().max(1e-6);
        let p: Vec<f32> = p.iter().map(|v| v / total).collect();
        log_likelihood(&p, 0.05, &mut lq);
        update_full(&mut post, &lq);
    }
    let counts = if seed.is_multiple_of(5) {
        vec![0; c]
    } else {
        (0..c).map(|_| (rng.uniform() * 256.0) as u8).collect()
    };
    (post, counts)
}

/// The Full update from counts equals the reference (the counts' distribution, the floored
/// log-likelihood and `update_full`) to 1e-4 nat, for 1 to 41 classes, whole chunks of
/// eight, a tail, and all-zero counts.
#[test]
fn full_update_from_counts_equals_the_reference() {
    for c in 1..=41 {
        for seed in 0..6 {
            let (post, counts) = posterior_and_counts(c, seed * 131 + c as u64);
            let total: u32 = counts.iter().map(|&v| u32::from(v)).sum();
            let p: Vec<f32> = counts
                .iter()
                .map(|&v| {
                    if total == 0 {
                        1.0 / c as f32
                    } else {
                        f32::from(v) / total as f32
                    }
                })
                .collect();
            let mut expected = post.clone();
            let mut lq = vec![0.0; c];
            log_likelihood(&p, 0.1, &mut lq);
            update_full(&mut expected, &lq);
            let mut got = post.clone();
            update_full_counts(&mut got, &counts, 0.1);
            for (g, e) in got.iter().zip(&expected) {
                assert!((g - e).abs() < 1e-4, "{c} classes, seed {seed}: {g} vs {e}");
            }
        }
    }
}

/// The AVX2 Full kernel equals the portable one bit for bit (where this CPU has AVX2),
/// for 1 to 41 classes.
#[test]
fn full_kernels_agree_bit_for_bit() {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::simd::avx2_to_compare().is_none() {
            return;
        }
        for c in 1..=41 {
            for seed in 0..10 {
                let (post, counts) = posterior_and_counts(c, seed * 977 + c as u64);
                let mut portable = post.clone();
                update_full_counts_portable(&mut portable, &counts, 0.02);
                let mut vector = post.clone();
                #[allow(unsafe_code)]
                // SAFETY: AVX2 was detected above.
                unsafe {
                    update_full_counts_avx2(&mut vector, &counts, 0.02)
                };
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&portable), bits(&vector), "{c} classes, seed {seed}");
            }
        }
    }
}

/// The TopK update equals a brute-force reference (every class scored in f64, the k best
/// kept, the rest pooled) over runs of observations that mostly agree, so that voxels
/// mature and the untracked classes stop competing (the update then skips them): the
/// same labels, log-probabilities within two quantisation steps.
#[test]
fn topk_counts_equal_a_brute_force_reference() {
    let (c, k, floor) = (38usize, 4usize, 0.1f32);
    let mut rng = pvmap_core::rng::Rng::new(0x5EED_70BC);
    for run in 0..200 {
        let peak = (rng.uniform() * c as f64) as usize % c;
        let mut entries = vec![TopKEntry::default(); k];
        let mut residual = uniform_topk(k, c, &mut entries);
        for step in 0..12 {
            let label = if rng.uniform() < 0.8 {
                peak
            } else {
                (rng.uniform() * c as f64) as usize % c
            };
            let mut p = vec![0.3 / (c - 1) as f64; c];
            p[label] = 0.7;
            if run % 2 == 1 {
                p.iter_mut().for_each(|v| *v *= 0.5 + rng.uniform());
            }
            let sum: f64 = p.iter().sum();
            let counts: Vec<u8> = p.iter().map(|v| (v / sum * 255.0 + 0.5) as u8).collect();
            // Reference from the stored state.
            let untracked = (c - k) as f64;
            let each = f64::from(dequantise(residual)).exp() / untracked;
            let total: f64 = counts.iter().map(|&v| f64::from(v)).sum();
            let q = |j: usize| {
                (1.0 - f64::from(floor)) * f64::from(counts[j]) / total
                    + f64::from(floor) / c as f64
            };
            let mut mass: Vec<(f64, usize)> = (0..c)
                .map(|j| {
                    let prior = entries
                        .iter()
                        .find(|e| usize::from(e.label) == j)
                        .map_or(each, |e| f64::from(dequantise(e.log_prob)).exp());
                    (prior * q(j), j)
                })
                .collect();
            let z: f64 = mass.iter().map(|m| m.0).sum();
            mass.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            update_topk_counts(&mut entries, &mut residual, &counts, floor);
            let gap = mass[k - 1].0 / mass[k].0;
            for (e, m) in entries.iter().zip(&mass) {
                let expected = (m.0 / z).ln().max(f64::from(LOG_PROB_MIN));
                let got = f64::from(dequantise(e.log_prob));
                assert!(
                    (got - expected).abs() < 2.0 / f64::from(LOG_PROB_SCALE) + 1e-3,
                    "run {run} step {step}: {got} vs {expected}"
                );
                // Labels agree unless two classes are within rounding of each other.
                if gap > 1.01 {
                    assert_eq!(usize::from(e.label), m.1, "run {run} step {step}");
                }
            }
            let rest: f64 = mass[k..].iter().map(|m| m.0).sum::<f64>() / z;
            let got_rest = f64::from(dequantise(residual));
            // The residual is 1 − kept/total in f32 (floored at 1e-7): exact enough where
            // it is not tiny, and tiny where it is.
            if rest > 1e-5 {
                assert!(
                    (got_rest - rest.ln()).abs() < 0.01 + 3e-7 / rest,
                    "run {run} step {step}: residual {got_rest} vs {}",
                    rest.ln()
                );
            } else if rest < 1e-8 {
                assert!(got_rest < -13.0, "run {run} step {step}: {got_rest}");
            }
        }
    }
}

/// The TopK update on AVX2 (the vector selection of untracked candidates) gives the same
/// entries and residual as the portable search, bit for bit, over runs of observations
/// with flat tails, ties, zero counts and peaks, for k from 1 to 8 and up to 100 classes
/// (past 64 the vector path stands aside).
#[test]
fn topk_vector_selection_equals_the_search() {
    let Some(avx2) = crate::simd::avx2_to_compare() else {
        return;
    };
    let mut rng = pvmap_core::rng::Rng::new(0x70B_4A1);
    let mut below = |n: usize| (rng.uniform() * n as f64) as usize % n;
    for c in [2usize, 5, 8, 38, 63, 64, 65, 100] {
        for k in [1usize, 2, 4, 8].into_iter().filter(|&k| k < c) {
            let constants = TopKConstants::new(k, c, 0.1);
            for run in 0..60 {
                let mut a = vec![TopKEntry::default(); k];
                let mut ra = uniform_topk(k, c, &mut a);
                let mut b = a.clone();
                let mut rb = ra;
                let peak = below(c);
                for step in 0..10 {
                    let floor = [0u8, 1, 2, 3][below(4)];
                    let mut counts: Vec<u8> = (0..c)
                        .map(|_| {
                            if below(3) == 0 {
                                floor + below(3) as u8
                            } else {
                                floor
                            }
                        })
                        .collect();
                    if below(5) > 0 {
                        counts[peak] = 150 + below(100) as u8;
                    } else {
                        counts[below(c)] = below(256) as u8;
                    }
                    update_topk_counts_with(Portable, &mut a, &mut ra, &counts, constants);
                    update_topk_counts_with(avx2, &mut b, &mut rb, &counts, constants);
                    assert_eq!(a, b, "c {c} k {k} run {run} step {step}: {counts:?}");
                    assert_eq!(ra, rb, "c {c} k {k} run {run} step {step}");
                }
            }
        }
    }
}

/// The word-at-a-time count helpers equal plain loops over bytes: the sum over every
/// length up to 41 and past the 128-word flush of its 16-bit lanes (all 255s), and the
/// counts above each threshold (negative, fractional, every integer up to 255).
#[test]
fn count_helpers_equal_plain_loops() {
    let mut rng = pvmap_core::rng::Rng::new(0xC0_0075);
    for len in (0..=41).chain([1023, 1024, 1025, 4000]) {
        let counts: Vec<u8> = (0..len)
            .map(|i| {
                if len > 41 {
                    255
                } else if i % 3 == 0 {
                    (rng.uniform() * 256.0) as u8
                } else {
                    (rng.uniform() * 6.0) as u8
                }
            })
            .collect();
        let plain: u32 = counts.iter().map(|&c| u32::from(c)).sum();
        assert_eq!(count_sum(&counts), plain, "length {len}");
        if len > 41 {
            continue;
        }
        let thresholds = [-1.0f32, -0.5, 0.5, 2.5, 127.5, 254.5, 255.0, 300.0]
            .into_iter()
            .chain((0..=255).map(|t| t as f32));
        for t in thresholds {
            let mut seen = Vec::new();
            u8::for_each_above(&counts, t, |j, v| seen.push((j, v)));
            let expected: Vec<(usize, u8)> = counts
                .iter()
                .copied()
                .enumerate()
                .filter(|&(_, v)| f32::from(v) > t)
                .collect();
            assert_eq!(seen, expected, "length {len}, threshold {t}");
        }
    }
}

/// The fast ln and exp agree with the standard library over the ranges fusion uses.
#[test]
fn fast_math_accuracy() {
    let mut x = 1e-6f32;
    while x < 1e3 {
        assert!(
            (fast_ln(x) - x.ln()).abs() < 1e-4,
            "ln {x}: {} vs {}",
            fast_ln(x),
            x.ln()
        );
        x *= 1.013;
    }
    let mut y = -87.0f32;
    while y <= 0.0 {
        let rel = (fast_exp(y) - y.exp()).abs() / y.exp();
        assert!(rel < 5e-5, "exp {y}: {} vs {}", fast_exp(y), y.exp());
        y += 0.0173;
    }
}

/// No class reaches zero, however many contrary observations arrive.
#[test]
fn floor_keeps_every_class_alive() {
    let mut post = vec![-(3f32).ln(); 3];
    let mut lq = vec![0.0; 3];
    for _ in 0..10_000 {
        log_likelihood(&[1.0, 0.0, 0.0], 1e-3, &mut lq);
        update_full(&mut post, &lq);
    }
    assert!(post.iter().all(|l| l.is_finite() && *l >= LOG_PROB_MIN));
    assert!(post[0] > -1e-3);
}
