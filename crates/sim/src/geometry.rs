//! Solid primitives and ray intersection.
//!
//! The world frame is z up, in metres. Rays are `origin + t · direction` with `direction` not
//! necessarily unit length: the renderer uses directions whose camera-frame z is 1, so `t` is
//! the depth along the optical axis directly.

use nalgebra::Vector3;

/// A 3-vector of f32.
pub type Vec3 = Vector3<f32>;

/// Smallest `t` a hit may have, so a ray does not hit the surface it starts on.
pub const T_MIN: f32 = 1e-4;

/// A ray.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    /// Start point.
    pub origin: Vec3,
    /// Direction (any non-zero length).
    pub direction: Vec3,
    /// Component-wise `1 / direction`, for slab tests.
    pub inverse_direction: Vec3,
}

impl Ray {
    /// A ray from `origin` along `direction`.
    pub fn new(origin: Vec3, direction: Vec3) -> Self {
        Self {
            origin,
            direction,
            inverse_direction: direction.map(|d| 1.0 / d),
        }
    }

    /// The point at parameter `t`.
    pub fn at(&self, t: f32) -> Vec3 {
        self.origin + self.direction * t
    }
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Smallest corner.
    pub min: Vec3,
    /// Largest corner.
    pub max: Vec3,
}

impl Aabb {
    /// The empty box (union identity).
    pub fn empty() -> Self {
        Self {
            min: Vec3::repeat(f32::INFINITY),
            max: Vec3::repeat(f32::NEG_INFINITY),
        }
    }

    /// The smallest box holding both.
    pub fn union(&self, other: &Aabb) -> Aabb {
        Aabb {
            min: self.min.inf(&other.min),
            max: self.max.sup(&other.max),
        }
    }

    /// The centre.
    pub fn centre(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    /// Whether `p` is inside (closed box).
    pub fn contains(&self, p: &Vec3) -> bool {
        (0..3).all(|k| p[k] >= self.min[k] && p[k] <= self.max[k])
    }

    /// Entry and exit parameters of the ray's line through the box (`t_near > t_far`: a miss).
    #[inline(always)]
    pub fn slab(&self, ray: &Ray) -> (f32, f32) {
        let (o, inv) = (&ray.origin, &ray.inverse_direction);
        let tx1 = (self.min.x - o.x) * inv.x;
        let tx2 = (self.max.x - o.x) * inv.x;
        let ty1 = (self.min.y - o.y) * inv.y;
        let ty2 = (self.max.y - o.y) * inv.y;
        let tz1 = (self.min.z - o.z) * inv.z;
        let tz2 = (self.max.z - o.z) * inv.z;
        let near = tx1.min(tx2).max(ty1.min(ty2)).max(tz1.min(tz2));
        let far = tx1.max(tx2).min(ty1.max(ty2)).min(tz1.max(tz2));
        (near, far)
    }

    /// Whether the ray hits the box for some `t` in `[T_MIN, t_max]`.
    #[inline(always)]
    pub fn hit_within(&self, ray: &Ray, t_max: f32) -> Option<f32> {
        let (near, far) = self.slab(ray);
        (near <= far && far >= T_MIN && near <= t_max).then_some(near)
    }
}

/// A solid shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A solid axis-aligned box.
    Cuboid(Aabb),
    /// A solid vertical cylinder (axis along z) with flat caps.
    Cylinder {
        /// Axis x, y.
        centre_xy: [f32; 2],
        /// Radius in metres.
        radius: f32,
        /// Bottom cap height.
        z_min: f32,
        /// Top cap height.
        z_max: f32,
    },
}

/// Where a ray meets a shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Ray parameter.
    pub t: f32,
    /// Unit surface normal, pointing out of the solid (into free space).
    pub normal: Vec3,
    /// Surface coordinates in metres, for textures.
    pub uv: [f32; 2],
    /// Which face: 0–5 for ±x, ±y, ±z faces (cylinder: 0 side, 4 bottom, 5 top).
    pub face: u8,
}

/// Surface coordinates and face id of a point on an axis-aligned face with normal axis `axis`.
fn face_uv(p: &Vec3, axis: usize) -> [f32; 2] {
    match axis {
        0 => [p.y, p.z],
        1 => [p.x, p.z],
        _ => [p.x, p.y],
    }
}

fn axis_normal(axis: usize, sign: f32) -> Vec3 {
    let mut n = Vec3::zeros();
    n[axis] = sign;
    n
}

impl Shape {
    /// The bounding box.
    pub fn bounds(&self) -> Aabb {
        match *self {
            Shape::Cuboid(b) => b,
            Shape::Cylinder {
                centre_xy,
                radius,
                z_min,
                z_max,
            } => Aabb {
                min: Vec3::new(centre_xy[0] - radius, centre_xy[1] - radius, z_min),
                max: Vec3::new(centre_xy[0] + radius, centre_xy[1] + radius, z_max),
            },
        }
    }

    /// The distance of the nearest hit with `T_MIN ≤ t < t_max`, without the surface details
    /// (cheaper than [`Shape::intersect`] for boxes).
    #[inline]
    pub fn hit_distance(&self, ray: &Ray, t_max: f32) -> Option<f32> {
        match *self {
            Shape::Cuboid(b) => {
                let (near, far) = b.slab(ray);
                (near <= far && near >= T_MIN && near < t_max).then_some(near)
            }
            Shape::Cylinder {
                centre_xy,
                radius,
                z_min,
                z_max,
            } => cylinder_distance(ray, centre_xy, radius, z_min, z_max, t_max),
        }
    }

    /// The nearest hit with `T_MIN ≤ t < t_max`, if any.
    pub fn intersect(&self, ray: &Ray, t_max: f32) -> Option<Hit> {
        match *self {
            Shape::Cuboid(b) => {
                let (near, far) = b.slab(ray);
                if near > far || near < T_MIN || near >= t_max {
                    return None;
                }
                let p = ray.at(near);
                // The entering face is the slab whose near plane is `near`.
                let axis = entering_axis(&b, ray, near);
                let sign = if ray.direction[axis] > 0.0 { -1.0 } else { 1.0 };
                Some(Hit {
                    t: near,
                    normal: axis_normal(axis, sign),
                    uv: face_uv(&p, axis),
                    face: (2 * axis + usize::from(sign > 0.0)) as u8,
                })
            }
            Shape::Cylinder {
                centre_xy,
                radius,
                z_min,
                z_max,
            } => intersect_cylinder(ray, centre_xy, radius, z_min, z_max, t_max),
        }
    }

    /// Whether `p` lies inside the solid, more than `margin` metres from its surface.
    pub fn contains(&self, p: &Vec3, margin: f32) -> bool {
        match *self {
            Shape::Cuboid(b) => {
                (0..3).all(|k| p[k] > b.min[k] + margin && p[k] < b.max[k] - margin)
            }
            Shape::Cylinder {
                centre_xy,
                radius,
                z_min,
                z_max,
            } => {
                let (dx, dy) = (p.x - centre_xy[0], p.y - centre_xy[1]);
                dx * dx + dy * dy < (radius - margin).max(0.0).powi(2)
                    && p.z > z_min + margin
                    && p.z < z_max - margin
            }
        }
    }
}

impl Shape {
    /// Distance from `p` to the shape's surface, metres (inside or out).
    pub fn surface_distance(&self, p: &Vec3) -> f32 {
        match *self {
            Shape::Cuboid(b) => {
                let outside = (b.min - p).sup(&(p - b.max)).sup(&Vec3::zeros());
                if outside.norm_squared() > 0.0 {
                    outside.norm()
                } else {
                    (0..3)
                        .map(|k| (p[k] - b.min[k]).min(b.max[k] - p[k]))
                        .fold(f32::INFINITY, f32::min)
                }
            }
            Shape::Cylinder {
                centre_xy,
                radius,
                z_min,
                z_max,
            } => {
                let radial =
                    ((p.x - centre_xy[0]).powi(2) + (p.y - centre_xy[1]).powi(2)).sqrt() - radius;
                let axial = (z_min - p.z).max(p.z - z_max);
                if radial > 0.0 || axial > 0.0 {
                    (radial.max(0.0).powi(2) + axial.max(0.0).powi(2)).sqrt()
                } else {
                    (-radial).min(-axial)
                }
            }
        }
    }
}

fn entering_axis(b: &Aabb, ray: &Ray, t: f32) -> usize {
    let mut best = 0;
    let mut best_err = f32::INFINITY;
    for k in 0..3 {
        let plane = if ray.direction[k] > 0.0 {
            b.min[k]
        } else {
            b.max[k]
        };
        let err = ((plane - ray.origin[k]) * ray.inverse_direction[k] - t).abs();
        if err < best_err {
            best_err = err;
            best = k;
        }
    }
    best
}

/// The nearest hit distance on a vertical cylinder (side or caps), without surface details.
fn cylinder_distance(
    ray: &Ray,
    c: [f32; 2],
    r: f32,
    z_min: f32,
    z_max: f32,
    t_max: f32,
) -> Option<f32> {
    let mut best = t_max;
    let (ox, oy) = (ray.origin.x - c[0], ray.origin.y - c[1]);
    let (dx, dy) = (ray.direction.x, ray.direction.y);
    let a = dx * dx + dy * dy;
    if a > 1e-12 {
        let b = ox * dx + oy * dy;
        let disc = b * b - a * (ox * ox + oy * oy - r * r);
        if disc < 0.0 {
            // The ray's line misses the infinite cylinder, so it misses the caps' discs too.
            return None;
        }
        let t = (-b - disc.sqrt()) / a;
        if t >= T_MIN && t < best {
            let z = ray.origin.z + t * ray.direction.z;
            if z >= z_min && z <= z_max {
                best = t;
            }
        }
    }
    if ray.direction.z.abs() > 1e-12 {
        let z = if ray.direction.z < 0.0 { z_max } else { z_min };
        let t = (z - ray.origin.z) * ray.inverse_direction.z;
        if t >= T_MIN && t < best {
            let (px, py) = (ox + t * dx, oy + t * dy);
            if px * px + py * py <= r * r {
                best = t;
            }
        }
    }
    (best < t_max).then_some(best)
}

/// The nearest hit on a vertical cylinder with its surface details: the distance from
/// [`cylinder_distance`], then whether that point is on a cap or on the side.
fn intersect_cylinder(
    ray: &Ray,
    c: [f32; 2],
    r: f32,
    z_min: f32,
    z_max: f32,
    t_max: f32,
) -> Option<Hit> {
    let t = cylinder_distance(ray, c, r, z_min, z_max, t_max)?;
    let p = ray.at(t);
    let (px, py) = (p.x - c[0], p.y - c[1]);
    // A cap hit lies on a cap plane (to rounding); the side is everything else.
    let on_cap = |z: f32| {
        (p.z - z).abs() <= 1e-5 * (1.0 + z.abs()) && px * px + py * py <= r * r * (1.0 + 1e-4)
    };
    let hit = if ray.direction.z < 0.0 && on_cap(z_max) {
        Hit {
            t,
            normal: Vec3::new(0.0, 0.0, 1.0),
            uv: [p.x, p.y],
            face: 5,
        }
    } else if ray.direction.z > 0.0 && on_cap(z_min) {
        Hit {
            t,
            normal: Vec3::new(0.0, 0.0, -1.0),
            uv: [p.x, p.y],
            face: 4,
        }
    } else {
        let n = Vec3::new(px, py, 0.0) / r;
        Hit {
            t,
            normal: n,
            uv: [n.y.atan2(n.x) * r, p.z],
            face: 0,
        }
    };
    Some(hit)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> Shape {
        Shape::Cuboid(Aabb {
            min: Vec3::new(-1.0, -1.0, -1.0),
            max: Vec3::new(1.0, 1.0, 1.0),
        })
    }

    /// A ray along −x from x = 5 hits the unit box's +x face at t = 4 with normal +x.
    #[test]
    fn box_hit() {
        let ray = Ray::new(Vec3::new(5.0, 0.2, 0.3), Vec3::new(-1.0, 0.0, 0.0));
        let hit = unit_box().intersect(&ray, f32::INFINITY).unwrap();
        assert!((hit.t - 4.0).abs() < 1e-6);
        assert_eq!(hit.normal, Vec3::new(1.0, 0.0, 0.0));
        assert!(unit_box().intersect(&ray, 3.9).is_none());
        let miss = Ray::new(Vec3::new(5.0, 2.0, 0.0), Vec3::new(-1.0, 0.0, 0.0));
        assert!(unit_box().intersect(&miss, f32::INFINITY).is_none());
    }

    /// Surface distance: 0 on faces, the gap outside, the depth inside.
    #[test]
    fn surface_distance() {
        let b = unit_box();
        assert!(b.surface_distance(&Vec3::new(1.0, 0.2, 0.0)).abs() < 1e-7);
        assert!((b.surface_distance(&Vec3::new(3.0, 0.0, 0.0)) - 2.0).abs() < 1e-6);
        assert!((b.surface_distance(&Vec3::new(0.5, 0.0, 0.0)) - 0.5).abs() < 1e-6);
        let c = Shape::Cylinder {
            centre_xy: [0.0, 0.0],
            radius: 1.0,
            z_min: 0.0,
            z_max: 2.0,
        };
        assert!((c.surface_distance(&Vec3::new(3.0, 0.0, 1.0)) - 2.0).abs() < 1e-6);
        assert!((c.surface_distance(&Vec3::new(0.0, 0.0, 1.8)) - 0.2).abs() < 1e-6);
    }

    /// A ray through a cylinder's axis hits the side at distance − radius; one from above hits
    /// the top cap.
    #[test]
    fn cylinder_hit() {
        let cyl = Shape::Cylinder {
            centre_xy: [0.0, 0.0],
            radius: 0.5,
            z_min: 0.0,
            z_max: 1.0,
        };
        let side = Ray::new(Vec3::new(3.0, 0.0, 0.5), Vec3::new(-1.0, 0.0, 0.0));
        let hit = cyl.intersect(&side, f32::INFINITY).unwrap();
        assert!((hit.t - 2.5).abs() < 1e-6);
        assert!((hit.normal - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-6);
        let top = Ray::new(Vec3::new(0.1, 0.1, 3.0), Vec3::new(0.0, 0.0, -1.0));
        let hit = cyl.intersect(&top, f32::INFINITY).unwrap();
        assert!((hit.t - 2.0).abs() < 1e-6 && hit.face == 5);
        let above = Ray::new(Vec3::new(3.0, 0.0, 1.5), Vec3::new(-1.0, 0.0, 0.0));
        assert!(cyl.intersect(&above, f32::INFINITY).is_none());
    }
}
