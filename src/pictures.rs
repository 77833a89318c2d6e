//! PNG pictures of a run, drawn straight into pixel buffers (no fonts; the report says what
//! each shows): the trajectory from above with its error coloured, the semantic map rendered
//! from a virtual camera, and a row-normalised confusion matrix.

use std::path::Path;

use nalgebra::{Point3, Vector3};
use pvmap_core::{LabelImage, RgbImage, Trajectory};
use pvmap_map::SemanticVoxelMap;
use pvmap_semantics::{ConfusionMatrix, LabelSet};

/// Errors writing a picture.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct PictureError {
    /// The file.
    pub path: String,
    /// What went wrong.
    pub message: String,
}

fn save(img: &image::RgbImage, path: &Path) -> Result<(), PictureError> {
    img.save(path).map_err(|e| PictureError {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

fn put(img: &mut image::RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, image::Rgb(c));
    }
}

fn line(img: &mut image::RgbImage, a: (f64, f64), b: (f64, f64), c: [u8; 3], thick: i64) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        for dy in -thick / 2..=thick / 2 {
            for dx in -thick / 2..=thick / 2 {
                put(img, x.round() as i64 + dx, y.round() as i64 + dy, c);
            }
        }
    }
}

/// Green (0) to red (1).
fn ramp(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    [(255.0 * t) as u8, (200.0 * (1.0 - t)) as u8, 40]
}

/// The two world axes orthogonal to `up` that the picture's x and y show.
fn ground_axes(up: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if up.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let a = up.cross(&helper).normalize();
    let b = up.cross(&a).normalize();
    (a, b)
}

/// The trajectory seen from above (`up` is the world's up): ground truth in grey, the estimate
/// (positions, in the ground truth's frame when there is one) coloured by its error, green at 0
/// to red at the largest; `errors`, when given, holds one error per estimated position.
pub fn trajectory_top_view(
    estimate: &[Point3<f64>],
    errors: Option<&[f64]>,
    ground_truth: Option<&Trajectory>,
    up: &Vector3<f64>,
    path: &Path,
) -> Result<(), PictureError> {
    let size = 800u32;
    let mut img = image::RgbImage::from_pixel(size, size, image::Rgb([255, 255, 255]));
    let (ax, ay) = ground_axes(up);
    let project = |p: &Vector3<f64>| (p.dot(&ax), p.dot(&ay));
    let gt_positions: Vec<Vector3<f64>> = ground_truth
        .map(|g| {
            g.poses()
                .iter()
                .map(|p| p.world_from_camera.translation.vector)
                .collect()
        })
        .unwrap_or_default();
    let mut all: Vec<(f64, f64)> = estimate.iter().map(|p| project(&p.coords)).collect();
    all.extend(gt_positions.iter().map(project));
    if all.is_empty() {
        return save(&img, path);
    }
    let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
    for &(x, y) in &all {
        lo = (lo.0.min(x), lo.1.min(y));
        hi = (hi.0.max(x), hi.1.max(y));
    }
    let span = (hi.0 - lo.0).max(hi.1 - lo.1).max(1e-3);
    let margin = 40.0;
    let scale = (f64::from(size) - 2.0 * margin) / span;
    let to_px = |(x, y): (f64, f64)| (margin + (x - lo.0) * scale, margin + (hi.1 - y) * scale);
    for w in gt_positions.windows(2) {
        line(
            &mut img,
            to_px(project(&w[0])),
            to_px(project(&w[1])),
            [150, 150, 150],
            3,
        );
    }
    let max_error = errors
        .map(|e| e.iter().copied().fold(0.0f64, f64::max))
        .unwrap_or(0.0)
        .max(0.01);
    for (i, w) in estimate.windows(2).enumerate() {
        let a = to_px(project(&w[0].coords));
        let b = to_px(project(&w[1].coords));
        let c = errors
            .and_then(|e| e.get(i))
            .map_or([30, 60, 200], |&e| ramp(e / max_error));
        line(&mut img, a, b, c, 2);
    }
    // A 1 m scale bar, bottom left.
    let y = f64::from(size) - 15.0;
    line(&mut img, (margin, y), (margin + scale, y), [0, 0, 0], 3);
    save(&img, path)
}

/// The map's voxels in their label colours, seen from a virtual camera above and behind the
/// map's centre looking down at 40°, with a z-buffer and depth shading.
pub fn render_map(
    map: &SemanticVoxelMap,
    labels: &LabelSet,
    up: &Vector3<f64>,
    forward_hint: &Vector3<f64>,
    path: &Path,
) -> Result<(), PictureError> {
    let (w, h) = (1024u32, 768u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([245, 245, 245]));
    let voxels = map.voxels();
    if voxels.is_empty() {
        return save(&img, path);
    }
    let n = voxels.len() as f64;
    let centre = voxels
        .iter()
        .fold(Vector3::zeros(), |s, v| s + v.position.coords.cast::<f64>())
        / n;
    let extent = voxels
        .iter()
        .map(|v| (v.position.coords.cast::<f64>() - centre).norm())
        .fold(0.0f64, f64::max)
        .max(0.5);
    let up = up.normalize();
    let mut fwd = forward_hint - up * forward_hint.dot(&up);
    if fwd.norm() < 1e-6 {
        fwd = ground_axes(&up).0;
    }
    let fwd = fwd.normalize();
    let eye = centre - fwd * (1.1 * extent) + up * (0.95 * extent);
    let z_axis = (centre - eye).normalize();
    let x_axis = z_axis.cross(&up).normalize();
    let y_axis = z_axis.cross(&x_axis);
    let f = 0.75 * f64::from(w);
    let voxel = f64::from(map.config().voxel_size_m);
    let mut depth = vec![f64::MAX; (w * h) as usize];
    let (mut zmin, mut zmax) = (f64::MAX, 0.0f64);
    let mut splats = Vec::with_capacity(voxels.len());
    for v in &voxels {
        let d = v.position.coords.cast::<f64>() - eye;
        let p = Point3::new(d.dot(&x_axis), d.dot(&y_axis), d.dot(&z_axis));
        if p.z <= 0.05 {
            continue;
        }
        zmin = zmin.min(p.z);
        zmax = zmax.max(p.z);
        splats.push((p, v.label));
    }
    for (p, label) in &splats {
        let u = f * p.x / p.z + f64::from(w) / 2.0;
        let vv = f * p.y / p.z + f64::from(h) / 2.0;
        let r = ((f * voxel / p.z) * 0.75).ceil().max(1.0) as i64;
        let base = labels.class(*label).map_or([128, 128, 128], |c| c.color);
        let shade = 1.0 - 0.45 * ((p.z - zmin) / (zmax - zmin).max(1e-6));
        let c = base.map(|x| (f64::from(x) * shade) as u8);
        for dy in -r..=r {
            for dx in -r..=r {
                let (x, y) = (u.round() as i64 + dx, vv.round() as i64 + dy);
                if x < 0 || y < 0 || x >= i64::from(w) || y >= i64::from(h) {
                    continue;
                }
                let i = (y as u32 * w + x as u32) as usize;
                if p.z < depth[i] {
                    depth[i] = p.z;
                    img.put_pixel(x as u32, y as u32, image::Rgb(c));
                }
            }
        }
    }
    save(&img, path)
}

/// The confusion matrix, rows (truth) normalised, over the classes present in truth or
/// prediction: white 0 → dark blue 1, 16 px a cell; the class order is the label set's.
pub fn confusion_picture(
    confusion: &ConfusionMatrix,
    path: &Path,
) -> Result<Vec<u16>, PictureError> {
    let k = confusion.classes();
    let present: Vec<u16> = (0..k as u16)
        .filter(|&c| (0..k as u16).any(|o| confusion.count(c, o) > 0 || confusion.count(o, c) > 0))
        .collect();
    let cell = 16u32;
    let side = (present.len() as u32 * cell).max(cell);
    let mut img = image::RgbImage::from_pixel(side, side, image::Rgb([255, 255, 255]));
    for (r, &t) in present.iter().enumerate() {
        let total: u64 = present.iter().map(|&p| confusion.count(t, p)).sum();
        for (c, &p) in present.iter().enumerate() {
            let v = if total > 0 {
                confusion.count(t, p) as f64 / total as f64
            } else {
                0.0
            };
            let col = [
                (255.0 * (1.0 - v)) as u8,
                (255.0 * (1.0 - 0.8 * v)) as u8,
                (255.0 * (1.0 - 0.4 * v)) as u8,
            ];
            for y in 0..cell - 1 {
                for x in 0..cell - 1 {
                    img.put_pixel(c as u32 * cell + x, r as u32 * cell + y, image::Rgb(col));
                }
            }
        }
    }
    save(&img, path)?;
    Ok(present)
}

/// Each pixel in its class's colour (unknown ids black).
pub fn label_colors(labels: &LabelImage, set: &LabelSet) -> RgbImage {
    let (w, h) = labels.dimensions();
    let colors: Vec<[u8; 3]> = set.classes().iter().map(|c| c.color).collect();
    let data = labels
        .as_slice()
        .iter()
        .map(|&l| colors.get(usize::from(l)).copied().unwrap_or([0; 3]))
        .collect();
    RgbImage::from_vec(w, h, data).unwrap_or_else(|_| RgbImage::filled(w, h, [0; 3]))
}

/// `image · (1 − alpha) + colors · alpha`, the two of the same size.
pub fn overlay(image: &RgbImage, colors: &RgbImage, alpha: f32) -> pvmap_core::Result<RgbImage> {
    let (w, h) = image.dimensions();
    if colors.dimensions() != (w, h) {
        return Err(pvmap_core::Error::InvalidArgument(format!(
            "overlay of a {}x{} picture on a {w}x{h} image",
            colors.width(),
            colors.height()
        )));
    }
    let data = image
        .as_slice()
        .iter()
        .zip(colors.as_slice())
        .map(|(a, b)| {
            let mut o = [0u8; 3];
            for c in 0..3 {
                o[c] = (f32::from(a[c]) * (1.0 - alpha) + f32::from(b[c]) * alpha).round() as u8;
            }
            o
        })
        .collect();
    RgbImage::from_vec(w, h, data)
}
