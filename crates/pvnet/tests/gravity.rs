//! VoxelNet's gravity-aligned points: the up direction estimated from a frame's own normals
//! against an analytic room and against SUN RGB-D's measured tilt of a real frame.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use nalgebra::{Rotation3, Vector3};
use pvmap_core::io::images::{read_depth, read_rgb};
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_pvnet::adapted::gravity::{estimate_up, gravity_align};
use pvmap_pvnet::adapted::trunk::{cell_pixels, cell_points};
use pvmap_pvnet::data::CpuGrid;

fn degrees_between(a: Vector3<f32>, b: Vector3<f32>) -> f32 {
    a.normalize()
        .dot(&b.normalize())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// A room in the camera's convention (y down): floor 1.4 m below the camera, walls at z = 3 m
/// and x = 2.5 m, seen by a camera rolled 20° and pitched 15° down, on a 60 × 80 grid.
fn tilted_room() -> (CpuGrid, Vector3<f32>, Rotation3<f32>) {
    let world_from_camera = Rotation3::from_axis_angle(&Vector3::z_axis(), 20f32.to_radians())
        * Rotation3::from_axis_angle(&Vector3::x_axis(), -15f32.to_radians());
    let (rows, cols, f) = (60usize, 80usize, 60.0f32);
    let n = rows * cols;
    let mut points = vec![0.0f32; 6 * n];
    let mut valid = vec![0.0f32; n];
    for i in 0..rows {
        for j in 0..cols {
            let ray = Vector3::new(
                (j as f32 - cols as f32 / 2.0) / f,
                (i as f32 - rows as f32 / 2.0) / f,
                1.0,
            );
            let d = world_from_camera * ray;
            // Nearest positive hit of y = 1.4, z = 3, x = 2.5.
            let hits = [(1.4, d.y), (3.0, d.z), (2.5, d.x)];
            let t = hits
                .iter()
                .filter(|(_, c)| *c > 1e-6)
                .map(|(p, c)| p / c)
                .fold(f32::INFINITY, f32::min);
            if t.is_finite() {
                let k = i * cols + j;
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
    (grid, up_in_camera, world_from_camera)
}

#[test]
fn up_of_a_tilted_analytic_room_is_found_and_its_floor_is_at_height_zero() {
    // Expect: the estimate within 0.5° of the room's up in the camera frame (the cells on the
    // creases between planes mix two normals; the rest are exact); after alignment every
    // point's height its analytic height above the floor (the frame's lowest surface), up to
    // what that angle allows.
    let (grid, up, world_from_camera) = tilted_room();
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
