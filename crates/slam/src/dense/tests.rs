//! Dense alignment against known motions of analytic rooms and walls, its conditioning check,
//! and the sampling grid's handling of invalid depth.

use super::*;
use pvmap_core::rng::Rng;

/// The box room's planes `n · p = d` (room frame): walls at x = ±1, y = ±0.7, z = −1 and
/// z = 2.5, plus a tilted panel across one corner.
fn room_planes() -> [(Vector3<f64>, f64); 7] {
    [
        (Vector3::new(1.0, 0.0, 0.0), 1.0),
        (Vector3::new(-1.0, 0.0, 0.0), 1.0),
        (Vector3::new(0.0, 1.0, 0.0), 0.7),
        (Vector3::new(0.0, -1.0, 0.0), 0.7),
        (Vector3::new(0.0, 0.0, 1.0), 2.5),
        (Vector3::new(0.0, 0.0, -1.0), 1.0),
        (Vector3::new(0.6, 0.0, 0.8), 2.2),
    ]
}

/// A box-shaped room seen from inside: depth of the nearest wall along each pixel ray.
fn room_depth(camera: &PinholeCamera, camera_from_room: &Se3) -> DepthImage {
    let room_from_camera = camera_from_room.inverse();
    let origin = room_from_camera.translation.vector;
    // Every wall in view (`room_planes`).
    DepthImage::from_fn(camera.width, camera.height, |u, v| {
        let ray_c = Vector3::new(
            (f64::from(u) - camera.cx) / camera.fx,
            (f64::from(v) - camera.cy) / camera.fy,
            1.0,
        );
        let dir = room_from_camera.rotation * ray_c;
        let mut best = f64::INFINITY;
        for (n, d) in room_planes() {
            let denom = n.dot(&dir);
            if denom > 1e-9 {
                let s = (d - n.dot(&origin)) / denom;
                if s > 0.0 {
                    best = best.min(s);
                }
            }
        }
        // Depth is the camera-frame z of the hit: s along a ray whose z is 1.
        best as f32
    })
}

/// Asserts that `estimate` is within `max_m` metres and `max_deg` degrees of `truth`.
fn assert_within(truth: &Se3, estimate: &Se3, max_m: f64, max_deg: f64) {
    let err = truth.inverse() * estimate;
    assert!(
        err.translation.vector.norm() < max_m,
        "{:?}",
        err.translation
    );
    assert!(
        err.rotation.angle().to_degrees() < max_deg,
        "{}",
        err.rotation.angle()
    );
}

fn camera() -> PinholeCamera {
    PinholeCamera::new(320.0, 320.0, 160.0, 120.0, 320, 240).unwrap()
}

#[test]
fn recovers_a_known_motion_from_exact_depth() {
    // Expect: starting 2 cm / 1° off, ICP between two renderings of a box room recovers
    // the true relative pose to 0.1 mm and 0.005°.
    let cam = camera();
    let a_from_room = Se3::identity();
    let truth_b_from_a = lie::exp(&Vector6::new(0.03, -0.02, 0.04, 0.01, -0.02, 0.015));
    let b_from_room = truth_b_from_a * a_from_room;
    let config = DenseConfig::default();
    let source = DepthGrid::new(&room_depth(&cam, &a_from_room), &cam, 2, 10.0).sample(2);
    let target = DepthGrid::new(&room_depth(&cam, &b_from_room), &cam, 1, 10.0);
    let start = lie::exp(&Vector6::new(0.012, 0.01, -0.012, 0.01, 0.008, -0.01)) * truth_b_from_a;
    let result = align_point_to_plane(&source, &target, &cam, &start, &config).unwrap();
    assert_within(&truth_b_from_a, &result.b_from_a, 1e-4, 5e-3);
    assert!(
        result.inlier_fraction > 0.8 && result.conditioning > 1e-3,
        "{result:?}"
    );
    assert!(acceptable(&result, &start, &config));
}

#[test]
fn noisy_depth_is_averaged_below_the_per_point_noise() {
    // Expect: with 5 mm Gaussian depth noise on both frames the pose error stays under
    // 1.5 mm, well below the noise of any one point.
    let cam = camera();
    let truth_b_from_a = lie::exp(&Vector6::new(0.02, 0.01, -0.03, 0.0, 0.02, 0.0));
    let mut rng = Rng::new(5);
    let mut noisy = |img: DepthImage| {
        let data = img
            .as_slice()
            .iter()
            .map(|&d| d + 0.005 * rng.normal() as f32)
            .collect();
        DepthImage::from_vec(img.width(), img.height(), data).unwrap()
    };
    let a = noisy(room_depth(&cam, &Se3::identity()));
    let b = noisy(room_depth(&cam, &truth_b_from_a));
    let config = DenseConfig::default();
    let source = DepthGrid::new(&a, &cam, 2, 10.0).sample(1);
    let target = DepthGrid::new(&b, &cam, 2, 10.0);
    let result = align_point_to_plane(&source, &target, &cam, &Se3::identity(), &config).unwrap();
    let err = truth_b_from_a.inverse() * result.b_from_a;
    assert!(
        err.translation.vector.norm() < 1.5e-3,
        "{:?}",
        err.translation
    );
}

fn textured_wall(camera: &PinholeCamera, camera_from_wall: &Se3) -> (DepthImage, RgbImage) {
    // The plane z = 2 of the wall frame, painted with a smooth pattern of (x, y).
    let wall_from_camera = camera_from_wall.inverse();
    let hit = |u: u32, v: u32| {
        let ray = Vector3::new(
            (f64::from(u) - camera.cx) / camera.fx,
            (f64::from(v) - camera.cy) / camera.fy,
            1.0,
        );
        let dir = wall_from_camera.rotation * ray;
        let o = wall_from_camera.translation.vector;
        let s = (2.0 - o.z) / dir.z;
        (o + dir * s, s)
    };
    let depth = DepthImage::from_fn(camera.width, camera.height, |u, v| hit(u, v).1 as f32);
    let rgb = RgbImage::from_fn(camera.width, camera.height, |u, v| {
        let (p, _) = hit(u, v);
        let g = 128.0 + 90.0 * (p.x * 9.0).sin() * (p.y * 7.0).cos();
        [g as u8; 3]
    });
    (depth, rgb)
}

/// Expect: a flat textured wall moved within its plane is invisible to the point-to-plane
/// term but not to the photometric one, which recovers the motion (to within the 8-bit
/// rounding and the 2-pixel cells); without colour the motion stays unrecovered.
#[test]
fn the_photometric_term_recovers_motion_along_a_plane() {
    let cam = camera();
    let a_from_wall = Se3::identity();
    let b_from_a = Se3::new(
        Vector3::new(0.012, -0.008, 0.0),
        Vector3::new(0.0, 0.0, 0.004),
    );
    let (depth_a, rgb_a) = textured_wall(&cam, &a_from_wall);
    let (depth_b, rgb_b) = textured_wall(&cam, &(b_from_a * a_from_wall));
    let source = DepthGrid::with_color(&depth_a, &rgb_a, &cam, 2, 10.0).sample(1);
    let target = DepthGrid::with_color(&depth_b, &rgb_b, &cam, 2, 10.0);
    let config = DenseConfig {
        max_iterations: 20,
        ..DenseConfig::default()
    };
    let result = align_point_to_plane(&source, &target, &cam, &Se3::identity(), &config).unwrap();
    let error = b_from_a.inverse() * result.b_from_a;
    assert!(error.translation.vector.norm() < 1.5e-3, "{error}");
    assert!(error.rotation.angle() < 1e-3, "{error}");
    let geometry_only = DenseConfig {
        photometric_sigma: None,
        ..config
    };
    let blind =
        align_point_to_plane(&source, &target, &cam, &Se3::identity(), &geometry_only).unwrap();
    let error = b_from_a.inverse() * blind.b_from_a;
    assert!(error.translation.vector.norm() > 1e-2, "{error}");
}

#[test]
fn a_single_plane_is_reported_ill_conditioned() {
    // Expect: a flat wall constrains only 3 of 6 degrees of freedom, so the conditioning
    // is tiny and the result is not acceptable.
    let cam = camera();
    let wall = DepthImage::filled(cam.width, cam.height, 2.0);
    let grid = DepthGrid::new(&wall, &cam, 2, 10.0);
    let config = DenseConfig::default();
    let result =
        align_point_to_plane(&grid.sample(2), &grid, &cam, &Se3::identity(), &config).unwrap();
    assert!(result.conditioning < 1e-6, "{}", result.conditioning);
    assert!(!acceptable(&result, &Se3::identity(), &config));
}

#[test]
fn grids_skip_invalid_depth_and_discontinuities() {
    // Expect: NaN, zero and too-deep pixels give no point; a depth step gives no normal.
    let cam = camera();
    let depth = DepthImage::from_fn(cam.width, cam.height, |u, _| match u {
        0..=99 => f32::NAN,
        100..=199 => 1.0,
        _ => 3.0,
    });
    let grid = DepthGrid::new(&depth, &cam, 2, 2.5);
    // Columns 100..199 at stride 2: 50 columns, minus two at each edge of the band.
    let per_row = grid.valid() / (grid.height as usize - 4);
    assert!((45..=47).contains(&per_row), "{per_row}");
}

#[test]
fn a_model_of_two_views_lies_on_the_surfaces_the_reference_sees() {
    // Expect: merged into view a's frame (the room's), view b's points lie on the room's
    // planes (within 1 mm: f32 points, a grid cell's mean), and a third view aligns to the
    // two-view model to 0.1 mm / 0.005° from 2 cm / 1° off.
    let cam = camera();
    let a_from_room = Se3::identity();
    let a_from_b = lie::exp(&Vector6::new(0.06, -0.02, 0.05, 0.02, 0.04, -0.01));
    let b_from_room = a_from_b.inverse() * a_from_room;
    let a = DepthGrid::new(&room_depth(&cam, &a_from_room), &cam, 2, 10.0).sample(3);
    let b = DepthGrid::new(&room_depth(&cam, &b_from_room), &cam, 2, 10.0).sample(3);
    let model = a.merged(&[(&b, a_from_b)]);
    assert_eq!(model.points.len(), a.points.len() + b.points.len());
    assert!(model.intensities.is_empty());
    for p in &model.points[a.points.len()..] {
        let p = Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z));
        let off = room_planes()
            .iter()
            .map(|(n, d)| (n.dot(&p) - d).abs())
            .fold(f64::INFINITY, f64::min);
        assert!(off < 1e-3, "a point of view b is {off} m off every surface");
    }
    let truth_c_from_a = lie::exp(&Vector6::new(0.03, -0.02, 0.04, 0.01, -0.02, 0.015));
    let target = DepthGrid::new(
        &room_depth(&cam, &(truth_c_from_a * a_from_room)),
        &cam,
        1,
        10.0,
    );
    let start = lie::exp(&Vector6::new(0.012, 0.01, -0.012, 0.01, 0.008, -0.01)) * truth_c_from_a;
    let config = DenseConfig::default();
    let result = align_point_to_plane(&model, &target, &cam, &start, &config).unwrap();
    assert_within(&truth_c_from_a, &result.b_from_a, 1e-4, 5e-3);
}

#[test]
fn a_model_keeps_intensities_only_where_every_view_has_them() {
    // Expect: two coloured clouds give their intensities in order; one without colour drops
    // them all (one brightness offset is fitted for the whole model).
    let coloured = |z: f32, i: f32| DenseCloud {
        points: vec![Point3::new(0.0, 0.0, z)],
        intensities: vec![i],
    };
    let plain = DenseCloud {
        points: vec![Point3::new(0.0, 0.0, 3.0)],
        intensities: Vec::new(),
    };
    let shift = Se3::translation(0.0, 0.0, 1.0);
    let both = coloured(1.0, 0.25).merged(&[(&coloured(2.0, 0.75), shift)]);
    assert_eq!(both.intensities, vec![0.25, 0.75]);
    assert_eq!(both.points[1], Point3::new(0.0, 0.0, 3.0));
    let mixed = coloured(1.0, 0.25).merged(&[(&plain, shift)]);
    assert!(mixed.intensities.is_empty());
    assert_eq!(mixed.points.len(), 2);
}
