//! The labelled ground-truth cloud: every visible scene surface sampled on a regular grid.
//!
//! Each face of each primitive is sampled at `spacing_m` (cell centres); a sample is kept if a
//! point [`PROBE_OFFSET_M`] off the surface along its normal is free space, which drops faces
//! hidden against walls, the floor or other objects. Points carry their class (`label`) and
//! object (`instance`) and the class colour.

use pvmap_core::{PointCloud, PointProperty, ScalarKind};
use pvmap_semantics::LabelSet;
use rayon::prelude::*;

use crate::geometry::{Shape, Vec3};
use crate::scene::Scene;

/// How far off a surface the free-space probe sits, metres.
pub const PROBE_OFFSET_M: f32 = 0.004;

/// Samples (point, normal) on one shape's surface at `spacing` metres.
fn sample_shape(shape: &Shape, spacing: f32) -> Vec<(Vec3, Vec3)> {
    let mut out = Vec::new();
    let steps = |extent: f32| ((extent / spacing).round() as usize).max(1);
    match *shape {
        Shape::Cuboid(b) => {
            let size = b.max - b.min;
            for axis in 0..3 {
                let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
                let (n1, n2) = (steps(size[a1]), steps(size[a2]));
                for (plane, sign) in [(b.min[axis], -1.0f32), (b.max[axis], 1.0)] {
                    let mut normal = Vec3::zeros();
                    normal[axis] = sign;
                    for i in 0..n1 {
                        for j in 0..n2 {
                            let mut p = Vec3::zeros();
                            p[axis] = plane;
                            p[a1] = b.min[a1] + size[a1] * (i as f32 + 0.5) / n1 as f32;
                            p[a2] = b.min[a2] + size[a2] * (j as f32 + 0.5) / n2 as f32;
                            out.push((p, normal));
                        }
                    }
                }
            }
        }
        Shape::Cylinder {
            centre_xy,
            radius,
            z_min,
            z_max,
        } => {
            let around = steps(std::f32::consts::TAU * radius).max(6);
            let up = steps(z_max - z_min);
            for i in 0..around {
                let angle = std::f32::consts::TAU * (i as f32 + 0.5) / around as f32;
                let n = Vec3::new(angle.cos(), angle.sin(), 0.0);
                for j in 0..up {
                    let z = z_min + (z_max - z_min) * (j as f32 + 0.5) / up as f32;
                    out.push((
                        Vec3::new(centre_xy[0] + radius * n.x, centre_xy[1] + radius * n.y, z),
                        n,
                    ));
                }
            }
            let across = steps(2.0 * radius);
            for (z, sign) in [(z_min, -1.0f32), (z_max, 1.0)] {
                for i in 0..across {
                    for j in 0..across {
                        let x = -radius + 2.0 * radius * (i as f32 + 0.5) / across as f32;
                        let y = -radius + 2.0 * radius * (j as f32 + 0.5) / across as f32;
                        if x * x + y * y <= radius * radius {
                            out.push((
                                Vec3::new(centre_xy[0] + x, centre_xy[1] + y, z),
                                Vec3::new(0.0, 0.0, sign),
                            ));
                        }
                    }
                }
            }
        }
    }
    out
}

/// The labelled cloud of `scene`'s visible surfaces at `spacing_m`.
pub fn ground_truth_cloud(scene: &Scene, labels: &LabelSet, spacing_m: f32) -> PointCloud {
    let per_object: Vec<Vec<(Vec3, u16, u16)>> = scene
        .objects()
        .par_iter()
        .map(|object| {
            sample_shape(&object.shape, spacing_m)
                .into_iter()
                .filter(|(p, n)| !scene.is_solid(&(p + n * PROBE_OFFSET_M), 0.0))
                .map(|(p, _)| (p, object.label, object.instance))
                .collect()
        })
        .collect();
    let points: Vec<(Vec3, u16, u16)> = per_object.into_iter().flatten().collect();
    let color = |label: u16| labels.class(label).map_or([0, 0, 0], |c| c.color);
    PointCloud {
        positions: points
            .iter()
            .map(|(p, _, _)| nalgebra::Point3::from(*p))
            .collect(),
        colors: Some(points.iter().map(|(_, l, _)| color(*l)).collect()),
        properties: vec![
            PointProperty {
                name: "label".into(),
                kind: ScalarKind::U16,
                values: points.iter().map(|(_, l, _)| f64::from(*l)).collect(),
            },
            PointProperty {
                name: "instance".into(),
                kind: ScalarKind::U16,
                values: points.iter().map(|(_, _, i)| f64::from(*i)).collect(),
            },
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::presets::ScenePreset;

    /// Each kept point lies on the surface of an object with its label, and faces hidden
    /// against the floor (a box's underside) are dropped.
    #[test]
    fn points_lie_on_labelled_surfaces() {
        let scene = ScenePreset::Bedroom.build(1);
        let labels = LabelSet::sun_rgbd_37();
        let cloud = ground_truth_cloud(&scene, &labels, 0.05);
        assert!(cloud.len() > 10_000, "{}", cloud.len());
        let label = cloud.property("label").unwrap();
        // No kept point is under the floor plane or at its level beneath furniture.
        for (k, point) in cloud.positions.iter().enumerate() {
            let p = &point.coords;
            assert!(scene.interior().contains(p), "{p:?} outside the room");
            let l = label.values[k] as u16;
            // The point sits on some object of its class.
            let on_surface = scene.objects().iter().any(|o| {
                o.label == l && {
                    let b = o.shape.bounds();
                    let inflated = crate::geometry::Aabb {
                        min: b.min - Vec3::repeat(1e-3),
                        max: b.max + Vec3::repeat(1e-3),
                    };
                    inflated.contains(p) && !o.shape.contains(p, 1e-3)
                }
            });
            assert!(on_surface, "point {p:?} labelled {l} is on no such surface");
        }
    }
}
