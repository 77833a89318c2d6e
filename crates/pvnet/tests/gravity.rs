//! VoxelNet's gravity-aligned points: the up direction estimated from a frame's own normals
//! against an analytic room and against SUN RGB-D's measured tilt of a real frame, and the
//! surface features (normal along up, height, horizontal distance) against the analytic room.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use nalgebra::{Rotation3, Vector3};
use pvmap_core::io::images::{read_depth, read_labels, read_rgb};
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_pvnet::adapted::gravity::{estimate_up, gravity_align, surface_features};
use pvmap_pvnet::adapted::trunk::{cell_pixels, cell_points};
use pvmap_pvnet::data::CpuGrid;

fn degrees_between(a: Vector3<f32>, b: Vector3<f32>) -> f32 {
    a.normalize()
        .dot(&b.normalize())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// The analytic room's planes, in the world frame: `(offset, axis)` for `axis · p = offset`.
const PLANES: [(f32, usize); 4] = [(1.4, 1), (-0.8, 1), (3.0, 2), (2.5, 0)];

/// A room in the camera's convention (y down): floor 1.4 m below the camera, ceiling 0.8 m
/// above, walls at z = 3 m and x = 2.5 m, seen by a camera rolled 20° and pitched 15° down, on
/// a 120 × 160 grid; with each cell's plane (an index into [`PLANES`]; `usize::MAX` for none).
fn tilted_room() -> (CpuGrid, Vector3<f32>, Rotation3<f32>, Vec<usize>) {
    let world_from_camera = Rotation3::from_axis_angle(&Vector3::z_axis(), 20f32.to_radians())
        * Rotation3::from_axis_angle(&Vector3::x_axis(), -15f32.to_radians());
    let (rows, cols, f) = (120usize, 160usize, 80.0f32);
    let n = rows * cols;
    let mut points = vec![0.0f32; 6 * n];
    let mut valid = vec![0.0f32; n];
    let mut plane = vec![usize::MAX; n];
    for i in 0..rows {
        for j in 0..cols {
            let ray = Vector3::new(
                (j as f32 - cols as f32 / 2.0) / f,
                (i as f32 - rows as f32 / 2.0) / f,
                1.0,
            );
            let d = world_from_camera * ray;
            // Nearest positive hit of the planes.
            let (t, hit) = PLANES
                .iter()
                .enumerate()
                .filter(|(_, (o, axis))| d[*axis].abs() > 1e-6 && o / d[*axis] > 0.0)
                .map(|(q, (o, axis))| (o / d[*axis], q))
                .fold(
                    (f32::INFINITY, usize::MAX),
                    |a, b| if b.0 < a.0 { b } else { a },
                );
            if t.is_finite() {
                let k = i * cols + j;
                plane[k] = hit;
                for (ch, v) in (ray * t).iter().enumerate() {
                    points[ch * n + k] = *v;
                }
                valid[k] = 1.0;
            }
        }
    }
    let up_in_camera = world_from_camera.inverse() * Vector3::new(0.0, -1.0, 0.0);
    let grid = CpuGrid {
        points,
        valid,
        grid: [rows, cols],
    };
    (grid, up_in_camera, world_from_camera, plane)
}

#[test]
fn up_of_a_tilted_analytic_room_is_found_and_its_floor_is_at_height_zero() {
    // Expect: the estimate within 0.5° of the room's up in the camera frame (the cells on the
    // creases between planes mix two normals; the rest are exact); after alignment every
    // point's height its analytic height above the floor (the frame's lowest surface), up to
    // what that angle allows.
    let (grid, up, world_from_camera, _) = tilted_room();
    let found = estimate_up(&grid).unwrap();
    assert!(degrees_between(found, up) < 0.5, "{found:?} vs {up:?}");
    let mut aligned = grid.clone();
    gravity_align(&mut aligned);
    let n = grid.valid.len();
    let (mut floor, mut wall) = (0usize, 0usize);
    for k in 0..n {
        if grid.valid[k] == 0.0 {
            continue;
        }
        let p = Vector3::new(grid.points[k], grid.points[n + k], grid.points[2 * n + k]);
        let world = world_from_camera * p;
        let height = 1.4 - world.y;
        // The up's error (< 0.5°) tilts the heights by at most the distance times its sine.
        let slack = p.norm() * 0.5f32.to_radians().sin() + 1e-3;
        assert!(
            (aligned.points[n + k] - height).abs() < slack,
            "cell {k}: height {} vs {height}",
            aligned.points[n + k]
        );
        if height.abs() < 1e-4 {
            // The floor is the lowest surface: its heights are 0 up to the tilt.
            floor += 1;
        } else {
            wall += 1;
        }
        // Horizontal distance is kept: x² + z² of the aligned point is the world's.
        let horizontal = aligned.points[k].hypot(aligned.points[2 * n + k]);
        assert!((horizontal - world.x.hypot(world.z)).abs() < slack);
    }
    assert!(
        floor > 100 && wall > 100,
        "{floor} floor and {wall} wall cells"
    );
}

#[test]
fn surface_features_of_the_analytic_room_are_its_normals_heights_and_distances() {
    // Expect: on every cell whose four neighbours lie on its own plane, channel 0 (the normal
    // along up, facing the camera) is +1 on the floor, −1 on the ceiling and 0 on the walls
    // within the up estimate's 0.5° (or 0 where the plane is seen so obliquely that the depth
    // steps between cells exceed the surface test: under a tenth of the floor and ceiling
    // cells); channel 1 the analytic height above the floor and channel 2 the horizontal
    // distance from the camera, as in the gravity-aligned frame.
    let (grid, _, world_from_camera, plane) = tilted_room();
    let mut features = grid.clone();
    surface_features(&mut features);
    let [rows, cols] = grid.grid;
    let n = grid.valid.len();
    let tolerance = 0.5f32.to_radians().sin() + 1e-3;
    let mut checked = [0usize; 4];
    let mut oblique = 0usize;
    for i in 1..rows - 1 {
        for j in 1..cols - 1 {
            let k = i * cols + j;
            let q = plane[k];
            if q == usize::MAX
                || [k - 1, k + 1, k - cols, k + cols]
                    .iter()
                    .any(|&m| plane[m] != q)
            {
                continue;
            }
            let expected_up = match q {
                0 => 1.0,
                1 => -1.0,
                _ => 0.0,
            };
            if features.points[k] == 0.0 && expected_up != 0.0 {
                oblique += 1;
            } else {
                assert!(
                    (features.points[k] - expected_up).abs() < tolerance,
                    "cell {k} on plane {q}: normal along up {}",
                    features.points[k]
                );
            }
            let p = Vector3::new(grid.points[k], grid.points[n + k], grid.points[2 * n + k]);
            let world = world_from_camera * p;
            let slack = p.norm() * tolerance;
            assert!((features.points[n + k] - (1.4 - world.y)).abs() < slack);
            assert!((features.points[2 * n + k] - world.x.hypot(world.z)).abs() < slack);
            checked[q] += 1;
        }
    }
    assert!(
        checked.iter().all(|&c| c > 50),
        "cells checked per plane {checked:?}"
    );
    assert!(
        oblique * 10 < checked[0] + checked[1],
        "{oblique} floor and ceiling cells without a normal of {checked:?}"
    );
}

#[test]
fn up_of_a_real_sun_rgbd_frame_matches_its_measured_tilt() {
    // Expect: on SUN RGB-D test frame 1 the estimate within 3° of the up direction its Rtilt
    // gives (SUN's toolbox: world = Rtilt · (x, z, −y), world up = +Z, so the camera-frame up
    // is Rtilt's third row read as (x, −y, z) = (r0, −r2, r1)).
    let dir =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/labels/sunrgbd_2");
    if !dir.exists() {
        eprintln!("skipped: {} is absent", dir.display());
        return;
    }
    let text = std::fs::read_to_string(dir.join("Rtilt.txt")).unwrap();
    let rows: Vec<Vec<f32>> = text
        .lines()
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect();
    let r = &rows[2];
    let measured = Vector3::new(r[0], -r[2], r[1]);
    let rgb = read_rgb(dir.join("rgb.jpg")).unwrap();
    let depth = read_depth(dir.join("depth_mm.png"), 1000.0).unwrap();
    let (w, h) = rgb.dimensions();
    let frame = RgbdFrame::new(0.0, rgb, depth).unwrap();
    let camera = PinholeCamera::new(529.5, 529.5, 365.0, 265.0, w, h).unwrap();
    let grid = [129, 129];
    let pixels = cell_pixels(grid, [513, 513], w, h);
    let cloud = cell_points(&frame, &camera, grid, &pixels).unwrap();
    let found = estimate_up(&cloud).unwrap();
    let error = degrees_between(found, measured);
    let camera_up_error = degrees_between(Vector3::new(0.0, -1.0, 0.0), measured);
    eprintln!(
        "up {found:?}, measured {measured:?}: {error:.2}° (camera's up {camera_up_error:.2}°)"
    );
    assert!(error < 3.0, "{error}° from the measured tilt");
}

#[test]
fn surface_features_of_a_real_sun_rgbd_frame_match_its_labelled_floor_walls_and_ceiling() {
    // Expect: on SUN RGB-D test frame 1 (labels used for scoring only), the cells labelled
    // floor have their normal along up near +1 (median > 0.9) and heights near 0 (median
    // < 0.15 m), the walls' near 0 (median |·| < 0.2), the ceiling's heights above 2 m. The
    // ceiling's normals are only printed: of its 97 cells with depth, seen at a grazing angle,
    // 68 fail the surface test (depth steps between cells over 5 %) and read 0 like a wall, and
    // the 29 with a normal do not face down (median up −0.05): on this frame the normal
    // channel does not tell the ceiling from a wall.
    let dir =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/labels/sunrgbd_2");
    if !dir.exists() {
        eprintln!("skipped: {} is absent", dir.display());
        return;
    }
    let rgb = read_rgb(dir.join("rgb.jpg")).unwrap();
    let depth = read_depth(dir.join("depth_mm.png"), 1000.0).unwrap();
    let labels = read_labels(dir.join("label37_1based.png")).unwrap();
    let (w, h) = rgb.dimensions();
    let frame = RgbdFrame::new(0.0, rgb, depth).unwrap();
    let camera = PinholeCamera::new(529.5, 529.5, 365.0, 265.0, w, h).unwrap();
    let grid = [129, 129];
    let pixels = cell_pixels(grid, [513, 513], w, h);
    let mut cloud = cell_points(&frame, &camera, grid, &pixels).unwrap();
    surface_features(&mut cloud);
    let n = cloud.valid.len();
    // SUN-37, 1-based: 1 wall, 2 floor, 22 ceiling.
    let class_cells = |class: u16| -> (Vec<f32>, Vec<f32>) {
        let cells: Vec<usize> = (0..n)
            .filter(|&k| {
                let (u, v) = pixels[k];
                cloud.valid[k] > 0.0 && labels.get(u, v) == Some(&class)
            })
            .collect();
        (
            cells.iter().map(|&k| cloud.points[k]).collect(),
            cells.iter().map(|&k| cloud.points[n + k]).collect(),
        )
    };
    let median = |mut v: Vec<f32>| -> f32 {
        assert!(v.len() > 50, "{} cells", v.len());
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let (floor_up, floor_height) = class_cells(2);
    let (ceiling_up, ceiling_height) = class_cells(22);
    let (wall_up, _) = class_cells(1);
    let (fu, fh, cu, ch) = (
        median(floor_up),
        median(floor_height),
        median(ceiling_up),
        median(ceiling_height),
    );
    let wu = median(wall_up.iter().map(|v| v.abs()).collect());
    eprintln!(
        "floor up {fu:.3} height {fh:.3} m; ceiling up {cu:.3} height {ch:.3} m; wall |up| {wu:.3}"
    );
    assert!(fu > 0.9 && fh < 0.15, "floor: up {fu}, height {fh}");
    assert!(ch > 2.0, "ceiling: height {ch}");
    let (ceiling_up, _) = class_cells(22);
    let total = ceiling_up.len();
    let with_normal: Vec<f32> = ceiling_up.into_iter().filter(|&v| v != 0.0).collect();
    eprintln!(
        "ceiling cells with a normal: {} of {total} (median up {cu:.3} over all; {:?})",
        with_normal.len(),
        with_normal
    );
    assert!(wu < 0.2, "walls: |up| {wu}");
}
