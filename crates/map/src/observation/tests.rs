//! Tests of the observation: the grid, the band scan against a plain loop, the AVX2 row keys.

#[cfg(target_arch = "x86_64")]
use super::row_keys::{row_keys_avx2, KeyRange};
use super::*;

/// The real 7-Scenes kitchen sequence in `../shared/data` (absent on some machines).
fn kitchen() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/rgbd/7scenes_redkitchen_300")
}

/// Seeded random class distributions, `pixels × classes`.
fn random_probabilities(pixels: usize, classes: usize, seed: u64) -> Vec<f32> {
    let mut rng = pvmap_core::rng::Rng::new(seed);
    let mut probs = Vec::with_capacity(pixels * classes);
    for _ in 0..pixels {
        let row: Vec<f32> = (0..classes).map(|_| rng.range(0.01, 1.01) as f32).collect();
        let total: f32 = row.iter().sum();
        probs.extend(row.iter().map(|p| p / total));
    }
    probs
}

/// Asserts that `observe` (2 cm cells, 0.1–4 m) agrees with a plain aggregation (one hash
/// map over every pixel in scan order, f64 sums) at each stride: the same cells in the same
/// order with the same pixels and colours, points and distributions to rounding. Returns the
/// most pixels any cell holds.
fn assert_matches_plain_aggregation(
    frame: &RgbdFrame,
    camera: &PinholeCamera,
    probabilities: &ProbabilityImage,
    strides: &[usize],
) -> u32 {
    use std::collections::HashMap as StdMap;
    let (wu, hu) = (frame.width() as usize, frame.height() as usize);
    let classes = probabilities.classes();
    let (depth, rgb, probs) = (
        frame.depth_m.as_slice(),
        frame.rgb.as_slice(),
        probabilities.as_slice(),
    );
    let (ray_x, ray_y) = camera.ray_tables();
    let mut most = 0;
    for &stride in strides {
        let obs = observe(frame, camera, probabilities, 0.02, 0.1, 4.0, stride).unwrap();
        let mut index: StdMap<[i32; 3], usize> = StdMap::new();
        // (Σ point, Σ colour, pixels, Σ probabilities) of each cell.
        type Sums = ([f64; 3], [u32; 3], u32, Vec<f64>);
        let mut cells: Vec<Sums> = Vec::new();
        for v in (0..hu).step_by(stride) {
            for u in (0..wu).step_by(stride) {
                let i = v * wu + u;
                let d = depth[i];
                if !(0.1..=4.0).contains(&d) {
                    continue;
                }
                let p = [ray_x[u] * d, ray_y[v] * d, d];
                let key = p.map(|x| (x * (1.0f32 / 0.02)).floor() as i32);
                let c = *index.entry(key).or_insert_with(|| {
                    cells.push(([0.0; 3], [0; 3], 0, vec![0.0; classes]));
                    cells.len() - 1
                });
                let cell = &mut cells[c];
                for k in 0..3 {
                    cell.0[k] += f64::from(p[k]);
                    cell.1[k] += u32::from(rgb[i][k]);
                }
                cell.2 += 1;
                for (a, &q) in cell
                    .3
                    .iter_mut()
                    .zip(&probs[i * classes..(i + 1) * classes])
                {
                    *a += f64::from(q);
                }
            }
        }
        assert_eq!(obs.len(), cells.len(), "stride {stride}");
        for (c, (sum_point, sum_color, pixels, sum_probs)) in cells.iter().enumerate() {
            assert_eq!(obs.pixels[c], *pixels, "cell {c}");
            most = most.max(*pixels);
            let n = f64::from(*pixels);
            for k in 0..3 {
                let mean = sum_point[k] / n;
                assert!(
                    (f64::from(obs.points_in_camera[c][k]) - mean).abs() < 2e-4,
                    "cell {c}"
                );
                let color = (f64::from(sum_color[k]) / n + 0.5) as u8;
                assert!(obs.colors[c][k].abs_diff(color) <= 1, "cell {c}");
            }
            let total: f64 = sum_probs.iter().sum();
            for (j, q) in sum_probs.iter().enumerate() {
                let expected = q / total * 255.0;
                let got = f64::from(obs.probabilities[c * classes + j]);
                assert!((got - expected).abs() <= 0.5 + 1e-3, "cell {c} class {j}");
            }
        }
    }
    most
}

/// `observe` agrees with a plain aggregation on a floor seen from 0.15 m to 3.5 m with
/// noisy depth, holes and random probabilities, at strides 1 and 3. Near the camera a 2 cm
/// cell spans up to 70 rows, so cells straddle several bands.
#[test]
fn observe_equals_a_plain_aggregation() {
    use pvmap_core::{CameraPreset, DepthImage, RgbImage};
    let camera = CameraPreset::PrimeSense.camera();
    let (w, h) = (camera.width, camera.height);
    let (wu, hu) = (w as usize, h as usize);
    let mut rng = pvmap_core::rng::Rng::new(0x2545_F491_4F6C_DD1D);
    let mut next = || rng.uniform() as f32;
    let mut depth = Vec::with_capacity(wu * hu);
    let mut rgb = Vec::with_capacity(wu * hu);
    for v in 0..hu {
        for u in 0..wu {
            let base = 0.15 + 3.35 * (v as f32 / hu as f32).powi(2) + 0.2 * u as f32 / wu as f32;
            let r = next();
            depth.push(if r < 0.03 {
                0.0
            } else {
                base * (1.0 + 0.01 * (next() - 0.5))
            });
            rgb.push([(u % 256) as u8, (v % 256) as u8, (r * 255.0) as u8]);
        }
    }
    let frame = RgbdFrame::new(
        0.0,
        RgbImage::from_vec(w, h, rgb).unwrap(),
        DepthImage::from_vec(w, h, depth).unwrap(),
    )
    .unwrap();
    let probabilities =
        ProbabilityImage::new(w, h, 5, random_probabilities(wu * hu, 5, 7)).unwrap();
    let most = assert_matches_plain_aggregation(&frame, &camera, &probabilities, &[1, 3]);
    assert!(most > 200, "some cells span many rows: {most}");
}

/// The same on real Kinect frames: three frames of the 7-Scenes kitchen in
/// `../shared/data` (skipped where it is absent), with seeded random 38-class
/// probabilities, at strides 1 and 2.
#[test]
fn observe_equals_a_plain_aggregation_on_real_frames() {
    use pvmap_core::{Sequence, SequenceOptions};
    let root = kitchen();
    if !root.exists() {
        eprintln!("skipping: {} is not present", root.display());
        return;
    }
    let seq = Sequence::open(&root, &SequenceOptions::default()).unwrap();
    for i in [0, 150, 299] {
        let frame = seq.load_frame(i).unwrap();
        let (w, h) = (frame.width(), frame.height());
        let probs = random_probabilities((w * h) as usize, 38, i as u64 + 11);
        let probabilities = ProbabilityImage::new(w, h, 38, probs).unwrap();
        let most = assert_matches_plain_aggregation(&frame, seq.camera(), &probabilities, &[1, 2]);
        assert!(
            most > 10,
            "frame {i}: cells aggregate several pixels ({most})"
        );
    }
}

/// Probabilities at a segmenter's own resolution (160×120 and 160×128 for a 640×480
/// Kinect frame of the 7-Scenes kitchen, where present, else a synthetic floor) give
/// exactly the observation of their nearest-neighbour resize to the frame, and so do larger
/// ones (513×513, the ADE20K model's); empty probabilities are refused.
#[test]
fn native_resolution_equals_its_nearest_upsampling() {
    use pvmap_core::{CameraPreset, DepthImage, RgbImage, Sequence, SequenceOptions};
    let root = kitchen();
    let (frame, camera) = if root.exists() {
        let seq = Sequence::open(&root, &SequenceOptions::default()).unwrap();
        (seq.load_frame(40).unwrap(), *seq.camera())
    } else {
        let camera = CameraPreset::PrimeSense.camera();
        let (w, h) = (camera.width, camera.height);
        let depth = (0..w * h)
            .map(|i| 0.5 + 2.5 * (i / w) as f32 / h as f32)
            .collect();
        let frame = RgbdFrame::new(
            0.0,
            RgbImage::filled(w, h, [90, 120, 30]),
            DepthImage::from_vec(w, h, depth).unwrap(),
        )
        .unwrap();
        (frame, camera)
    };
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let classes = 6;
    for (pw, ph) in [(160usize, 120usize), (160, 128), (513, 513)] {
        let low = random_probabilities(pw * ph, classes, (pw + ph) as u64);
        let low = ProbabilityImage::new(pw as u32, ph as u32, classes, low).unwrap();
        // The frame-size image a segmenter would have made by Pillow's nearest resize.
        let up = low.resized_nearest(w as u32, h as u32).unwrap();
        for stride in [1, 2] {
            let a = observe(&frame, &camera, &low, 0.02, 0.1, 4.0, stride).unwrap();
            let b = observe(&frame, &camera, &up, 0.02, 0.1, 4.0, stride).unwrap();
            assert!(a.len() > 1000, "{} cells", a.len());
            assert_eq!(a, b, "{pw}x{ph}, stride {stride}");
        }
    }
    let empty = ProbabilityImage::uniform(0, h as u32, classes).unwrap();
    let err = observe(&frame, &camera, &empty, 0.02, 0.1, 4.0, 1).unwrap_err();
    assert!(err.to_string().contains("empty"), "{err}");
}

/// Cells too small for the depth (more than 2²⁰ cells from the optical axis) are refused
/// with an error naming the pixel and the remedy, not folded onto other cells.
#[test]
fn cells_too_small_for_the_depth_are_refused() {
    use pvmap_core::{CameraPreset, DepthImage, RgbImage};
    let camera = CameraPreset::PrimeSense.camera().scaled_to(64, 48).unwrap();
    let frame = RgbdFrame::new(
        0.0,
        RgbImage::filled(64, 48, [0; 3]),
        DepthImage::filled(64, 48, 1.5),
    )
    .unwrap();
    let probabilities = ProbabilityImage::uniform(64, 48, 3).unwrap();
    let err = observe(&frame, &camera, &probabilities, 1e-6, 0.1, 4.0, 1).unwrap_err();
    let message = err.to_string();
    assert!(message.contains("pixel (0, 0) at depth 1.5 m"), "{message}");
    assert!(
        message.contains("lower max_depth_m or use larger voxels"),
        "{message}"
    );
    // The same frame at 1 mm cells is fine: 1.5 m is far inside the 1000 m reach.
    let obs = observe(&frame, &camera, &probabilities, 1e-3, 0.1, 4.0, 1).unwrap();
    assert!(!obs.is_empty());
}

/// The AVX2 row keys equal the portable ones (where this CPU has AVX2) on a row with NaN,
/// ±∞, zero, negative depths, depths at and beyond the range limits, and ordinary ones;
/// a valid depth beyond `limit_m` is flagged.
#[test]
fn avx2_row_keys_equal_the_portable_ones() {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::simd::avx2_to_compare().is_none() {
            return;
        }
        let special = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            0.0,
            -1.0,
            0.1,
            0.099_999,
            4.0,
            4.000_001,
            3.999,
        ];
        let mut rng = pvmap_core::rng::Rng::new(77);
        let row: Vec<f32> = (0..203)
            .map(|i| match i % 4 {
                0 => special[(i / 4) % special.len()],
                _ => rng.range(0.05, 4.5) as f32,
            })
            .collect();
        let ray_x: Vec<f32> = (0..203).map(|i| (i as f32 - 101.5) / 525.0).collect();
        let range = |limit_m: f32| KeyRange {
            ray_y: -0.31,
            inv_cell: 50.0,
            min_depth_m: 0.1,
            max_depth_m: 4.0,
            limit_m,
        };
        for limit_m in [1000.0, 3.5] {
            let r = range(limit_m);
            let mut keys = vec![0u64; row.len()];
            #[allow(unsafe_code)]
            // SAFETY: AVX2 was detected above.
            let (done, far) = unsafe { row_keys_avx2(&mut keys, &row, &ray_x, r) };
            assert_eq!(done, 200);
            let mut expected_far = 0;
            for i in 0..done {
                let d = row[i];
                let valid = is_valid_depth(d) && d >= r.min_depth_m && d <= r.max_depth_m;
                let packed = table::pack_floor([
                    ray_x[i] * d * r.inv_cell,
                    r.ray_y * d * r.inv_cell,
                    d * r.inv_cell,
                ]);
                let expected = if valid { packed } else { INVALID };
                assert_eq!(keys[i], expected, "pixel {i}, depth {d}");
                expected_far |= u32::from(valid && d > limit_m);
            }
            assert_eq!(far, expected_far, "limit {limit_m}");
            assert_eq!(far, u32::from(limit_m < 4.0));
        }
    }
}

/// `round_u8` equals `(x + 0.5) as u8` (round half up, saturating) on a fine sweep over
/// and beyond `[0, 255]`, ties included.
#[test]
fn round_u8_rounds_half_up() {
    let mut x = -3.0f32;
    while x < 260.0 {
        for v in [x, x.floor() + 0.5] {
            assert_eq!(round_u8(v), (v + 0.5).clamp(0.0, 255.0) as u8, "{v}");
        }
        x += 0.0137;
    }
}

/// `grid_point` equals rounding with `f32::round` on a sweep of values (both signs, halves,
/// the limits of the sensor range), and is idempotent.
#[test]
fn grid_point_is_round() {
    let mut v = -12.0f32;
    while v < 12.0 {
        for x in [
            v,
            v + 0.5 / POINT_STEPS_PER_M,
            -(v + 0.5 / POINT_STEPS_PER_M),
        ] {
            let expected = (x * POINT_STEPS_PER_M).round() / POINT_STEPS_PER_M;
            assert_eq!(grid_point(x), expected, "{x}");
            assert_eq!(grid_point(grid_point(x)), grid_point(x));
        }
        v += 0.000_731;
    }
}
