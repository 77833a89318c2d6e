//! Procedural surface textures, rich enough for corner detectors (ORB/FAST) to find features.
//!
//! Every texture is a pure function of the surface coordinates `uv` (metres along the face)
//! and a per-object seed, so rendering is deterministic and needs no image files.

use crate::rng::hash3;

/// An RGB colour in `[0, 1]`.
pub type Rgb = [f32; 3];

/// A surface material: a procedural albedo pattern.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    /// Painted plaster: a base colour with soft mottling and fine speckle.
    Paint {
        /// Base colour.
        color: Rgb,
    },
    /// Wood with grain along u and per-plank tint.
    Wood {
        /// Light grain colour.
        light: Rgb,
        /// Dark grain colour.
        dark: Rgb,
    },
    /// Woven fabric: a fine weave plus slubs.
    Fabric {
        /// Thread colour.
        color: Rgb,
    },
    /// Square floor tiles with grout and per-tile tint.
    Tiles {
        /// Tile colour.
        color: Rgb,
        /// Tile edge length in metres.
        size_m: f32,
    },
    /// A poster or painting: random coloured rectangles and discs.
    Poster,
    /// A row of book spines along u.
    Books,
    /// Brushed metal or plastic: nearly uniform with faint streaks.
    Metal {
        /// Colour.
        color: Rgb,
    },
    /// A screen: dark glass with a faint gradient.
    Screen,
    /// A window: bright sky with mullions.
    Window,
}

/// `x.floor()` without a libm call (the baseline x86-64 target has no rounding instruction).
#[inline(always)]
fn floor(x: f32) -> f32 {
    let i = x as i32 as f32;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// The fractional part `x − ⌊x⌋`, in `[0, 1)`.
#[inline(always)]
fn fract(x: f32) -> f32 {
    x - floor(x)
}

/// A smooth periodic wave in `[0, 1]` with period 1 (a cheap stand-in for `0.5 + 0.5 sin`).
#[inline]
fn wave(x: f32) -> f32 {
    let t = (fract(x) - 0.5).abs() * 2.0; // triangle in [0, 1]
    t * t * (3.0 - 2.0 * t)
}

fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        lerp(a[0], b[0], t),
        lerp(a[1], b[1], t),
        lerp(a[2], b[2], t),
    ]
}

fn scale(c: Rgb, s: f32) -> Rgb {
    [c[0] * s, c[1] * s, c[2] * s]
}

/// Smooth 2D value noise in `[0, 1]` with lattice spacing `1 / frequency`.
pub fn value_noise(u: f32, v: f32, frequency: f32, seed: u64) -> f32 {
    let (x, y) = (u * frequency, v * frequency);
    let (xi, yi) = (floor(x), floor(y));
    let (fx, fy) = (x - xi, y - yi);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (i, j) = (xi as i64, yi as i64);
    let a = hash3(i, j, 0, seed);
    let b = hash3(i + 1, j, 0, seed);
    let c = hash3(i, j + 1, 0, seed);
    let d = hash3(i + 1, j + 1, 0, seed);
    lerp(lerp(a, b, sx), lerp(c, d, sx), sy)
}

/// Blocky cell noise in `[0, 1]`: one hash per cell of size `1 / frequency` (for fine grain,
/// where smooth interpolation is invisible and four times dearer).
#[inline]
pub fn cell_noise(u: f32, v: f32, frequency: f32, seed: u64) -> f32 {
    hash3(
        floor(u * frequency) as i64,
        floor(v * frequency) as i64,
        7,
        seed,
    )
}

/// A random colour from a fixed, pleasant palette.
fn palette(h: f32) -> Rgb {
    const COLORS: [Rgb; 8] = [
        [0.80, 0.20, 0.15],
        [0.15, 0.35, 0.70],
        [0.90, 0.75, 0.20],
        [0.20, 0.55, 0.30],
        [0.55, 0.25, 0.55],
        [0.95, 0.95, 0.90],
        [0.10, 0.10, 0.12],
        [0.85, 0.45, 0.20],
    ];
    COLORS[((h * COLORS.len() as f32) as usize).min(COLORS.len() - 1)]
}

impl Material {
    /// The albedo at surface coordinates `uv` of an object with texture seed `seed`.
    pub fn albedo(&self, uv: [f32; 2], seed: u64) -> Rgb {
        let [u, v] = uv;
        match *self {
            Material::Paint { color } => {
                let mottle = value_noise(u, v, 3.0, seed);
                let speckle = cell_noise(u, v, 60.0, seed ^ 1);
                scale(color, 0.82 + 0.22 * mottle + 0.10 * speckle)
            }
            Material::Wood { light, dark } => {
                let plank = floor(v * 6.0);
                let tint = hash3(plank as i64, 0, 1, seed);
                let warp = value_noise(u, v, 4.0, seed ^ 2);
                let w = wave((v * 90.0 + warp * 6.0 + tint * 10.0) / std::f32::consts::TAU);
                let grain = w * w;
                let seam = if fract(v * 6.0) < 0.03 { 0.6 } else { 1.0 };
                scale(mix(light, dark, 0.7 * grain + 0.3 * tint), seam)
            }
            Material::Fabric { color } => {
                let weave = wave(u * 64.0) * wave(v * 64.0);
                let slub = cell_noise(u, v, 25.0, seed);
                let pattern = value_noise(u, v, 5.0, seed ^ 3);
                scale(color, 0.65 + 0.15 * weave + 0.2 * slub + 0.15 * pattern)
            }
            Material::Tiles { color, size_m } => {
                let (tu, tv) = (u / size_m, v / size_m);
                let (fu, fv) = (fract(tu), fract(tv));
                if fu < 0.03 || fv < 0.03 {
                    return [0.35, 0.33, 0.30];
                }
                let tint = hash3(floor(tu) as i64, floor(tv) as i64, 2, seed);
                let speck = cell_noise(u, v, 40.0, seed ^ 4);
                scale(color, 0.75 + 0.25 * tint + 0.12 * speck)
            }
            Material::Poster => {
                // Three layers of randomly placed rectangles and discs in 12 cm cells.
                let mut c: Rgb = [0.92, 0.9, 0.85];
                for layer in 0..3u64 {
                    let cell = 0.12 + 0.08 * layer as f32;
                    let (cu, cv) = (floor(u / cell), floor(v / cell));
                    let (fu, fv) = (fract(u / cell), fract(v / cell));
                    let h = hash3(cu as i64, cv as i64, layer as i64, seed);
                    if h < 0.55 {
                        let shape = hash3(cu as i64, cv as i64, 10 + layer as i64, seed);
                        let inside = if shape < 0.5 {
                            (fu - 0.5).abs() < 0.35 && (fv - 0.5).abs() < 0.25
                        } else {
                            (fu - 0.5).powi(2) + (fv - 0.5).powi(2) < 0.12
                        };
                        if inside {
                            c = palette(hash3(cu as i64, cv as i64, 20 + layer as i64, seed));
                        }
                    }
                }
                c
            }
            Material::Books => {
                // Spines 2–5 cm wide along u, each with a title band.
                let slot = floor(u / 0.035);
                let h = hash3(slot as i64, 0, 3, seed);
                let spine = palette(h);
                let band = fract(v * 7.0 + h * 3.0);
                let edge = fract(u / 0.035) < 0.08;
                if edge {
                    [0.08, 0.06, 0.05]
                } else if band < 0.12 {
                    mix(spine, [0.95, 0.9, 0.6], 0.7)
                } else {
                    scale(spine, 0.8 + 0.2 * cell_noise(u, v, 80.0, seed))
                }
            }
            Material::Metal { color } => {
                let streak = value_noise(u * 0.2, v * 8.0, 30.0, seed);
                scale(color, 0.85 + 0.2 * streak)
            }
            Material::Screen => {
                let g = 0.05 + 0.08 * fract(u * 0.7 + v * 0.3);
                [g, g, g * 1.2]
            }
            Material::Window => {
                let (fu, fv) = (fract(u / 0.45), fract(v / 0.55));
                if fu < 0.06 || fv < 0.06 {
                    [0.92, 0.92, 0.9]
                } else {
                    let cloud = value_noise(u, v, 2.5, seed);
                    mix([0.55, 0.75, 0.95], [0.95, 0.97, 1.0], cloud)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Albedos stay in a displayable range and vary across a surface (not flat colours).
    #[test]
    fn textures_vary_and_stay_in_range() {
        let materials = [
            Material::Paint {
                color: [0.8, 0.8, 0.75],
            },
            Material::Wood {
                light: [0.7, 0.5, 0.3],
                dark: [0.4, 0.25, 0.1],
            },
            Material::Fabric {
                color: [0.3, 0.4, 0.6],
            },
            Material::Tiles {
                color: [0.7, 0.7, 0.65],
                size_m: 0.3,
            },
            Material::Poster,
            Material::Books,
            Material::Metal {
                color: [0.6, 0.6, 0.62],
            },
            Material::Screen,
            Material::Window,
        ];
        for m in materials {
            let samples: Vec<Rgb> = (0..400)
                .map(|i| m.albedo([(i % 20) as f32 * 0.037, (i / 20) as f32 * 0.041], 11))
                .collect();
            assert!(
                samples.iter().flatten().all(|c| (0.0..=1.3).contains(c)),
                "{m:?}"
            );
            let mean: f32 = samples.iter().map(|c| c[0] + c[1] + c[2]).sum::<f32>() / 400.0;
            let var: f32 = samples
                .iter()
                .map(|c| (c[0] + c[1] + c[2] - mean).powi(2))
                .sum::<f32>()
                / 400.0;
            assert!(var > 1e-4, "{m:?} is flat: variance {var}");
        }
    }
}
