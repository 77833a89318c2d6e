//! The ray-cast renderer: exact depth, labels, instances and Lambertian-shaded colour.
//!
//! One ray per pixel centre, `direction = R · ((u − cx)/fx, (v − cy)/fy, 1)`, so the hit
//! parameter is the depth along the optical axis. Primary rays test the room's shell
//! analytically and then only the objects whose projected bounds cover their pixel. Shading, in linear light (albedos are display values, squared): albedo² × (ambient + Σ lights
//! `intensity · max(0, n·l) / (1 + d²/4)`), no shadows. Rows render in parallel (rayon).

use nalgebra::Isometry3;
use pvmap_core::{DepthImage, Image, LabelImage, PinholeCamera, RgbImage};
use rayon::prelude::*;

use crate::geometry::{Hit, Ray, Shape, Vec3};
use crate::scene::Scene;

/// Ambient light level.
const AMBIENT: f32 = 0.32;
/// Light falloff scale, m²: intensity / (1 + d² / FALLOFF_M2).
const FALLOFF_M2: f32 = 4.0;

/// What one render produces, all at the camera's resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedFrame {
    /// Exact depth along the optical axis, metres (0 where nothing is hit).
    pub depth_m: DepthImage,
    /// SUN RGB-D class of the surface seen (0 = void where nothing is hit).
    pub labels: LabelImage,
    /// Instance id of the object seen (0 where nothing is hit).
    pub instances: LabelImage,
    /// |cos| of the angle between the viewing ray and the surface normal (1 = head-on).
    pub incidence_cos: Image<f32>,
    /// Shaded colour in linear light (before clamping and 8-bit conversion).
    pub linear_rgb: Image<[f32; 3]>,
}

impl RenderedFrame {
    /// The exact colour image (no sensor noise), 8 bits with display gamma.
    pub fn rgb(&self) -> RgbImage {
        let (w, h) = self.linear_rgb.dimensions();
        let data = self
            .linear_rgb
            .as_slice()
            .par_iter()
            .map(|c| [to_u8(c[0]), to_u8(c[1]), to_u8(c[2])])
            .collect();
        Image::from_vec(w, h, data).unwrap_or_else(|_| Image::filled(w, h, [0; 3]))
    }
}

#[derive(Clone, Copy, Default)]
struct Sample {
    rgb: [f32; 3],
    depth: f32,
    label: u16,
    instance: u16,
    cos: f32,
}

/// Renders `scene` through `camera` at `world_from_camera`.
pub fn render(
    scene: &Scene,
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
) -> RenderedFrame {
    render_rows(scene, camera, world_from_camera, 0..camera.height as usize)
}

/// Renders only image rows `rows` (the others are left empty: no depth, void, black), as a
/// rolling shutter needs: each band of rows from its own pose.
pub fn render_rows(
    scene: &Scene,
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    rows: std::ops::Range<usize>,
) -> RenderedFrame {
    let (w, h) = (camera.width, camera.height);
    let rotation = world_from_camera
        .rotation
        .to_rotation_matrix()
        .matrix()
        .cast::<f32>();
    let origin: Vec3 = world_from_camera.translation.vector.cast::<f32>();
    let inv_fx = (1.0 / camera.fx) as f32;
    let inv_fy = (1.0 / camera.fy) as f32;
    let (cx, cy) = (camera.cx as f32, camera.cy as f32);

    let mut boxes = screen_boxes(scene, camera, world_from_camera);
    // Nearest first: once a hit is closer than a box's nearest corner, no later box can win.
    boxes.sort_by(|a, b| a.z_min.total_cmp(&b.z_min));
    let n = w as usize * h as usize;
    let wu = w.max(1) as usize;
    let (mut depth, mut cos) = (vec![0.0f32; n], vec![0.0f32; n]);
    let (mut labels, mut instances) = (vec![0u16; n], vec![0u16; n]);
    let mut linear = vec![[0.0f32; 3]; n];
    // Bands of TILE rows render in parallel straight into the output buffers; each band walks
    // its TILE×TILE tiles, testing only the boxes that overlap the tile, nearest first.
    let band = wu * TILE;
    depth
        .par_chunks_mut(band)
        .zip(cos.par_chunks_mut(band))
        .zip(labels.par_chunks_mut(band))
        .zip(instances.par_chunks_mut(band))
        .zip(linear.par_chunks_mut(band))
        .enumerate()
        .for_each(|(b, ((((depth, cos), labels), instances), linear))| {
            let v_start = b * TILE;
            let band_rows = depth.len() / wu;
            // Only the wanted rows of this band.
            let first = rows.start.max(v_start) - v_start;
            let last = rows.end.min(v_start + band_rows).max(v_start) - v_start;
            if first >= last {
                return;
            }
            let rows = band_rows;
            let (bv0, bv1) = (v_start as f32, (v_start + rows) as f32 - 1.0);
            let band_boxes: Vec<&ScreenBox> = boxes
                .iter()
                .filter(|x| bv1 >= x.v0 && bv0 <= x.v1)
                .collect();
            for u_start in (0..wu).step_by(TILE) {
                let u_end = (u_start + TILE).min(wu);
                let (tu0, tu1) = (u_start as f32, u_end as f32 - 1.0);
                let tile_boxes: Vec<&ScreenBox> = band_boxes
                    .iter()
                    .copied()
                    .filter(|x| tu1 >= x.u0 && tu0 <= x.u1)
                    .collect();
                for r in first..last {
                    let vf = (v_start + r) as f32;
                    let dy = (vf - cy) * inv_fy;
                    for u in u_start..u_end {
                        let uf = u as f32;
                        let dir_cam = Vec3::new((uf - cx) * inv_fx, dy, 1.0);
                        let ray = Ray::new(origin, rotation * dir_cam);
                        let s = trace(scene, &ray, &tile_boxes, uf, vf);
                        let i = r * wu + u;
                        depth[i] = s.depth;
                        cos[i] = s.cos;
                        labels[i] = s.label;
                        instances[i] = s.instance;
                        linear[i] = s.rgb;
                    }
                }
            }
        });
    // Every buffer has w·h entries, so `from_vec` cannot fail; fall back to blank images.
    RenderedFrame {
        depth_m: Image::from_vec(w, h, depth).unwrap_or_else(|_| Image::filled(w, h, 0.0)),
        labels: Image::from_vec(w, h, labels).unwrap_or_else(|_| Image::filled(w, h, 0)),
        instances: Image::from_vec(w, h, instances).unwrap_or_else(|_| Image::filled(w, h, 0)),
        incidence_cos: Image::from_vec(w, h, cos).unwrap_or_else(|_| Image::filled(w, h, 0.0)),
        linear_rgb: Image::from_vec(w, h, linear).unwrap_or_else(|_| Image::filled(w, h, [0.0; 3])),
    }
}

/// Linear `[0, 1]` to 8 bits with a display gamma of 2 (a square root: close to sRGB's 2.2
/// and ten times cheaper than `powf`).
#[inline]
pub fn to_u8(linear: f32) -> u8 {
    (linear.clamp(0.0, 1.0).sqrt() * 255.0 + 0.5) as u8
}

/// Tile edge in pixels for the per-tile candidate lists.
const TILE: usize = 16;

/// The nearest surface along a primary ray: the room shell, then the candidate boxes in
/// depth order, stopping once a box's nearest corner is beyond the hit so far.
#[inline]
fn trace(scene: &Scene, ray: &Ray, candidates: &[&ScreenBox], uf: f32, vf: f32) -> Sample {
    let shell = scene.shell_hit(ray);
    let mut limit = shell.map_or(f32::INFINITY, |(_, h)| h.t);
    let mut nearest_object = None;
    for b in candidates {
        if b.z_min >= limit {
            break;
        }
        if uf < b.u0 || uf > b.u1 || vf < b.v0 || vf > b.v1 {
            continue;
        }
        if let Some(t) = b.shape.hit_distance(ray, limit) {
            limit = t;
            nearest_object = Some(b.object);
        }
    }
    // Surface details only for the winner.
    let nearest = match nearest_object {
        Some(o) => scene.objects()[o]
            .shape
            .intersect(ray, limit * (1.0 + 1e-6) + 1e-6)
            .map(|hit| (o, hit))
            .or(shell),
        None => shell,
    };
    shade(scene, ray, nearest)
}

/// The conservative image-space bounds of one object in this frame.
struct ScreenBox {
    /// A lower bound on the depth of any point of the object (its nearest corner's z).
    z_min: f32,
    u0: f32,
    u1: f32,
    v0: f32,
    v1: f32,
    object: usize,
    shape: Shape,
}

/// Projects every object's bounding box into the image: primary rays only test the objects
/// whose screen box holds their pixel (a per-frame image-space acceleration structure; the
/// projected corners of a box in front of the camera bound its whole projection). Boxes that
/// straddle the camera plane cover the whole image; boxes behind it are dropped.
fn screen_boxes(
    scene: &Scene,
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
) -> Vec<ScreenBox> {
    let camera_from_world = world_from_camera.inverse().cast::<f32>();
    let (fx, fy, cx, cy) = (
        camera.fx as f32,
        camera.fy as f32,
        camera.cx as f32,
        camera.cy as f32,
    );
    let everywhere = (
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
    );
    scene
        .interior_objects()
        .iter()
        .filter_map(|&object| {
            let b = scene.objects()[object].shape.bounds();
            let (mut u0, mut u1, mut v0, mut v1) = (
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::INFINITY,
                f32::NEG_INFINITY,
            );
            let (mut in_front, mut behind) = (0, 0);
            let mut z_min = f32::INFINITY;
            for corner in 0..8 {
                let p = Vec3::new(
                    if corner & 1 == 0 { b.min.x } else { b.max.x },
                    if corner & 2 == 0 { b.min.y } else { b.max.y },
                    if corner & 4 == 0 { b.min.z } else { b.max.z },
                );
                let q = camera_from_world * nalgebra::Point3::from(p);
                z_min = z_min.min(q.z);
                if q.z > 1e-3 {
                    in_front += 1;
                    let (u, v) = (fx * q.x / q.z + cx, fy * q.y / q.z + cy);
                    u0 = u0.min(u);
                    u1 = u1.max(u);
                    v0 = v0.min(v);
                    v1 = v1.max(v);
                } else {
                    behind += 1;
                }
            }
            let (u0, u1, v0, v1) = match (in_front, behind) {
                (0, _) => return None,
                (_, 0) => (u0 - 1.0, u1 + 1.0, v0 - 1.0, v1 + 1.0),
                _ => everywhere,
            };
            Some(ScreenBox {
                z_min,
                u0,
                u1,
                v0,
                v1,
                object,
                shape: scene.objects()[object].shape,
            })
        })
        .collect()
}

fn shade(scene: &Scene, ray: &Ray, nearest: Option<(usize, Hit)>) -> Sample {
    let Some((index, hit)) = nearest else {
        return Sample::default();
    };
    let object = &scene.objects()[index];
    let albedo = object.material.albedo(hit.uv, object.texture_seed);
    let p = ray.at(hit.t);
    let mut light = AMBIENT;
    for l in scene.lights() {
        let to_light = l.position - p;
        let d2 = to_light.norm_squared();
        let ndotl = hit.normal.dot(&to_light) / d2.sqrt();
        if ndotl > 0.0 {
            light += l.intensity * ndotl / (1.0 + d2 / FALLOFF_M2);
        }
    }
    let view = ray.direction.normalize();
    // Albedos are authored in display space; shade in linear space.
    let linear = |c: f32| c.max(0.0) * c.max(0.0) * light;
    Sample {
        rgb: [linear(albedo[0]), linear(albedo[1]), linear(albedo[2])],
        depth: hit.t,
        label: object.label,
        instance: object.instance,
        cos: hit.normal.dot(&view).abs(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::presets::ScenePreset;
    use crate::trajectory::look_pose;
    use nalgebra::{Point2, Vector3};
    use pvmap_core::CameraPreset;

    /// Depth at chosen pixels equals the analytic distance to the wall it hits (1e-4 m), and
    /// the label is the wall's.
    #[test]
    fn depth_is_analytic_on_an_empty_room() {
        use crate::scene::{class, colors, SceneBuilder};
        use crate::texture::Material;
        let scene = SceneBuilder::room(
            "empty",
            [5.0, 4.0, 2.6],
            colors::WHITE,
            Material::Tiles {
                color: [0.7; 3],
                size_m: 0.3,
            },
            1,
        )
        .build(crate::geometry::Aabb {
            min: Vec3::new(1.0, 1.0, 1.0),
            max: Vec3::new(4.0, 3.0, 1.8),
        });
        let camera = CameraPreset::PrimeSense.camera();
        // At (2, 2, 1.3) facing +x: the wall x = 5 is 3 m ahead.
        let pose = look_pose(Vector3::new(2.0, 2.0, 1.3), 0.0, 0.0);
        let frame = render(&scene, &camera, &pose);
        for (u, v) in [(319.5f64, 239.5f64), (100.0, 200.0), (600.0, 300.0)] {
            let d = f64::from(*frame.depth_m.get(u as u32, v as u32).unwrap());
            // The ray through pixel (u, v) meets x = 5 at depth 3 m exactly (the camera's z is +x),
            // unless it leaves through the floor or ceiling first.
            let p = camera.back_project(&Point2::new(u.floor(), v.floor()), 3.0);
            let world = pose * nalgebra::Point3::from(p.coords);
            if world.z > 0.0 && world.z < 2.6 && world.y > 0.0 && world.y < 4.0 {
                assert!((d - 3.0).abs() < 1e-4, "pixel ({u}, {v}): {d}");
                assert_eq!(*frame.labels.get(u as u32, v as u32).unwrap(), class::WALL);
            }
        }
        // Looking straight down from 1.3 m: the floor is 1.3 m away at the centre.
        let down = look_pose(
            Vector3::new(2.0, 2.0, 1.3),
            0.0,
            -std::f64::consts::FRAC_PI_2 + 1e-9,
        );
        let frame = render(&scene, &camera, &down);
        let d = *frame.depth_m.get(320, 240).unwrap();
        assert!((d - 1.3).abs() < 1e-4, "{d}");
        assert_eq!(*frame.labels.get(320, 240).unwrap(), class::FLOOR);
    }

    /// Every pixel's label and instance are those of the object its ray hits first.
    #[test]
    fn labels_match_the_primitive_hit() {
        let scene = ScenePreset::LivingRoom.build(1);
        let camera = CameraPreset::PrimeSense.camera().scaled_to(80, 60).unwrap();
        let pose = look_pose(Vector3::new(2.5, 2.0, 1.4), 2.6, -0.2);
        let frame = render(&scene, &camera, &pose);
        let rotation = pose.rotation.to_rotation_matrix().matrix().cast::<f32>();
        for v in 0..60u32 {
            for u in 0..80u32 {
                let d = Vec3::new(
                    ((f64::from(u) - camera.cx) / camera.fx) as f32,
                    ((f64::from(v) - camera.cy) / camera.fy) as f32,
                    1.0,
                );
                let ray = Ray::new(pose.translation.vector.cast::<f32>(), rotation * d);
                let brute = scene
                    .objects()
                    .iter()
                    .filter_map(|o| o.shape.intersect(&ray, f32::INFINITY).map(|h| (o, h.t)))
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .unwrap();
                assert_eq!(
                    *frame.labels.get(u, v).unwrap(),
                    brute.0.label,
                    "({u}, {v})"
                );
                assert_eq!(*frame.instances.get(u, v).unwrap(), brute.0.instance);
                // Same ray, built in another order: f32 rounding only.
                assert!((frame.depth_m.get(u, v).unwrap() - brute.1).abs() < 1e-5);
            }
        }
    }
}
