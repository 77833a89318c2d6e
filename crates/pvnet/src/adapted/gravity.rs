//! VoxelNet's points in a gravity-aligned frame estimated from the frame's own geometry.
//!
//! In the camera frame a floor seen by a rolled or pitched camera is a tilted plane at an
//! arbitrary offset, so a VoxelNet trained on camera-frame points learns where its training
//! cameras happened to point. Indoor scenes carry their own gravity: floors, table tops and
//! ceilings are perpendicular to it, walls and cabinet fronts parallel. [`estimate_up`] finds
//! it the way Gupta et al. (CVPR 2013, "Perceptual organization and recognition of indoor
//! scenes from RGB-D images") do: start from the camera's up (`−y`, the image's rows grow
//! down), then repeatedly take the surface normals within `θ` of the current estimate
//! (horizontal surfaces) and those within `θ` of perpendicular to it (vertical surfaces), and
//! solve for the direction most parallel to the first and most perpendicular to the second:
//! the eigenvector of the least eigenvalue of `Σ_⊥ n nᵀ − Σ_∥ n nᵀ`; `θ` tightens from 45° to
//! 15°.
//!
//! [`gravity_align`] rewrites a grid's points in the frame `x` = the camera's `x` made
//! horizontal, `y` = up, `z = x × y`, with the height measured from the frame's lowest points
//! (the [`FLOOR_QUANTILE`] of the heights: the floor when it is in view), metres throughout.
//! Normals come from the grid's neighbours (the cells left/right and above/below), where all
//! four have depth and lie on one surface (depth steps under [`SURFACE_STEP`] of the depth).
//!
//! [`surface_features`] goes one step further and keeps only what carries from one room to
//! another: the normal's component along up (oriented toward the camera: +1 on a floor or a
//! table top, −1 on a ceiling, 0 on a wall; 0 where the cell has no normal), the height above
//! the frame's lowest points, and the horizontal distance from the camera. Positions along the
//! floor, which say where the training cameras stood rather than what a surface is, are gone.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

use crate::data::CpuGrid;

/// The share of the lowest heights that stands for the floor.
pub const FLOOR_QUANTILE: f32 = 0.02;

/// The largest relative depth step between a cell and its neighbours for them to share a
/// surface (normals are not taken across it).
pub const SURFACE_STEP: f32 = 0.05;

/// The least number of normals the estimate needs; with fewer the camera's up stands.
const MIN_NORMALS: usize = 32;

fn point(cloud: &CpuGrid, k: usize) -> Option<Vector3<f32>> {
    let n = cloud.valid.len();
    (cloud.valid.get(k).copied().unwrap_or(0.0) > 0.0).then(|| {
        Vector3::new(
            cloud.points[k],
            cloud.points[n + k],
            cloud.points[2 * n + k],
        )
    })
}

/// Unit surface normals of the grid's cells that have them (module doc), in the camera frame.
pub fn normals(cloud: &CpuGrid) -> Vec<Vector3<f32>> {
    cell_normals(cloud).into_iter().flatten().collect()
}

/// Each cell's unit surface normal (module doc), in the camera frame and facing the camera;
/// `None` where the cell has none (no depth, a border cell, a depth step).
pub fn cell_normals(cloud: &CpuGrid) -> Vec<Option<Vector3<f32>>> {
    let [rows, cols] = cloud.grid;
    let n = rows * cols;
    if cloud.points.len() != 6 * n || cloud.valid.len() != n || rows < 3 || cols < 3 {
        return vec![None; cloud.valid.len()];
    }
    let mut out = vec![None; n];
    for i in 1..rows - 1 {
        for j in 1..cols - 1 {
            let k = i * cols + j;
            let (Some(c), Some(l), Some(r), Some(u), Some(d)) = (
                point(cloud, k),
                point(cloud, k - 1),
                point(cloud, k + 1),
                point(cloud, k - cols),
                point(cloud, k + cols),
            ) else {
                continue;
            };
            let step = SURFACE_STEP * c.z.abs();
            if [l, r, u, d].iter().any(|p| (p.z - c.z).abs() > step) {
                continue;
            }
            if let Some(normal) = (r - l).cross(&(d - u)).try_normalize(1e-12) {
                // Toward the camera, which sits at the origin.
                out[k] = Some(if normal.dot(&c) > 0.0 {
                    -normal
                } else {
                    normal
                });
            }
        }
    }
    out
}

/// The up direction (unit, camera frame) of the scene the grid sees (module doc); `None` where
/// the grid has too few normals to tell.
pub fn estimate_up(cloud: &CpuGrid) -> Option<Vector3<f32>> {
    estimate_up_from(&normals(cloud))
}

fn estimate_up_from(normals: &[Vector3<f32>]) -> Option<Vector3<f32>> {
    if normals.len() < MIN_NORMALS {
        return None;
    }
    let mut up = Vector3::new(0.0f64, -1.0, 0.0);
    for theta_deg in [45.0f64, 40.0, 35.0, 30.0, 25.0, 20.0, 15.0] {
        let cos_theta = theta_deg.to_radians().cos();
        let sin_theta = theta_deg.to_radians().sin();
        let mut m = Matrix3::<f64>::zeros();
        let (mut parallel, mut perpendicular) = (0usize, 0usize);
        for n in normals {
            let n = n.cast::<f64>();
            let c = n.dot(&up).abs();
            if c > cos_theta {
                m -= n * n.transpose();
                parallel += 1;
            } else if c < sin_theta {
                m += n * n.transpose();
                perpendicular += 1;
            }
        }
        if parallel + perpendicular < MIN_NORMALS {
            break;
        }
        let eigen = SymmetricEigen::new(m);
        let least = eigen
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map(|(i, _)| i)?;
        let mut next: Vector3<f64> = eigen.eigenvectors.column(least).into_owned();
        if next.dot(&up) < 0.0 {
            next = -next;
        }
        up = next.try_normalize(1e-12)?;
    }
    Some(up.cast::<f32>())
}

/// Rewrites the grid's points in the gravity-aligned frame of [`estimate_up`] (module doc);
/// with too few normals the camera's up stands in. Colours and flags stay.
pub fn gravity_align(cloud: &mut CpuGrid) {
    let up = estimate_up(cloud).unwrap_or_else(camera_up);
    let n = cloud.valid.len();
    let Some(floor) = floor_height(cloud, &up) else {
        return;
    };
    let camera_x = Vector3::new(1.0f32, 0.0, 0.0);
    let x = (camera_x - up * camera_x.dot(&up))
        .try_normalize(1e-6)
        .unwrap_or_else(|| Vector3::new(0.0, 0.0, 1.0));
    let z = x.cross(&up);
    for k in 0..n {
        let Some(p) = point(cloud, k) else {
            continue;
        };
        cloud.points[k] = p.dot(&x);
        cloud.points[n + k] = p.dot(&up) - floor;
        cloud.points[2 * n + k] = p.dot(&z);
    }
}

/// The camera's own up (`−y`), the stand-in where a frame has too few normals.
fn camera_up() -> Vector3<f32> {
    Vector3::new(0.0, -1.0, 0.0)
}

/// The [`FLOOR_QUANTILE`] of the grid's heights along `up`; `None` without a valid point (or
/// with a malformed grid).
fn floor_height(cloud: &CpuGrid, up: &Vector3<f32>) -> Option<f32> {
    let n = cloud.valid.len();
    if cloud.points.len() != 6 * n {
        return None;
    }
    let mut heights: Vec<f32> = (0..n)
        .filter_map(|k| point(cloud, k).map(|p| p.dot(up)))
        .collect();
    if heights.is_empty() {
        return None;
    }
    let at = ((heights.len() - 1) as f32 * FLOOR_QUANTILE).round() as usize;
    let (_, floor, _) = heights.select_nth_unstable_by(at, f32::total_cmp);
    Some(*floor)
}

/// Rewrites the grid's points as surface features (module doc): channel 0 the normal's
/// component along [`estimate_up`]'s up (0 without a normal), 1 the height above the frame's
/// lowest points, 2 the horizontal distance from the camera (metres). Colours and flags stay.
pub fn surface_features(cloud: &mut CpuGrid) {
    let normals = cell_normals(cloud);
    let found: Vec<Vector3<f32>> = normals.iter().flatten().copied().collect();
    let up = estimate_up_from(&found).unwrap_or_else(camera_up);
    let n = cloud.valid.len();
    let Some(floor) = floor_height(cloud, &up) else {
        return;
    };
    for k in 0..n {
        let Some(p) = point(cloud, k) else {
            continue;
        };
        let height = p.dot(&up);
        cloud.points[k] = normals
            .get(k)
            .copied()
            .flatten()
            .map_or(0.0, |m| m.dot(&up));
        cloud.points[n + k] = height - floor;
        cloud.points[2 * n + k] = (p - up * height).norm();
    }
}
