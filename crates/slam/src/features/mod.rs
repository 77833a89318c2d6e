//! ORB features: FAST-9 corners on an image pyramid, spread over the image by a grid, with
//! intensity-centroid orientation and steered binary (rBRIEF-style) 256-bit descriptors.
//!
//! The default extractor, [`OrbExtractor`], is pure Rust and single-threaded (tracking runs on
//! one core). With the `opencv` cargo feature, `opencv_orb::OpencvOrb` wraps OpenCV's
//! ORB behind the same [`FeatureExtractor`] trait.
//!
//! Conventions: keypoint coordinates are pixel centres of the full-resolution image (`(0, 0)`
//! is the centre of the top-left pixel); `octave` is the pyramid level (level `l` is the image
//! scaled by `1 / scale_factor^l`); angles are radians, measured from +x towards +y (image
//! down), in `[0, 2π)`.
//!
//! What differs from OpenCV's ORB, on purpose: corners are ranked by the FAST score (as
//! ORB-SLAM does) rather than the Harris score; the test-pair pattern is sampled once from a
//! frozen seeded generator (isotropic Gaussian, σ = 31/5, inside a disc of radius 13, as in
//! BRIEF's G II) instead of OpenCV's learned table, so descriptors are not interchangeable with
//! OpenCV's; orientation is binned to 12° (30 pre-rotated patterns, as in the ORB paper).

/// A 256-bit binary descriptor.
pub type Descriptor = [u64; 4];

/// Hamming distance between two descriptors.
#[inline]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

/// One detected corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column of the full-resolution image, pixels.
    pub x: f32,
    /// Row of the full-resolution image, pixels.
    pub y: f32,
    /// Pyramid level it was found on.
    pub octave: u8,
    /// Orientation, radians in `[0, 2π)`.
    pub angle_rad: f32,
    /// FAST score (higher is stronger).
    pub response: f32,
}

pub use pvmap_core::GreyImage;

/// Bilinear resize of `image` to `width × height` (pixel centres aligned, as OpenCV's
/// INTER_LINEAR).
pub fn resized(image: &GreyImage, width: usize, height: usize) -> GreyImage {
    let (src_w, src_h) = (image.width() as usize, image.height() as usize);
    let src = image.as_slice();
    let mut out = GreyImage::filled(width as u32, height as u32, 0);
    if src_w == 0 || src_h == 0 || width == 0 || height == 0 {
        return out;
    }
    let data = out.as_mut_slice();
    let sx = src_w as f32 / width as f32;
    let sy = src_h as f32 / height as f32;
    // Per-column source index and 8-bit weight.
    let cols: Vec<(usize, u32)> = (0..width)
        .map(|x| {
            let fx = ((x as f32 + 0.5) * sx - 0.5).max(0.0);
            let x0 = (fx as usize).min(src_w - 1);
            let w = ((fx - x0 as f32) * 256.0) as u32;
            (x0, w.min(256))
        })
        .collect();
    for y in 0..height {
        let fy = ((y as f32 + 0.5) * sy - 0.5).max(0.0);
        let y0 = (fy as usize).min(src_h - 1);
        let y1 = (y0 + 1).min(src_h - 1);
        let wy = ((fy - y0 as f32) * 256.0) as u32;
        let r0 = &src[y0 * src_w..(y0 + 1) * src_w];
        let r1 = &src[y1 * src_w..(y1 + 1) * src_w];
        let out = &mut data[y * width..(y + 1) * width];
        for (o, &(x0, wx)) in out.iter_mut().zip(&cols) {
            let x1 = (x0 + 1).min(src_w - 1);
            let top = u32::from(r0[x0]) * (256 - wx) + u32::from(r0[x1]) * wx;
            let bottom = u32::from(r1[x0]) * (256 - wx) + u32::from(r1[x1]) * wx;
            *o = ((top * (256 - wy) + bottom * wy + (1 << 15)) >> 16) as u8;
        }
    }
    out
}

/// Gaussian blur, 7×7 separable, σ = 2 (8-bit fixed-point weights summing to 256, so
/// every sum fits a u16 and the passes vectorise), borders clamped.
fn blurred_into(image: &GreyImage, tmp: &mut Vec<u8>, out: &mut Vec<u8>) {
    const K: [u16; 7] = [18, 34, 49, 54, 49, 34, 18];
    let (w, h) = (image.width() as usize, image.height() as usize);
    let src = image.as_slice();
    tmp.clear();
    tmp.resize(w * h, 0);
    out.clear();
    out.resize(w * h, 0);
    if w == 0 || h == 0 {
        return;
    }
    let mut padded = vec![0u8; w + 6];
    let mut acc = vec![0u16; w];
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        padded[3..3 + w].copy_from_slice(row);
        for k in 0..3 {
            padded[k] = row[0];
            padded[w + 3 + k] = row[w - 1];
        }
        acc.iter_mut().for_each(|a| *a = 128);
        for (k, &kw) in K.iter().enumerate() {
            for (a, &v) in acc.iter_mut().zip(&padded[k..k + w]) {
                *a += kw * u16::from(v);
            }
        }
        for (t, &a) in tmp[y * w..(y + 1) * w].iter_mut().zip(&acc) {
            *t = (a >> 8) as u8;
        }
    }
    for y in 0..h {
        acc.iter_mut().for_each(|a| *a = 128);
        for (k, &kw) in K.iter().enumerate() {
            let yy = (y + k).saturating_sub(3).min(h - 1);
            for (a, &v) in acc.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                *a += kw * u16::from(v);
            }
        }
        for (o, &a) in out[y * w..(y + 1) * w].iter_mut().zip(&acc) {
            *o = (a >> 8) as u8;
        }
    }
}

/// Extracts keypoints and descriptors from a greyscale image.
pub trait FeatureExtractor: Send {
    /// Keypoints and their descriptors (same length, same order).
    fn extract(&mut self, image: &GreyImage) -> (Vec<Keypoint>, Vec<Descriptor>);

    /// The pyramid's scale factor (to turn an octave into a scale).
    fn scale_factor(&self) -> f32;
}

mod fast;
mod grid;
mod lift;
mod orb;

pub use grid::FeatureGrid;
pub use lift::{DepthRange, FrameFeatures, RollingShutter};
pub use orb::{OrbConfig, OrbExtractor};

#[cfg(test)]
mod tests {
    use super::fast::{arc9_max_min, has_arc9};
    use pvmap_core::rng::Rng;
    use pvmap_core::PinholeCamera;

    /// A camera yawing at 1 rad/s with a 30 ms readout: the middle row is read at the frame
    /// time and does not move; the top row was read 15 ms early, so a pixel on the optical
    /// axis's column moves by fx·tan(−0.015) exactly (a rotation about y keeps x/z = tan θ).
    #[test]
    fn rolling_shutter_moves_rows_by_the_rotation_during_readout() {
        let camera = PinholeCamera::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap();
        let shutter = RollingShutter {
            readout_s: 0.03,
            angular_velocity_rad_s: nalgebra::Vector3::new(0.0, 1.0, 0.0),
        };
        let (u, v) = shutter.to_frame_time(&camera, 100.0, 240.0);
        assert!(
            (u - 100.0).abs() < 1e-4 && (v - 240.0).abs() < 1e-4,
            "{u} {v}"
        );
        let (u, _) = shutter.to_frame_time(&camera, 320.0, 0.0);
        let expected = 320.0 + 500.0 * (-0.015f64).tan();
        assert!((f64::from(u) - expected).abs() < 1e-3, "{u} vs {expected}");
        let still = RollingShutter {
            angular_velocity_rad_s: nalgebra::Vector3::zeros(),
            ..shutter
        };
        assert_eq!(still.to_frame_time(&camera, 17.0, 3.0), (17.0, 3.0));
    }

    use super::*;

    /// A deterministic textured test image: smoothed random blocks.
    fn texture(width: usize, height: usize, seed: u64) -> GreyImage {
        let mut rng = Rng::new(seed);
        let block = 6;
        let bw = width / block + 2;
        let bh = height / block + 2;
        let values: Vec<u8> = (0..bw * bh)
            .map(|_| (rng.uniform() * 255.0) as u8)
            .collect();
        let data = (0..width * height)
            .map(|i| values[(i / width / block) * bw + (i % width) / block])
            .collect();
        GreyImage::from_vec(width as u32, height as u32, data).unwrap()
    }

    /// A single bright square on black: FAST fires at its four corners (within the 2 px a
    /// segment test localises a right-angle corner to) and nowhere else.
    #[test]
    fn fast_finds_the_corners_of_a_square() {
        let (w, h) = (80, 80);
        let mut data = vec![10u8; w * h];
        for y in 30..50 {
            for x in 30..50 {
                data[y * w + x] = 200;
            }
        }
        let img = GreyImage::from_vec(w as u32, h as u32, data).unwrap();
        let mut orb = OrbExtractor::new(OrbConfig {
            levels: 1,
            features: 50,
            ..OrbConfig::default()
        });
        let corners = orb.detect_level(&img, 50);
        assert_eq!(corners.len(), 4, "{corners:?}");
        for &(x, y, _) in &corners {
            let near = |a: usize, b: usize| a.abs_diff(b) <= 2;
            assert!(
                (near(x, 30) || near(x, 49)) && (near(y, 30) || near(y, 49)),
                "{x},{y}"
            );
        }
    }

    /// The sliding-minimum score equals the direct max-over-arcs of min-over-arc.
    #[test]
    fn arc_score_matches_brute_force() {
        let mut rng = Rng::new(17);
        for _ in 0..2000 {
            let r: [i16; 16] = std::array::from_fn(|_| (rng.below(511) as i16) - 255);
            let direct = (0..16)
                .map(|s| (0..9).map(|q| r[(s + q) % 16]).min().unwrap())
                .max()
                .unwrap();
            assert_eq!(arc9_max_min(&r), direct);
        }
    }

    /// The arc test agrees with a direct count of the longest circular run.
    #[test]
    fn arc9_matches_brute_force() {
        for mask in 0u32..(1 << 16) {
            let mut longest = 0;
            for start in 0..16 {
                let mut run = 0;
                while run < 16 && mask & (1 << ((start + run) % 16)) != 0 {
                    run += 1;
                }
                longest = longest.max(run);
            }
            assert_eq!(has_arc9(mask), longest >= 9, "{mask:016b}");
        }
    }

    /// On a rich texture the extractor returns close to the requested count, spread over the
    /// image (every quarter holds at least a tenth), deterministically.
    #[test]
    fn count_and_spread() {
        let img = texture(640, 480, 3);
        let mut orb = OrbExtractor::default();
        let (kps, descs) = orb.extract(&img);
        assert_eq!(kps.len(), descs.len());
        assert!(kps.len() >= 900 && kps.len() <= 1000, "{}", kps.len());
        for (qx, qy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let n = kps
                .iter()
                .filter(|k| (k.x >= 320.0) as i32 == qx && (k.y >= 240.0) as i32 == qy)
                .count();
            assert!(n >= kps.len() / 10, "quarter {qx},{qy}: {n}");
        }
        assert!(kps.iter().any(|k| k.octave >= 4));
        let (again, _) = orb.extract(&img);
        assert_eq!(again, kps);
    }

    /// Descriptors survive a 90° rotation of the image: most keypoints of the rotated image
    /// match the keypoint at the rotated position with a small Hamming distance.
    #[test]
    fn descriptors_are_rotation_invariant() {
        let img = texture(320, 320, 9);
        let n = img.width() as usize;
        // Rotate 90° clockwise: (x, y) → (n − 1 − y, x).
        let mut rot = vec![0u8; n * n];
        for y in 0..n {
            for x in 0..n {
                rot[x * n + (n - 1 - y)] = img.as_slice()[y * n + x];
            }
        }
        let rotated = GreyImage::from_vec(n as u32, n as u32, rot).unwrap();
        let mut orb = OrbExtractor::new(OrbConfig {
            levels: 1,
            features: 3000,
            ..OrbConfig::default()
        });
        let (ka, da) = orb.extract(&img);
        let (kb, db) = orb.extract(&rotated);
        let mut checked = 0;
        let mut good = 0;
        for (k, d) in ka.iter().zip(&da) {
            let (tx, ty) = (n as f32 - 1.0 - k.y, k.x);
            if let Some(j) = kb
                .iter()
                .position(|q| (q.x - tx).abs() < 0.5 && (q.y - ty).abs() < 0.5)
            {
                checked += 1;
                if hamming(d, &db[j]) <= 40 {
                    good += 1;
                }
            }
        }
        assert!(checked >= 100, "{checked}");
        assert!(good * 10 >= checked * 8, "{good} of {checked}");
    }

    /// The grid returns exactly the keypoints a linear scan finds in the square.
    #[test]
    fn grid_matches_linear_scan() {
        let mut rng = Rng::new(5);
        let kps: Vec<Keypoint> = (0..500)
            .map(|_| Keypoint {
                x: rng.range(0.0, 640.0) as f32,
                y: rng.range(0.0, 480.0) as f32,
                octave: 0,
                angle_rad: 0.0,
                response: 1.0,
            })
            .collect();
        let grid = FeatureGrid::new(&kps, 640, 480);
        for _ in 0..50 {
            let (x, y, r) = (
                rng.range(-20.0, 660.0) as f32,
                rng.range(-20.0, 500.0) as f32,
                rng.range(1.0, 60.0) as f32,
            );
            let mut got = Vec::new();
            grid.for_each_near(x, y, r, |i| {
                if (kps[i].x - x).abs() <= r && (kps[i].y - y).abs() <= r {
                    got.push(i)
                }
            });
            got.sort_unstable();
            let want: Vec<usize> = (0..kps.len())
                .filter(|&i| (kps[i].x - x).abs() <= r && (kps[i].y - y).abs() <= r)
                .collect();
            assert_eq!(got, want);
        }
    }
}
