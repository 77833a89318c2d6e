//! The semantic mesh of a map: geometry against an analytic scene, labels, frozen keyframes
//! and the map file.
#![allow(clippy::unwrap_used)]

use std::num::NonZeroUsize;

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use pvmap_core::{CameraPreset, DepthImage, PinholeCamera, RgbImage, RgbdFrame, Se3};
use pvmap_map::{MapConfig, ObservationId, SemanticVoxelMap, TsdfConfig, UNLABELLED};
use pvmap_semantics::ProbabilityImage;

/// The scene: a ball of radius 0.4 m centred 2 m ahead of the origin, before a wall at z = 3 m.
const CENTRE: [f64; 3] = [0.1, -0.05, 2.0];
const RADIUS: f64 = 0.4;
const WALL_Z: f64 = 3.0;

/// Distance from `p` to the scene's surface, and whether the ball is the nearer part.
fn surface_distance(p: &Point3<f64>) -> (f64, bool) {
    let ball = ((p - Point3::from(CENTRE)).norm() - RADIUS).abs();
    let wall = (p.z - WALL_Z).abs();
    (ball.min(wall), ball < wall)
}

/// The scene seen from `world_from_camera` by ray casting: depth and labels (1 ball, 2 wall)
/// as one-hot-ish probabilities over 3 classes.
fn view(camera: &PinholeCamera, world_from_camera: &Se3) -> (RgbdFrame, ProbabilityImage) {
    let (w, h) = (camera.width, camera.height);
    let mut labels = vec![0u8; (w * h) as usize];
    let depth = DepthImage::from_fn(w, h, |x, y| {
        let ray_in_camera = Vector3::new(
            (f64::from(x) - camera.cx) / camera.fx,
            (f64::from(y) - camera.cy) / camera.fy,
            1.0,
        );
        let o = world_from_camera.translation.vector;
        let d = world_from_camera.rotation * ray_in_camera;
        // Ball: |o + t d − c|² = r², smallest positive t.
        let oc = o - Vector3::from(CENTRE);
        let (a, b, c) = (d.dot(&d), 2.0 * oc.dot(&d), oc.dot(&oc) - RADIUS * RADIUS);
        let disc = b * b - 4.0 * a * c;
        let ball = (disc >= 0.0).then(|| (-b - disc.sqrt()) / (2.0 * a));
        let wall = (WALL_Z - o.z) / d.z;
        let (t, label) = match ball {
            Some(t) if t > 0.0 && t < wall => (t, 1),
            _ => (wall, 2),
        };
        labels[(y * w + x) as usize] = label;
        // Depth is the camera-frame z of the hit: t along a ray whose camera z is 1.
        t as f32
    });
    let rgb = RgbImage::from_fn(w, h, |x, y| {
        if labels[(y * w + x) as usize] == 1 {
            [200, 40, 40]
        } else {
            [90, 90, 200]
        }
    });
    let probabilities: Vec<f32> = labels
        .iter()
        .flat_map(|&l| (0..3u8).map(move |c| if c == l { 0.9 } else { 0.05 }))
        .collect();
    (
        RgbdFrame::new(0.0, rgb, depth).unwrap(),
        ProbabilityImage::new(w, h, 3, probabilities).unwrap(),
    )
}

fn poses() -> Vec<Se3> {
    poses_n(4)
}

fn poses_n(n: u32) -> Vec<Se3> {
    (0..n)
        .map(|k| {
            let k = f64::from(k);
            Se3::from_parts(
                Translation3::new(0.15 * k - 0.2, 0.05 * k, 0.1 * k),
                UnitQuaternion::from_euler_angles(0.0, 0.04 * k - 0.05, 0.0),
            )
        })
        .collect()
}

fn build(config: MapConfig) -> SemanticVoxelMap {
    build_from(config, &poses())
}

fn build_from(config: MapConfig, poses: &[Se3]) -> SemanticVoxelMap {
    let camera = CameraPreset::PrimeSense
        .camera()
        .scaled_to(320, 240)
        .unwrap();
    let mut map = SemanticVoxelMap::new(config, 3).unwrap();
    for (k, pose) in poses.iter().enumerate() {
        let (frame, probabilities) = view(&camera, pose);
        map.integrate(
            ObservationId(k as u64),
            pose,
            &frame,
            &camera,
            &probabilities,
        )
        .unwrap();
    }
    map
}

/// Four views of a ball before a wall mesh onto the analytic surface: the median vertex within
/// a tenth of a voxel of it, 95 % within a quarter; vertices labelled as the part they lie on.
#[test]
fn a_ball_before_a_wall_meshes_onto_its_surface_with_its_labels() {
    let config = MapConfig {
        pixel_stride: 1,
        ..MapConfig::default()
    };
    let voxel = f64::from(config.voxel_size_m);
    let map = build(config);
    let mesh = map.semantic_mesh(&map.tsdf_config()).unwrap();
    assert!(
        mesh.mesh.triangle_count() > 5000,
        "{}",
        mesh.mesh.triangle_count()
    );
    let mut distances: Vec<f64> = Vec::new();
    let (mut agree, mut labelled) = (0usize, 0usize);
    for (p, &label) in mesh.mesh.positions.iter().zip(&mesh.labels) {
        let p = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let (d, on_ball) = surface_distance(&p);
        distances.push(d);
        if label != UNLABELLED {
            labelled += 1;
            // Only vertices clearly on one part (not at the ball's silhouette on the wall).
            agree += usize::from(label == if on_ball { 1 } else { 2 });
        }
    }
    distances.sort_by(f64::total_cmp);
    let median = distances[distances.len() / 2];
    let p95 = distances[distances.len() * 95 / 100];
    assert!(median < 0.1 * voxel, "median {median} m");
    assert!(p95 < 0.25 * voxel, "95th percentile {p95} m");
    assert!(
        labelled * 100 >= 99 * distances.len(),
        "{labelled} of {} labelled",
        distances.len()
    );
    assert!(
        agree * 100 >= 98 * labelled,
        "{agree} of {labelled} labels agree"
    );
    // Normals face the cameras: on the ball outwards from its centre.
    let outward = mesh
        .mesh
        .positions
        .iter()
        .zip(&mesh.mesh.normals)
        .filter(|(p, _)| {
            let p = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            surface_distance(&p).1
        })
        .filter(|(p, n)| {
            let r: Vec<f32> = (0..3).map(|k| p[k] - CENTRE[k] as f32).collect();
            r.iter().zip(n.iter()).map(|(a, b)| a * b).sum::<f32>() > 0.0
        })
        .count();
    let on_ball = mesh.labels.iter().filter(|&&l| l == 1).count();
    assert!(
        outward * 100 >= 98 * on_ball,
        "{outward} of {on_ball} ball normals outward"
    );
}

/// A map that froze keyframes has the field of the map that kept them all (the same voxels,
/// weights and distances to float rounding: the kept map merges groups of keyframes that the
/// frozen one integrated one by one), and meshes alike; the frozen map's mesh survives its file
/// exactly; other settings are refused for it, not meshed without the frozen part.
#[test]
fn frozen_keyframes_mesh_as_kept_ones_and_survive_the_file() {
    let kept = build(MapConfig::default());
    let frozen = build(MapConfig {
        max_kept_keyframes: NonZeroUsize::new(1),
        ..MapConfig::default()
    });
    assert_eq!(frozen.frozen_observations().len(), 3);
    let config = kept.tsdf_config();
    let (a, b) = (
        kept.tsdf(&config).unwrap().voxels(),
        frozen.tsdf(&config).unwrap().voxels(),
    );
    assert_eq!(a.len(), b.len());
    for ((va, da, wa), (vb, db, wb)) in a.iter().zip(&b) {
        assert_eq!(va, vb);
        assert!(
            (wa - wb).abs() <= 1e-5 * wa,
            "voxel {va:?}: weight {wa} vs {wb}"
        );
        assert!(
            (da - db).abs() <= 1e-6,
            "voxel {va:?}: distance {da} vs {db}"
        );
    }
    let reference = frozen.semantic_mesh(&config).unwrap();
    let kept_mesh = kept.semantic_mesh(&config).unwrap();
    let (n, m) = (
        reference.mesh.triangle_count(),
        kept_mesh.mesh.triangle_count(),
    );
    assert!(n.abs_diff(m) * 1000 <= n, "{n} vs {m} triangles");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.pvmap");
    frozen.save(&path).unwrap();
    let loaded = SemanticVoxelMap::load(&path).unwrap();
    assert_eq!(loaded, frozen);
    assert_eq!(loaded.semantic_mesh(&config).unwrap(), reference);
    let coarser = TsdfConfig {
        voxel_size_m: 0.04,
        ..config
    };
    let e = frozen.semantic_mesh(&coarser).unwrap_err().to_string();
    assert!(e.contains("3 keyframes are frozen"), "{e}");
    // The map that kept them meshes at any resolution: fewer, larger triangles at 4 cm.
    let coarse = kept.semantic_mesh(&coarser).unwrap();
    assert!(coarse.mesh.triangle_count() * 3 < reference.mesh.triangle_count());
}

/// After re-anchoring, the mesh follows the new poses: moving every keyframe by 10 cm moves
/// the mesh by 10 cm (to float rounding, and up to the voxel grid's changed sampling).
#[test]
fn the_mesh_follows_reanchored_poses() {
    let mut map = build(MapConfig::default());
    let before = map.semantic_mesh(&map.tsdf_config()).unwrap();
    // 5 voxels along x: the grid samples the moved scene exactly as before.
    let shift = Se3::translation(0.1, 0.0, 0.0);
    let poses = map
        .observation_poses()
        .into_iter()
        .map(|(id, pose)| (id, shift * pose))
        .collect();
    map.move_observations(&poses).unwrap();
    let after = map.semantic_mesh(&map.tsdf_config()).unwrap();
    assert_eq!(after.mesh.triangle_count(), before.mesh.triangle_count());
    let mean_x = |m: &pvmap_map::SemanticMesh| {
        m.mesh
            .positions
            .iter()
            .map(|p| f64::from(p[0]))
            .sum::<f64>()
            / m.mesh.vertex_count() as f64
    };
    assert!((mean_x(&after) - mean_x(&before) - 0.1).abs() < 1e-3);
}

/// The field, built from groups of keyframes in parallel (11 keyframes: three groups), is the
/// same on one thread as on three.
#[test]
fn the_field_does_not_depend_on_the_thread_count() {
    let map = build_from(MapConfig::default(), &poses_n(11));
    let on = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| map.tsdf(&map.tsdf_config()).unwrap())
    };
    assert_eq!(on(1), on(3));
}

/// At the real input size, on the real 7-Scenes kitchen (640×480, 9 frames a second apart at
/// their ground-truth poses, uniform labels): the parallel field is the same on one thread as
/// on three, the map that froze all but one keyframe has the same field to float rounding,
/// and the mesh lies on the observed surface (the median vertex within a voxel of a voxel's
/// mean point).
#[test]
fn the_field_on_real_kitchen_frames() {
    use pvmap_core::{Sequence, SequenceOptions};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/rgbd/7scenes_redkitchen_300");
    if !root.exists() {
        eprintln!("skipping: {} is not present", root.display());
        return;
    }
    let seq = Sequence::open(&root, &SequenceOptions::default()).unwrap();
    let camera = *seq.camera();
    let map_of = |config: MapConfig| {
        let mut map = SemanticVoxelMap::new(config, 3).unwrap();
        for k in 0..9 {
            let i = 30 * k;
            let frame = seq.load_frame(i).unwrap();
            let pose = seq.ground_truth_pose(i, 0.02).unwrap();
            let p = ProbabilityImage::uniform(frame.width(), frame.height(), 3).unwrap();
            map.integrate(ObservationId(k as u64), &pose, &frame, &camera, &p)
                .unwrap();
        }
        map
    };
    let map = map_of(MapConfig::default());
    let config = map.tsdf_config();
    let on = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| map.tsdf(&config).unwrap())
    };
    let field = on(1);
    assert_eq!(field, on(3));
    let frozen = map_of(MapConfig {
        max_kept_keyframes: NonZeroUsize::new(1),
        ..MapConfig::default()
    });
    let (a, b) = (field.voxels(), frozen.tsdf(&config).unwrap().voxels());
    assert_eq!(a.len(), b.len());
    for ((va, da, wa), (vb, db, wb)) in a.iter().zip(&b) {
        assert_eq!(va, vb);
        assert!(
            (wa - wb).abs() <= 1e-4 * wa,
            "voxel {va:?}: weight {wa} vs {wb}"
        );
        assert!(
            (da - db).abs() <= 1e-5,
            "voxel {va:?}: distance {da} vs {db}"
        );
    }
    let mesh = map.semantic_mesh(&config).unwrap();
    assert!(
        mesh.mesh.triangle_count() > 20_000,
        "{}",
        mesh.mesh.triangle_count()
    );
    let mut offsets: Vec<f32> = mesh
        .mesh
        .positions
        .iter()
        .filter_map(|p| {
            let v = map.query(&Point3::new(p[0], p[1], p[2]))?;
            Some((v.position - Point3::new(p[0], p[1], p[2])).norm())
        })
        .collect();
    assert!(offsets.len() * 10 > mesh.mesh.vertex_count() * 8);
    offsets.sort_by(f32::total_cmp);
    assert!(
        offsets[offsets.len() / 2] < config.voxel_size_m,
        "{}",
        offsets[offsets.len() / 2]
    );
}
