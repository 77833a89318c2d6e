//! PNG pictures of a run, drawn straight into pixel buffers (the report says what each shows):
//! the trajectory from above with its error coloured, the semantic map rendered from a virtual
//! camera with a legend of the classes present (font8x8's bitmap glyphs), and a
//! row-normalised confusion matrix.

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

/// Width of the legend beside a rendered map, pixels.
pub const LEGEND_WIDTH: u32 = 400;
/// Height of a legend row, pixels.
const LEGEND_ROW: u32 = 22;
/// Top of the first legend row, pixels.
const LEGEND_TOP: u32 = 40;
/// Glyphs are font8x8's 8×8 bitmaps drawn at this many pixels a dot.
const GLYPH_SCALE: u32 = 2;
/// Characters of a class name in the legend (longer names end in `.`).
const LEGEND_NAME_CHARS: usize = 15;

/// Draws `text` with its top-left corner at `(x, y)`, 16 px a character; characters outside
/// ASCII are drawn as `?`.
fn text(img: &mut image::RgbImage, x: u32, y: u32, text: &str, color: [u8; 3]) {
    for (i, ch) in text.chars().enumerate() {
        let code = if ch.is_ascii() {
            ch as usize
        } else {
            '?' as usize
        };
        let glyph = font8x8::legacy::BASIC_LEGACY[code];
        let left = i64::from(x) + (i as i64) * i64::from(8 * GLYPH_SCALE);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                // Bit 0 is the leftmost dot.
                if bits & (1 << col) == 0 {
                    continue;
                }
                for dy in 0..GLYPH_SCALE {
                    for dx in 0..GLYPH_SCALE {
                        put(
                            img,
                            left + i64::from(col * GLYPH_SCALE + dx),
                            i64::from(y) + (row as i64) * i64::from(GLYPH_SCALE) + i64::from(dy),
                            color,
                        );
                    }
                }
            }
        }
    }
}

/// The classes of `voxel_labels` by voxel count, largest first (ties by class id):
/// `(class, voxels)`.
pub fn classes_by_voxels(voxel_labels: impl IntoIterator<Item = u16>) -> Vec<(u16, usize)> {
    let mut counts = std::collections::BTreeMap::<u16, usize>::new();
    for label in voxel_labels {
        *counts.entry(label).or_default() += 1;
    }
    let mut entries: Vec<(u16, usize)> = counts.into_iter().collect();
    entries.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    entries
}

/// Rows the legend of a picture `height` pixels tall has room for.
pub fn legend_rows(height: u32) -> usize {
    (height.saturating_sub(LEGEND_TOP) / LEGEND_ROW) as usize
}

/// Draws a legend in the `LEGEND_WIDTH` columns from `x0`: a title, then per class present
/// (largest first) a colour swatch, its name and its share of the voxels; classes past the
/// rows there is room for are summed in a last row (`+ N more`).
fn draw_legend(
    img: &mut image::RgbImage,
    x0: u32,
    title: &str,
    entries: &[(u16, usize)],
    labels: &LabelSet,
) {
    let ink = [30, 30, 30];
    let total: usize = entries.iter().map(|e| e.1).sum();
    text(img, x0 + 12, 12, title, ink);
    let rows = legend_rows(img.height());
    let shown = if entries.len() > rows {
        rows.saturating_sub(1)
    } else {
        entries.len()
    };
    let percent = |n: usize| match 100.0 * n as f64 / total.max(1) as f64 {
        p if p < 0.05 => " <0.1%".to_string(),
        p => format!("{p:5.1}%"),
    };
    for (row, &(label, voxels)) in entries.iter().take(shown).enumerate() {
        let y = LEGEND_TOP + row as u32 * LEGEND_ROW;
        let (name, color) = labels
            .class(label)
            .map_or((format!("class {label}"), [128, 128, 128]), |c| {
                (c.name.clone(), c.color)
            });
        for dy in 0..16 {
            for dx in 0..16 {
                put(img, i64::from(x0 + 12 + dx), i64::from(y + dy), color);
            }
        }
        let name = if name.chars().count() > LEGEND_NAME_CHARS {
            let mut cut: String = name.chars().take(LEGEND_NAME_CHARS - 1).collect();
            cut.push('.');
            cut
        } else {
            name
        };
        text(img, x0 + 36, y, &name, ink);
        text(img, x0 + 292, y, &percent(voxels), ink);
    }
    if shown < entries.len() {
        let rest: usize = entries[shown..].iter().map(|e| e.1).sum();
        let y = LEGEND_TOP + shown as u32 * LEGEND_ROW;
        let more = format!("+ {} more", entries.len() - shown);
        text(img, x0 + 36, y, &more, ink);
        text(img, x0 + 292, y, &percent(rest), ink);
    }
}

/// The map's voxels in their label colours, seen from a virtual camera above and behind the
/// map's centre looking down at 40°, with a z-buffer and depth shading; to its right a legend
/// of the classes present, largest first, with their share of the voxels.
pub fn render_map(
    map: &SemanticVoxelMap,
    labels: &LabelSet,
    up: &Vector3<f64>,
    forward_hint: &Vector3<f64>,
    path: &Path,
) -> Result<(), PictureError> {
    let (w, h) = (1024u32, 768u32);
    let mut img = image::RgbImage::from_pixel(w + LEGEND_WIDTH, h, image::Rgb([245, 245, 245]));
    let voxels = map.voxels();
    draw_legend(
        &mut img,
        w,
        "classes by voxels",
        &classes_by_voxels(voxels.iter().map(|v| v.label)),
        labels,
    );
    if voxels.is_empty() {
        return save(&img, path);
    }
    let camera = ViewCamera::looking_at(
        voxels.iter().map(|v| v.position.coords.cast::<f64>()),
        up,
        forward_hint,
        w,
        h,
    );
    let f = camera.f;
    let voxel = f64::from(map.config().voxel_size_m);
    let mut depth = vec![f64::MAX; (w * h) as usize];
    let (mut zmin, mut zmax) = (f64::MAX, 0.0f64);
    let mut splats = Vec::with_capacity(voxels.len());
    for v in &voxels {
        let p = camera.to_view(&v.position.coords.cast::<f64>());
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

/// The virtual camera of the map pictures: it looks at the points' centroid from behind and
/// above (along `forward_hint` levelled to the ground, from 1.1 and 0.95 times the points'
/// extent), with `up` up in the image.
struct ViewCamera {
    eye: Vector3<f64>,
    x_axis: Vector3<f64>,
    y_axis: Vector3<f64>,
    z_axis: Vector3<f64>,
    /// Focal length, pixels.
    f: f64,
    width: u32,
    height: u32,
}

impl ViewCamera {
    fn looking_at(
        points: impl Iterator<Item = Vector3<f64>> + Clone,
        up: &Vector3<f64>,
        forward_hint: &Vector3<f64>,
        width: u32,
        height: u32,
    ) -> Self {
        let n = points.clone().count().max(1) as f64;
        let centre = points.clone().fold(Vector3::zeros(), |s, p| s + p) / n;
        let extent = points
            .map(|p| (p - centre).norm())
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
        Self {
            eye,
            x_axis,
            y_axis,
            z_axis,
            f: 0.75 * f64::from(width),
            width,
            height,
        }
    }

    /// `p` (world) in the camera's frame.
    fn to_view(&self, p: &Vector3<f64>) -> Point3<f64> {
        let d = p - self.eye;
        Point3::new(
            d.dot(&self.x_axis),
            d.dot(&self.y_axis),
            d.dot(&self.z_axis),
        )
    }

    /// The pixel of a point in the camera's frame (z > 0).
    fn pixel(&self, p: &Point3<f64>) -> (f64, f64) {
        (
            self.f * p.x / p.z + f64::from(self.width) / 2.0,
            self.f * p.y / p.z + f64::from(self.height) / 2.0,
        )
    }
}

/// The semantic mesh from the virtual camera of [`render_map`]: triangles in the colour of
/// their first vertex's class, lit from the camera (flat shading by the face normal), with the
/// legend of the classes present by their share of the vertices.
pub fn render_mesh(
    mesh: &pvmap_map::SemanticMesh,
    labels: &LabelSet,
    up: &Vector3<f64>,
    forward_hint: &Vector3<f64>,
    path: &Path,
) -> Result<(), PictureError> {
    let (w, h) = (1024u32, 768u32);
    let mut img = image::RgbImage::from_pixel(w + LEGEND_WIDTH, h, image::Rgb([245, 245, 245]));
    draw_legend(
        &mut img,
        w,
        "classes by vertices",
        &classes_by_voxels(
            mesh.labels
                .iter()
                .copied()
                .filter(|&l| l != pvmap_map::UNLABELLED),
        ),
        labels,
    );
    let positions = &mesh.mesh.positions;
    if positions.is_empty() {
        return save(&img, path);
    }
    let as_vector = |p: &[f32; 3]| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    let camera = ViewCamera::looking_at(positions.iter().map(as_vector), up, forward_hint, w, h);
    let view: Vec<Point3<f64>> = positions
        .iter()
        .map(|p| camera.to_view(&as_vector(p)))
        .collect();
    let mut depth = vec![f64::MAX; (w * h) as usize];
    for t in &mesh.mesh.triangles {
        let [a, b, c] = t.map(|i| view[i as usize]);
        if a.z <= 0.05 || b.z <= 0.05 || c.z <= 0.05 {
            continue;
        }
        let normal = (b - a).cross(&(c - a));
        let len = normal.norm();
        if len <= 0.0 {
            continue;
        }
        // Lit from the camera: the face's angle to the ray through its centroid.
        let centroid = (a.coords + b.coords + c.coords) / 3.0;
        let light = (normal / len).dot(&centroid.normalize()).abs();
        let label = mesh.labels[t[0] as usize];
        let base = labels.class(label).map_or([128, 128, 128], |c| c.color);
        let color = base.map(|x| (f64::from(x) * (0.3 + 0.7 * light)).min(255.0) as u8);
        let [pa, pb, pc] = [a, b, c].map(|p| camera.pixel(&p));
        let area = (pb.0 - pa.0) * (pc.1 - pa.1) - (pb.1 - pa.1) * (pc.0 - pa.0);
        if area.abs() < 1e-12 {
            continue;
        }
        let x0 = pa.0.min(pb.0).min(pc.0).floor().max(0.0) as u32;
        let x1 = (pa.0.max(pb.0).max(pc.0).ceil() as i64).clamp(0, i64::from(w) - 1) as u32;
        let y0 = pa.1.min(pb.1).min(pc.1).floor().max(0.0) as u32;
        let y1 = (pa.1.max(pb.1).max(pc.1).ceil() as i64).clamp(0, i64::from(h) - 1) as u32;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (px, py) = (f64::from(x) + 0.5, f64::from(y) + 0.5);
                // Barycentric weights of the pixel centre.
                let wa = ((pb.0 - px) * (pc.1 - py) - (pb.1 - py) * (pc.0 - px)) / area;
                let wb = ((pc.0 - px) * (pa.1 - py) - (pc.1 - py) * (pa.0 - px)) / area;
                let wc = 1.0 - wa - wb;
                if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                    continue;
                }
                let z = wa * a.z + wb * b.z + wc * c.z;
                let i = (y * w + x) as usize;
                if z < depth[i] {
                    depth[i] = z;
                    img.put_pixel(x, y, image::Rgb(color));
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use pvmap_core::{CameraPreset, DepthImage, RgbdFrame, Se3};
    use pvmap_map::{MapConfig, ObservationId};
    use pvmap_semantics::ProbabilityImage;

    const BACKGROUND: [u8; 3] = [245, 245, 245];

    /// The colour at the centre of legend row `row`'s swatch.
    fn swatch(img: &image::RgbImage, x0: u32, row: u32) -> [u8; 3] {
        img.get_pixel(x0 + 20, LEGEND_TOP + row * LEGEND_ROW + 8).0
    }

    /// Whether any pixel of the box is dark (text).
    fn inked(img: &image::RgbImage, x: std::ops::Range<u32>, y: std::ops::Range<u32>) -> bool {
        x.flat_map(|x| y.clone().map(move |y| (x, y)))
            .any(|(x, y)| img.get_pixel(x, y).0[0] < 100)
    }

    /// A wall whose left three quarters are one class and the rest another: map.png is wider by
    /// the legend, whose rows give the larger class first, then the smaller, with text beside
    /// each, and nothing after.
    #[test]
    fn the_map_picture_has_a_legend_of_the_classes_present_largest_first() {
        let labels = LabelSet::nyuv2_13();
        let (a, b) = (3u16, 11u16);
        let camera = CameraPreset::PrimeSense.camera().scaled_to(64, 48).unwrap();
        let frame = RgbdFrame::new(
            0.0,
            RgbImage::filled(64, 48, [90; 3]),
            DepthImage::filled(64, 48, 1.5),
        )
        .unwrap();
        let classes = labels.len();
        let mut p = vec![0.0f32; 64 * 48 * classes];
        for y in 0..48 {
            for x in 0..64 {
                let class = if x < 48 { a } else { b };
                p[(y * 64 + x) * classes + usize::from(class)] = 1.0;
            }
        }
        let p = ProbabilityImage::new(64, 48, classes, p).unwrap();
        let mut map = SemanticVoxelMap::new(MapConfig::default(), classes).unwrap();
        map.integrate(ObservationId(0), &Se3::identity(), &frame, &camera, &p)
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.png");
        render_map(&map, &labels, &-Vector3::y(), &Vector3::z(), &path).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1024 + LEGEND_WIDTH, 768));
        let color = |id: u16| labels.class(id).unwrap().color;
        assert_eq!(swatch(&img, 1024, 0), color(a));
        assert_eq!(swatch(&img, 1024, 1), color(b));
        assert_eq!(swatch(&img, 1024, 2), BACKGROUND);
        for row in 0..2 {
            let y = LEGEND_TOP + row * LEGEND_ROW;
            assert!(
                inked(&img, 1024 + 36..1024 + 276, y..y + 16),
                "no name in row {row}"
            );
            assert!(
                inked(&img, 1024 + 292..1024 + 388, y..y + 16),
                "no share in row {row}"
            );
        }
        assert!(!inked(
            &img,
            1024..1024 + LEGEND_WIDTH,
            LEGEND_TOP + 2 * LEGEND_ROW..768
        ));
    }

    /// More classes than rows: the last row sums the rest (`+ N more`, no swatch).
    #[test]
    fn a_legend_without_room_sums_the_rest_in_its_last_row() {
        let labels = LabelSet::nyuv2_13();
        let entries = classes_by_voxels([1u16, 1, 1, 1, 2, 2, 2, 3, 3, 4, 5]);
        assert_eq!(entries, vec![(1, 4), (2, 3), (3, 2), (4, 1), (5, 1)]);
        let mut img = image::RgbImage::from_pixel(
            LEGEND_WIDTH,
            LEGEND_TOP + 3 * LEGEND_ROW,
            image::Rgb(BACKGROUND),
        );
        assert_eq!(legend_rows(img.height()), 3);
        draw_legend(&mut img, 0, "classes by voxels", &entries, &labels);
        assert_eq!(swatch(&img, 0, 0), labels.class(1).unwrap().color);
        assert_eq!(swatch(&img, 0, 1), labels.class(2).unwrap().color);
        assert_eq!(swatch(&img, 0, 2), BACKGROUND);
        let y = LEGEND_TOP + 2 * LEGEND_ROW;
        assert!(inked(&img, 36..276, y..y + 16), "no '+ 3 more'");
    }

    /// The glyph of `A` lands where font8x8 puts its dots, at twice their size.
    #[test]
    fn text_draws_font8x8_glyphs_at_twice_their_size() {
        let mut img = image::RgbImage::from_pixel(16, 16, image::Rgb(BACKGROUND));
        text(&mut img, 0, 0, "A", [0, 0, 0]);
        let glyph = font8x8::legacy::BASIC_LEGACY['A' as usize];
        for y in 0..16u32 {
            for x in 0..16u32 {
                let dot = glyph[(y / 2) as usize] & (1 << (x / 2)) != 0;
                assert_eq!(img.get_pixel(x, y).0 == [0, 0, 0], dot, "({x}, {y})");
            }
        }
    }
}
