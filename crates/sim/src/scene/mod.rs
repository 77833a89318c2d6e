//! Labelled scenes: rooms of walls, floor and ceiling furnished with objects built from
//! primitives, each carrying a SUN RGB-D 37 class, an instance id and a material.
//!
//! World frame: z up, metres, the room's floor corner at the origin. Walls, floor and ceiling
//! are solid slabs just outside the room's interior box, so every ray from inside hits
//! something and "outside the room" is "inside a slab".

use pvmap_semantics::LabelSet;

use crate::bvh::Bvh;
use crate::geometry::{Aabb, Hit, Ray, Shape, Vec3};
use crate::texture::{Material, Rgb};

/// Thickness of wall, floor and ceiling slabs, in metres.
pub const SLAB_THICKNESS_M: f32 = 0.2;

/// SUN RGB-D 37 class ids (index into [`LabelSet::sun_rgbd_37`]), checked against the names
/// by a test.
#[allow(missing_docs)]
pub mod class {
    pub const WALL: u16 = 1;
    pub const FLOOR: u16 = 2;
    pub const CABINET: u16 = 3;
    pub const BED: u16 = 4;
    pub const CHAIR: u16 = 5;
    pub const SOFA: u16 = 6;
    pub const TABLE: u16 = 7;
    pub const DOOR: u16 = 8;
    pub const WINDOW: u16 = 9;
    pub const BOOKSHELF: u16 = 10;
    pub const PICTURE: u16 = 11;
    pub const DESK: u16 = 14;
    pub const DRESSER: u16 = 17;
    pub const PILLOW: u16 = 18;
    pub const FLOOR_MAT: u16 = 20;
    pub const CEILING: u16 = 22;
    pub const BOOKS: u16 = 23;
    pub const TELEVISION: u16 = 25;
    pub const BOX: u16 = 29;
    pub const WHITEBOARD: u16 = 30;
    pub const NIGHT_STAND: u16 = 32;
    pub const LAMP: u16 = 35;
}

/// One primitive of the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneObject {
    /// Geometry.
    pub shape: Shape,
    /// SUN RGB-D 37 class id.
    pub label: u16,
    /// Object instance id (parts of one piece of furniture share it); 0 is never used.
    pub instance: u16,
    /// Surface material.
    pub material: Material,
    /// Texture seed.
    pub texture_seed: u64,
}

/// A point light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Position in the world.
    pub position: Vec3,
    /// Intensity (unitless; 1 is a bright room light at 1 m).
    pub intensity: f32,
}

/// A scene ready to render.
#[derive(Debug, Clone)]
pub struct Scene {
    name: String,
    objects: Vec<SceneObject>,
    /// The six room slabs, indexed by the face of the interior box a ray leaves through
    /// (0 −x, 1 +x, 2 −y, 3 +y, 4 floor, 5 ceiling). They are tested analytically, not in
    /// the BVH, since they bound everything.
    shell: [usize; 6],
    /// BVH over every other object; `bvh_objects[i]` is the object of BVH shape `i`.
    bvh: Bvh,
    bvh_objects: Vec<usize>,
    lights: Vec<Light>,
    interior: Aabb,
    free_space: Aabb,
}

impl Scene {
    /// The scene's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The objects, by index.
    pub fn objects(&self) -> &[SceneObject] {
        &self.objects
    }

    /// The lights.
    pub fn lights(&self) -> &[Light] {
        &self.lights
    }

    /// The room's interior box (free space is inside it).
    pub fn interior(&self) -> Aabb {
        self.interior
    }

    /// A box of furniture-free space where cameras may move.
    pub fn free_space(&self) -> Aabb {
        self.free_space
    }

    /// The nearest object the ray hits, and where.
    pub fn intersect(&self, ray: &Ray) -> Option<(usize, Hit)> {
        let shell = self.shell_hit(ray);
        let limit = shell.map_or(f32::INFINITY, |(_, h)| h.t);
        match self.bvh.intersect(ray, limit) {
            Some((i, hit)) => Some((self.bvh_objects[i], hit)),
            None => shell,
        }
    }

    /// Where a ray from inside the room leaves the interior box: the wall, floor or ceiling.
    pub(crate) fn shell_hit(&self, ray: &Ray) -> Option<(usize, Hit)> {
        let b = &self.interior;
        let mut best = (f32::INFINITY, 0usize);
        for k in 0..3 {
            let d = ray.direction[k];
            if d == 0.0 {
                continue;
            }
            let (plane, face) = if d > 0.0 {
                (b.max[k], 2 * k + 1)
            } else {
                (b.min[k], 2 * k)
            };
            let t = (plane - ray.origin[k]) * ray.inverse_direction[k];
            if t < best.0 {
                best = (t, face);
            }
        }
        let (t, face) = best;
        if !(t.is_finite() && t > 0.0) {
            return None;
        }
        let axis = face / 2;
        let mut normal = Vec3::zeros();
        normal[axis] = if face % 2 == 0 { 1.0 } else { -1.0 };
        let p = ray.at(t);
        let uv = match axis {
            0 => [p.y, p.z],
            1 => [p.x, p.z],
            _ => [p.x, p.y],
        };
        Some((
            self.shell[face],
            Hit {
                t,
                normal,
                uv,
                face: face as u8,
            },
        ))
    }

    /// The objects inside the room (everything but the six slabs).
    pub(crate) fn interior_objects(&self) -> &[usize] {
        &self.bvh_objects
    }

    /// Whether `p` is inside a solid object (more than `margin` deep) or outside the room.
    pub fn is_solid(&self, p: &Vec3, margin: f32) -> bool {
        !self.interior.contains(p) || self.bvh.contains(p, margin)
    }
}

/// Four legs of a table or chair.
#[derive(Debug, Clone, Copy)]
struct Legs {
    /// Distance of each leg's axis from the footprint's edges, metres.
    inset: f32,
    /// Leg radius, metres.
    radius: f32,
    /// Leg height, metres.
    height: f32,
    /// Leg colour.
    color: Rgb,
}

/// Builds scenes from furniture helpers.
#[derive(Debug, Clone)]
pub struct SceneBuilder {
    name: String,
    objects: Vec<SceneObject>,
    lights: Vec<Light>,
    interior: Aabb,
    next_instance: u16,
    seed: u64,
}

/// Common material colours.
pub mod colors {
    use super::Rgb;
    /// Warm white paint.
    pub const WHITE: Rgb = [0.88, 0.86, 0.80];
    /// Light oak.
    pub const OAK_LIGHT: Rgb = [0.78, 0.60, 0.38];
    /// Dark oak.
    pub const OAK_DARK: Rgb = [0.45, 0.30, 0.16];
    /// Walnut.
    pub const WALNUT: Rgb = [0.36, 0.22, 0.12];
    /// Brushed steel.
    pub const STEEL: Rgb = [0.62, 0.63, 0.66];
    /// Black plastic.
    pub const BLACK: Rgb = [0.10, 0.10, 0.11];
}

fn cuboid(min: [f32; 3], max: [f32; 3]) -> Shape {
    Shape::Cuboid(Aabb {
        min: Vec3::new(min[0], min[1], min[2]),
        max: Vec3::new(max[0], max[1], max[2]),
    })
}

/// A slab `thickness` thick standing against one side of the footprint `[x, x + w] × [y, y + d]`
/// from `z0` to `z1`: side 0 is x = x, 1 is x = x + w, 2 is y = y, anything else y = y + d
/// (chair and sofa backs, headboards).
#[allow(clippy::too_many_arguments)]
fn side_slab(x: f32, y: f32, w: f32, d: f32, side: u8, thickness: f32, z0: f32, z1: f32) -> Shape {
    match side {
        0 => cuboid([x, y, z0], [x + thickness, y + d, z1]),
        1 => cuboid([x + w - thickness, y, z0], [x + w, y + d, z1]),
        2 => cuboid([x, y, z0], [x + w, y + thickness, z1]),
        _ => cuboid([x, y + d - thickness, z0], [x + w, y + d, z1]),
    }
}

impl SceneBuilder {
    /// An empty room of `size` (x, y, z) metres with the given wall, floor and ceiling looks.
    pub fn room(name: &str, size: [f32; 3], wall: Rgb, floor: Material, seed: u64) -> Self {
        let [sx, sy, sz] = size;
        let mut b = Self {
            name: name.to_string(),
            objects: Vec::new(),
            lights: Vec::new(),
            interior: Aabb {
                min: Vec3::zeros(),
                max: Vec3::new(sx, sy, sz),
            },
            next_instance: 1,
            seed,
        };
        let t = SLAB_THICKNESS_M;
        let paint = Material::Paint { color: wall };
        let walls = [
            cuboid([-t, -t, -t], [0.0, sy + t, sz + t]),
            cuboid([sx, -t, -t], [sx + t, sy + t, sz + t]),
            cuboid([-t, -t, -t], [sx + t, 0.0, sz + t]),
            cuboid([-t, sy, -t], [sx + t, sy + t, sz + t]),
        ];
        for w in walls {
            let instance = b.new_instance();
            b.push(w, class::WALL, instance, paint);
        }
        let instance = b.new_instance();
        b.push(
            cuboid([-t, -t, -t], [sx + t, sy + t, 0.0]),
            class::FLOOR,
            instance,
            floor,
        );
        let instance = b.new_instance();
        b.push(
            cuboid([-t, -t, sz], [sx + t, sy + t, sz + t]),
            class::CEILING,
            instance,
            Material::Paint {
                color: [0.93, 0.93, 0.92],
            },
        );
        b.lights.push(Light {
            position: Vec3::new(sx * 0.35, sy * 0.4, sz - 0.3),
            intensity: 1.6,
        });
        b.lights.push(Light {
            position: Vec3::new(sx * 0.7, sy * 0.65, sz - 0.3),
            intensity: 1.1,
        });
        b
    }

    /// A fresh instance id.
    pub fn new_instance(&mut self) -> u16 {
        let id = self.next_instance;
        self.next_instance = self.next_instance.saturating_add(1);
        id
    }

    /// Adds one primitive.
    pub fn push(&mut self, shape: Shape, label: u16, instance: u16, material: Material) {
        let texture_seed = self
            .seed
            .wrapping_mul(0x9E37_79B9)
            .wrapping_add(self.objects.len() as u64);
        self.objects.push(SceneObject {
            shape,
            label,
            instance,
            material,
            texture_seed,
        });
    }

    fn interior_size(&self) -> Vec3 {
        self.interior.max - self.interior.min
    }

    /// A table: a top and four thin legs. `(x, y)` is the footprint's minimum corner.
    pub fn table(&mut self, x: f32, y: f32, w: f32, d: f32, h: f32, label: u16) {
        let id = self.new_instance();
        let wood = Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::OAK_DARK,
        };
        self.push(cuboid([x, y, h - 0.04], [x + w, y + d, h]), label, id, wood);
        let r = 0.025;
        let legs = Legs {
            inset: 0.06,
            radius: r,
            height: h - 0.04,
            color: colors::STEEL,
        };
        self.legs([x, y, x + w, y + d], legs, label, id);
    }

    /// A chair: seat, back (on the side `back` = 0 −x, 1 +x, 2 −y, 3 +y) and four thin legs.
    pub fn chair(&mut self, x: f32, y: f32, back: u8, fabric: Rgb) {
        let id = self.new_instance();
        let (w, seat_h) = (0.44, 0.45);
        let cloth = Material::Fabric { color: fabric };
        self.push(
            cuboid([x, y, seat_h - 0.05], [x + w, y + w, seat_h]),
            class::CHAIR,
            id,
            cloth,
        );
        let back_box = side_slab(x, y, w, w, back, 0.05, seat_h, seat_h + 0.45);
        self.push(back_box, class::CHAIR, id, cloth);
        let legs = Legs {
            inset: 0.03,
            radius: 0.015,
            height: seat_h - 0.05,
            color: colors::BLACK,
        };
        self.legs([x, y, x + w, y + w], legs, class::CHAIR, id);
    }

    /// Four metal legs standing at the corners of the footprint `[x0, y0, x1, y1]`.
    fn legs(&mut self, footprint: [f32; 4], legs: Legs, label: u16, id: u16) {
        let [x0, y0, x1, y1] = footprint;
        let i = legs.inset;
        for (lx, ly) in [
            (x0 + i, y0 + i),
            (x1 - i, y0 + i),
            (x0 + i, y1 - i),
            (x1 - i, y1 - i),
        ] {
            self.push(
                Shape::Cylinder {
                    centre_xy: [lx, ly],
                    radius: legs.radius,
                    z_min: 0.0,
                    z_max: legs.height,
                },
                label,
                id,
                Material::Metal { color: legs.color },
            );
        }
    }

    /// A sofa against a wall, its back on side `back` (as for [`SceneBuilder::chair`]), with
    /// two pillows.
    pub fn sofa(&mut self, x: f32, y: f32, w: f32, d: f32, back: u8, fabric: Rgb) {
        let id = self.new_instance();
        let cloth = Material::Fabric { color: fabric };
        self.push(
            cuboid([x, y, 0.0], [x + w, y + d, 0.42]),
            class::SOFA,
            id,
            cloth,
        );
        let along_x = back >= 2;
        let back_box = side_slab(x, y, w, d, back, 0.2, 0.42, 0.85);
        self.push(back_box, class::SOFA, id, cloth);
        let (arm1, arm2) = if along_x {
            (
                cuboid([x, y, 0.42], [x + 0.18, y + d, 0.62]),
                cuboid([x + w - 0.18, y, 0.42], [x + w, y + d, 0.62]),
            )
        } else {
            (
                cuboid([x, y, 0.42], [x + w, y + 0.18, 0.62]),
                cuboid([x, y + d - 0.18, 0.42], [x + w, y + d, 0.62]),
            )
        };
        self.push(arm1, class::SOFA, id, cloth);
        self.push(arm2, class::SOFA, id, cloth);
        for k in 0..2 {
            let pid = self.new_instance();
            let f = 0.28 + 0.38 * k as f32;
            let pillow = match back {
                0 => cuboid(
                    [x + 0.2, y + f * d - 0.2, 0.42],
                    [x + 0.34, y + f * d + 0.2, 0.8],
                ),
                1 => cuboid(
                    [x + w - 0.34, y + f * d - 0.2, 0.42],
                    [x + w - 0.2, y + f * d + 0.2, 0.8],
                ),
                2 => cuboid(
                    [x + f * w - 0.2, y + 0.2, 0.42],
                    [x + f * w + 0.2, y + 0.34, 0.8],
                ),
                _ => cuboid(
                    [x + f * w - 0.2, y + d - 0.34, 0.42],
                    [x + f * w + 0.2, y + d - 0.2, 0.8],
                ),
            };
            self.push(
                pillow,
                class::PILLOW,
                pid,
                Material::Fabric {
                    color: [0.85, 0.7, 0.3],
                },
            );
        }
    }

    /// A bed with frame, mattress, headboard on side `head` (0 −x … 3 +y) and a pillow.
    pub fn bed(&mut self, x: f32, y: f32, w: f32, l: f32, head: u8) {
        let id = self.new_instance();
        let wood = Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::WALNUT,
        };
        self.push(
            cuboid([x, y, 0.0], [x + w, y + l, 0.3]),
            class::BED,
            id,
            wood,
        );
        self.push(
            cuboid(
                [x + 0.03, y + 0.03, 0.3],
                [x + w - 0.03, y + l - 0.03, 0.52],
            ),
            class::BED,
            id,
            Material::Fabric {
                color: [0.7, 0.75, 0.85],
            },
        );
        let headboard = side_slab(x, y, w, l, head, 0.06, 0.3, 1.05);
        self.push(headboard, class::BED, id, wood);
        let pid = self.new_instance();
        let pillow = match head {
            0 => cuboid([x + 0.1, y + 0.15, 0.52], [x + 0.45, y + l - 0.15, 0.64]),
            1 => cuboid(
                [x + w - 0.45, y + 0.15, 0.52],
                [x + w - 0.1, y + l - 0.15, 0.64],
            ),
            2 => cuboid([x + 0.15, y + 0.1, 0.52], [x + w - 0.15, y + 0.45, 0.64]),
            _ => cuboid(
                [x + 0.15, y + l - 0.45, 0.52],
                [x + w - 0.15, y + l - 0.1, 0.64],
            ),
        };
        self.push(
            pillow,
            class::PILLOW,
            pid,
            Material::Fabric {
                color: [0.95, 0.95, 0.92],
            },
        );
    }

    /// A bookshelf (back, sides, shelves) filled with books, open on side `open`
    /// (0 −x, 1 +x, 2 −y, 3 +y).
    pub fn bookshelf(&mut self, x: f32, y: f32, w: f32, d: f32, h: f32, open: u8) {
        let id = self.new_instance();
        let wood = Material::Wood {
            light: colors::OAK_DARK,
            dark: colors::WALNUT,
        };
        let along_x = open >= 2;
        let board = 0.025;
        // Back panel and two sides.
        let (back, side1, side2) = match open {
            0 => (
                cuboid([x + w - board, y, 0.0], [x + w, y + d, h]),
                cuboid([x, y, 0.0], [x + w, y + board, h]),
                cuboid([x, y + d - board, 0.0], [x + w, y + d, h]),
            ),
            1 => (
                cuboid([x, y, 0.0], [x + board, y + d, h]),
                cuboid([x, y, 0.0], [x + w, y + board, h]),
                cuboid([x, y + d - board, 0.0], [x + w, y + d, h]),
            ),
            2 => (
                cuboid([x, y + d - board, 0.0], [x + w, y + d, h]),
                cuboid([x, y, 0.0], [x + board, y + d, h]),
                cuboid([x + w - board, y, 0.0], [x + w, y + d, h]),
            ),
            _ => (
                cuboid([x, y, 0.0], [x + w, y + board, h]),
                cuboid([x, y, 0.0], [x + board, y + d, h]),
                cuboid([x + w - board, y, 0.0], [x + w, y + d, h]),
            ),
        };
        for s in [back, side1, side2] {
            self.push(s, class::BOOKSHELF, id, wood);
        }
        let shelves = 4;
        let gap = h / shelves as f32;
        for k in 0..=shelves {
            let z = (k as f32 * gap).min(h - board);
            self.push(
                cuboid([x, y, z], [x + w, y + d, z + board]),
                class::BOOKSHELF,
                id,
                wood,
            );
            if k < shelves {
                let book_h = gap * 0.7;
                let bid = self.new_instance();
                let (inset_a, inset_b) = (board + 0.01, 0.04);
                let books = if along_x {
                    cuboid(
                        [x + inset_a, y + inset_b, z + board],
                        [x + w - inset_a, y + d - inset_b, z + board + book_h],
                    )
                } else {
                    cuboid(
                        [x + inset_b, y + inset_a, z + board],
                        [x + w - inset_b, y + d - inset_a, z + board + book_h],
                    )
                };
                self.push(books, class::BOOKS, bid, Material::Books);
            }
        }
    }

    /// A box-shaped piece of furniture (cabinet, dresser, night stand, …) in wood.
    pub fn block(&mut self, min: [f32; 3], max: [f32; 3], label: u16, material: Material) -> u16 {
        let id = self.new_instance();
        self.push(cuboid(min, max), label, id, material);
        id
    }

    /// A floor lamp: base, thin pole and shade, centred at `(x, y)`.
    pub fn floor_lamp(&mut self, x: f32, y: f32, h: f32) {
        let id = self.new_instance();
        let metal = Material::Metal {
            color: colors::BLACK,
        };
        self.push(
            Shape::Cylinder {
                centre_xy: [x, y],
                radius: 0.14,
                z_min: 0.0,
                z_max: 0.03,
            },
            class::LAMP,
            id,
            metal,
        );
        self.push(
            Shape::Cylinder {
                centre_xy: [x, y],
                radius: 0.012,
                z_min: 0.03,
                z_max: h - 0.3,
            },
            class::LAMP,
            id,
            metal,
        );
        self.push(
            Shape::Cylinder {
                centre_xy: [x, y],
                radius: 0.2,
                z_min: h - 0.3,
                z_max: h,
            },
            class::LAMP,
            id,
            Material::Fabric {
                color: [0.95, 0.88, 0.7],
            },
        );
    }

    /// A flat item on a wall: `wall` 0 (x = 0), 1 (x = max), 2 (y = 0), 3 (y = max); `(a, b)`
    /// the horizontal and vertical position of its lower-left corner along the wall, size
    /// `(w, h)`, standing `depth` metres off the wall.
    #[allow(clippy::too_many_arguments)]
    pub fn on_wall(
        &mut self,
        wall: u8,
        a: f32,
        b: f32,
        w: f32,
        h: f32,
        depth: f32,
        label: u16,
        material: Material,
    ) -> u16 {
        let s = self.interior_size();
        let shape = match wall {
            0 => cuboid([0.0, a, b], [depth, a + w, b + h]),
            1 => cuboid([s.x - depth, a, b], [s.x, a + w, b + h]),
            2 => cuboid([a, 0.0, b], [a + w, depth, b + h]),
            _ => cuboid([a, s.y - depth, b], [a + w, s.y, b + h]),
        };
        let id = self.new_instance();
        self.push(shape, label, id, material);
        id
    }

    /// Finishes the scene; `free_space` is where cameras may move.
    pub fn build(self, free_space: Aabb) -> Scene {
        // `room` pushed the slabs first: walls −x, +x, −y, +y, then floor and ceiling.
        let shell = [0, 1, 2, 3, 4, 5];
        let bvh_objects: Vec<usize> = (shell.len()..self.objects.len()).collect();
        let shapes = bvh_objects.iter().map(|&i| self.objects[i].shape).collect();
        Scene {
            name: self.name,
            shell,
            bvh: Bvh::new(shapes),
            bvh_objects,
            objects: self.objects,
            lights: self.lights,
            interior: self.interior,
            free_space,
        }
    }
}

/// Checks that the class constants name the right SUN RGB-D classes.
pub fn class_names_match(labels: &LabelSet) -> bool {
    [
        (class::WALL, "wall"),
        (class::FLOOR, "floor"),
        (class::CABINET, "cabinet"),
        (class::BED, "bed"),
        (class::CHAIR, "chair"),
        (class::SOFA, "sofa"),
        (class::TABLE, "table"),
        (class::DOOR, "door"),
        (class::WINDOW, "window"),
        (class::BOOKSHELF, "bookshelf"),
        (class::PICTURE, "picture"),
        (class::DESK, "desk"),
        (class::DRESSER, "dresser"),
        (class::PILLOW, "pillow"),
        (class::FLOOR_MAT, "floor mat"),
        (class::CEILING, "ceiling"),
        (class::BOOKS, "books"),
        (class::TELEVISION, "television"),
        (class::BOX, "box"),
        (class::WHITEBOARD, "whiteboard"),
        (class::NIGHT_STAND, "night stand"),
        (class::LAMP, "lamp"),
    ]
    .iter()
    .all(|(id, name)| labels.id_of(name) == Some(*id))
}

#[cfg(test)]
mod tests;
