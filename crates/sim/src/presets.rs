//! Furnished rooms: three hand-laid presets and seeded random rooms.

use crate::geometry::{Aabb, Vec3};
use crate::rng::Rng;
use crate::scene::{class, colors, Scene, SceneBuilder};
use crate::texture::Material;

/// A built-in scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScenePreset {
    /// 5 × 4 m living room: sofa, coffee table, TV cabinet, bookshelf, lamp, chairs, pictures.
    LivingRoom,
    /// 4.2 × 3.8 m bedroom: bed, night stands, dresser, lamp, window, door.
    Bedroom,
    /// 6 × 4.5 m office: desks, chairs, bookshelves, whiteboard, cabinets, boxes.
    Office,
    /// A random furnished room from the seed.
    Random,
}

impl ScenePreset {
    /// Parses `living-room`, `bedroom`, `office`, `random`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "living-room" | "livingroom" | "living_room" => Some(Self::LivingRoom),
            "bedroom" => Some(Self::Bedroom),
            "office" => Some(Self::Office),
            "random" => Some(Self::Random),
            _ => None,
        }
    }

    /// The preset's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::LivingRoom => "living-room",
            Self::Bedroom => "bedroom",
            Self::Office => "office",
            Self::Random => "random",
        }
    }

    /// Builds the scene; `seed` varies textures (and, for `Random`, the whole room).
    pub fn build(self, seed: u64) -> Scene {
        match self {
            Self::LivingRoom => living_room(seed),
            Self::Bedroom => bedroom(seed),
            Self::Office => office(seed),
            Self::Random => random_room(seed),
        }
    }
}

fn free(min: [f32; 3], max: [f32; 3]) -> Aabb {
    Aabb {
        min: Vec3::new(min[0], min[1], min[2]),
        max: Vec3::new(max[0], max[1], max[2]),
    }
}

fn living_room(seed: u64) -> Scene {
    let floor = Material::Wood {
        light: colors::OAK_LIGHT,
        dark: colors::OAK_DARK,
    };
    let mut b = SceneBuilder::room(
        "living-room",
        [5.0, 4.0, 2.6],
        [0.82, 0.78, 0.68],
        floor,
        seed,
    );
    b.sofa(0.3, 1.0, 0.9, 2.1, 0, [0.35, 0.42, 0.55]);
    b.table(1.6, 1.5, 0.9, 0.6, 0.42, class::TABLE);
    b.block(
        [4.45, 1.0, 0.0],
        [4.95, 2.8, 0.55],
        class::CABINET,
        Material::Wood {
            light: colors::WALNUT,
            dark: colors::OAK_DARK,
        },
    );
    b.block(
        [4.6, 1.4, 0.55],
        [4.68, 2.4, 1.15],
        class::TELEVISION,
        Material::Screen,
    );
    b.bookshelf(1.2, 3.6, 1.2, 0.35, 1.9, 2);
    b.bookshelf(2.5, 3.6, 0.8, 0.35, 1.6, 2);
    b.floor_lamp(0.4, 3.5, 1.7);
    b.chair(3.4, 0.35, 3, [0.6, 0.25, 0.2]);
    b.chair(2.5, 0.35, 3, [0.6, 0.25, 0.2]);
    b.table(2.4, 0.05, 1.6, 0.3, 0.75, class::TABLE);
    b.block(
        [1.5, 1.25, 0.0],
        [2.7, 2.35, 0.01],
        class::FLOOR_MAT,
        Material::Fabric {
            color: [0.6, 0.2, 0.25],
        },
    );
    b.on_wall(
        0,
        1.2,
        1.2,
        1.0,
        0.7,
        0.02,
        class::PICTURE,
        Material::Poster,
    );
    b.on_wall(2, 0.6, 1.0, 1.4, 1.2, 0.03, class::WINDOW, Material::Window);
    b.on_wall(
        1,
        3.1,
        0.0,
        0.85,
        2.05,
        0.03,
        class::DOOR,
        Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::WALNUT,
        },
    );
    b.on_wall(
        3,
        3.6,
        1.2,
        0.7,
        0.5,
        0.02,
        class::PICTURE,
        Material::Poster,
    );
    b.on_wall(
        1,
        0.3,
        1.3,
        0.5,
        0.6,
        0.02,
        class::PICTURE,
        Material::Poster,
    );
    b.block(
        [3.0, 3.4, 0.0],
        [3.4, 3.8, 0.35],
        class::BOX,
        Material::Poster,
    );
    b.build(free([1.2, 0.9, 1.0], [4.0, 3.1, 1.8]))
}

fn bedroom(seed: u64) -> Scene {
    let floor = Material::Tiles {
        color: [0.75, 0.72, 0.66],
        size_m: 0.4,
    };
    let mut b = SceneBuilder::room("bedroom", [4.2, 3.8, 2.5], [0.70, 0.78, 0.82], floor, seed);
    b.bed(0.0, 1.0, 2.1, 1.6, 0);
    b.block(
        [0.05, 0.45, 0.0],
        [0.5, 0.95, 0.55],
        class::NIGHT_STAND,
        Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::OAK_DARK,
        },
    );
    b.block(
        [0.05, 2.65, 0.0],
        [0.5, 3.15, 0.55],
        class::NIGHT_STAND,
        Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::OAK_DARK,
        },
    );
    b.floor_lamp(0.3, 3.45, 1.5);
    b.block(
        [3.6, 0.8, 0.0],
        [4.15, 2.3, 1.1],
        class::DRESSER,
        Material::Wood {
            light: colors::WALNUT,
            dark: colors::OAK_DARK,
        },
    );
    b.on_wall(2, 1.4, 0.9, 1.3, 1.2, 0.03, class::WINDOW, Material::Window);
    b.on_wall(
        3,
        2.9,
        0.0,
        0.85,
        2.05,
        0.03,
        class::DOOR,
        Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::WALNUT,
        },
    );
    b.on_wall(
        0,
        1.2,
        1.3,
        1.4,
        0.8,
        0.02,
        class::PICTURE,
        Material::Poster,
    );
    b.on_wall(
        1,
        2.6,
        1.2,
        0.6,
        0.8,
        0.02,
        class::PICTURE,
        Material::Poster,
    );
    b.chair(3.0, 3.2, 3, [0.3, 0.5, 0.35]);
    b.bookshelf(1.6, 3.45, 0.9, 0.33, 1.2, 2);
    b.block(
        [2.5, 0.1, 0.0],
        [3.0, 0.5, 0.4],
        class::BOX,
        Material::Poster,
    );
    b.build(free([2.3, 0.9, 1.0], [3.4, 2.9, 1.7]))
}

fn office(seed: u64) -> Scene {
    let floor = Material::Tiles {
        color: [0.55, 0.57, 0.6],
        size_m: 0.5,
    };
    let mut b = SceneBuilder::room("office", [6.0, 4.5, 2.8], [0.9, 0.9, 0.86], floor, seed);
    for k in 0..3 {
        let x = 0.4 + 1.8 * k as f32;
        b.table(x, 0.05, 1.4, 0.7, 0.74, class::DESK);
        b.chair(x + 0.5, 0.85, 3, [0.15, 0.2, 0.3]);
        b.block(
            [x + 0.4, 0.2, 0.74],
            [x + 1.0, 0.25, 1.12],
            class::TELEVISION,
            Material::Screen,
        );
    }
    b.bookshelf(0.4, 4.1, 1.4, 0.38, 2.0, 2);
    b.bookshelf(1.9, 4.1, 1.4, 0.38, 2.0, 2);
    b.on_wall(
        3,
        3.6,
        0.9,
        1.8,
        1.1,
        0.02,
        class::WHITEBOARD,
        Material::Paint {
            color: [0.97, 0.97, 0.97],
        },
    );
    b.block(
        [5.4, 1.3, 0.0],
        [5.95, 2.1, 1.3],
        class::CABINET,
        Material::Metal {
            color: colors::STEEL,
        },
    );
    b.block(
        [5.4, 2.2, 0.0],
        [5.95, 3.0, 1.3],
        class::CABINET,
        Material::Metal {
            color: colors::STEEL,
        },
    );
    b.on_wall(0, 1.2, 0.8, 2.0, 1.3, 0.03, class::WINDOW, Material::Window);
    b.on_wall(
        1,
        3.4,
        0.0,
        0.9,
        2.1,
        0.03,
        class::DOOR,
        Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::WALNUT,
        },
    );
    b.floor_lamp(5.6, 0.4, 1.8);
    for k in 0..4 {
        let x = 3.6 + 0.45 * k as f32;
        b.block(
            [x, 3.9, 0.0],
            [x + 0.35, 4.35, 0.3 + 0.1 * k as f32],
            class::BOX,
            Material::Poster,
        );
    }
    b.table(2.4, 2.0, 1.2, 0.8, 0.74, class::TABLE);
    b.chair(2.0, 2.2, 0, [0.5, 0.1, 0.1]);
    b.build(free([1.0, 1.2, 1.0], [5.0, 3.5, 1.9]))
}

/// Room size range for random rooms, metres (x, y).
const RANDOM_ROOM_SIZE_M: ([f32; 2], [f32; 2]) = ([3.6, 6.5], [3.2, 5.5]);

fn random_room(seed: u64) -> Scene {
    let mut rng = Rng::stream(seed, 0x5EED);
    let sx = rng.range(
        f64::from(RANDOM_ROOM_SIZE_M.0[0]),
        f64::from(RANDOM_ROOM_SIZE_M.0[1]),
    ) as f32;
    let sy = rng.range(
        f64::from(RANDOM_ROOM_SIZE_M.1[0]),
        f64::from(RANDOM_ROOM_SIZE_M.1[1]),
    ) as f32;
    let sz = rng.range(2.4, 3.0) as f32;
    let wall = [
        rng.range(0.6, 0.95) as f32,
        rng.range(0.6, 0.95) as f32,
        rng.range(0.6, 0.9) as f32,
    ];
    let floor = if rng.uniform() < 0.5 {
        Material::Wood {
            light: colors::OAK_LIGHT,
            dark: colors::OAK_DARK,
        }
    } else {
        Material::Tiles {
            color: [0.7, 0.68, 0.62],
            size_m: rng.range(0.3, 0.6) as f32,
        }
    };
    let mut b = SceneBuilder::room(&format!("random-{seed}"), [sx, sy, sz], wall, floor, seed);
    // Furniture goes in a band along the walls; the centre stays free for the camera.
    let band = 0.9f32;
    // Walk each wall, placing pieces side by side with random gaps.
    for wall_side in 0..4u8 {
        let length = if wall_side < 2 { sy } else { sx };
        let mut a = 0.2 + rng.range(0.0, 0.4) as f32;
        while a < length - 0.8 {
            let kind = rng.below(6);
            let w = rng.range(0.6, 1.4) as f32;
            if a + w > length - 0.2 {
                break;
            }
            // Footprint rectangle against this wall.
            let d = match kind {
                0 => 0.35,
                1 => 0.5,
                _ => rng.range(0.4, f64::from(band) - 0.1) as f32,
            };
            let (x0, y0, x1, y1) = match wall_side {
                0 => (0.02, a, d, a + w),
                1 => (sx - d, a, sx - 0.02, a + w),
                2 => (a, 0.02, a + w, d),
                _ => (a, sy - d, a + w, sy - 0.02),
            };
            let open = match wall_side {
                0 => 1,
                1 => 0,
                2 => 3,
                _ => 2,
            };
            match kind {
                0 => b.bookshelf(x0, y0, x1 - x0, y1 - y0, rng.range(1.2, 2.1) as f32, open),
                1 => {
                    b.block(
                        [x0, y0, 0.0],
                        [x1, y1, rng.range(0.5, 1.2) as f32],
                        class::CABINET,
                        Material::Wood {
                            light: colors::WALNUT,
                            dark: colors::OAK_DARK,
                        },
                    );
                }
                2 => b.table(
                    x0,
                    y0,
                    x1 - x0,
                    y1 - y0,
                    rng.range(0.45, 0.78) as f32,
                    class::TABLE,
                ),
                3 => {
                    let cx = (x0 + x1) / 2.0;
                    let cy = (y0 + y1) / 2.0;
                    b.floor_lamp(cx, cy, rng.range(1.3, 1.8) as f32);
                }
                4 => {
                    let back = match wall_side {
                        0 => 0,
                        1 => 1,
                        2 => 2,
                        _ => 3,
                    };
                    b.chair(
                        x0.min(x1 - 0.44),
                        y0.min(y1 - 0.44),
                        back,
                        [rng.range(0.1, 0.8) as f32, 0.3, 0.4],
                    );
                }
                _ => {
                    b.block(
                        [x0, y0, 0.0],
                        [
                            x0 + (x1 - x0) * 0.5,
                            y0 + (y1 - y0) * 0.6,
                            rng.range(0.2, 0.5) as f32,
                        ],
                        class::BOX,
                        Material::Poster,
                    );
                }
            }
            // Something on the wall above it, half the time.
            if rng.uniform() < 0.5 {
                let label_material = if rng.uniform() < 0.7 {
                    (class::PICTURE, Material::Poster)
                } else {
                    (class::WINDOW, Material::Window)
                };
                b.on_wall(
                    wall_side,
                    a + 0.1,
                    1.35,
                    (w - 0.2).max(0.3),
                    0.6,
                    0.02,
                    label_material.0,
                    label_material.1,
                );
            }
            a += w + rng.range(0.15, 0.6) as f32;
        }
    }
    b.build(free(
        [band + 0.3, band + 0.3, 1.0],
        [sx - band - 0.3, sy - band - 0.3, 1.8],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Presets and random rooms have furniture, and their free space holds no solid.
    #[test]
    fn presets_have_furniture_and_free_space() {
        for preset in [
            ScenePreset::LivingRoom,
            ScenePreset::Bedroom,
            ScenePreset::Office,
            ScenePreset::Random,
        ] {
            let scene = preset.build(3);
            assert!(
                scene.objects().len() > 25,
                "{}: {}",
                scene.name(),
                scene.objects().len()
            );
            let f = scene.free_space();
            for i in 0..=10 {
                for j in 0..=10 {
                    for k in 0..=4 {
                        let p = Vec3::new(
                            f.min.x + (f.max.x - f.min.x) * i as f32 / 10.0,
                            f.min.y + (f.max.y - f.min.y) * j as f32 / 10.0,
                            f.min.z + (f.max.z - f.min.z) * k as f32 / 4.0,
                        );
                        assert!(!scene.is_solid(&p, 0.0), "{}: {p:?} is solid", scene.name());
                    }
                }
            }
        }
    }

    /// Different seeds give different random rooms; the same seed the same one.
    #[test]
    fn random_rooms_follow_the_seed() {
        let a = ScenePreset::Random.build(1);
        let b = ScenePreset::Random.build(1);
        let c = ScenePreset::Random.build(2);
        assert_eq!(a.objects(), b.objects());
        assert_ne!(a.objects(), c.objects());
    }
}
