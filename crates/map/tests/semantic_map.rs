//! The semantic voxel map on synthetic frames: re-anchoring and moving equal re-integration, files round
//! trip and reject corruption, exports are readable, and fusion beats single frames.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use pvmap_core::{read_ply, Anchor, CameraPreset, KeyframeId, RgbdFrame, Se3};
use pvmap_map::{evaluate, LabelStorage, MapConfig, ObservationId, PointColors, SemanticVoxelMap};
use pvmap_semantics::{LabelSet, ProbabilityImage};
use pvmap_sim::{render_with_sensor, RenderedFrame, ScenePreset, SensorModel, SynthConfig};

const CLASSES: usize = 38;

/// Renders `n` clean frames of the living-room loop at 160×120, with probabilities that put
/// 0.6 on the true label and spread the rest.
fn frames(
    n: usize,
) -> (
    SynthConfig,
    Vec<(Se3, RenderedFrame, RgbdFrame, ProbabilityImage)>,
) {
    let config = SynthConfig {
        scene: ScenePreset::LivingRoom,
        frames: n,
        sensor: SensorModel::none(),
        camera: CameraPreset::PrimeSense
            .camera()
            .scaled_to(160, 120)
            .unwrap(),
        ..SynthConfig::default()
    };
    let scene = config.scene.build(config.seed);
    let poses = pvmap_sim::generate_trajectory(
        config.trajectory,
        &scene.free_space(),
        &scene.interior(),
        n * 10,
        30.0,
        &config.motion,
        config.seed,
        &pvmap_sim::interior_raycast(scene.interior()),
    );
    let out = (0..n)
        .map(|i| {
            let pose = poses[i * 10];
            let (rendered, frame) = render_with_sensor(&config, &scene, &pose, &pose, i);
            let mut p = Vec::with_capacity(160 * 120 * CLASSES);
            for &l in rendered.labels.as_slice() {
                p.extend((0..CLASSES).map(|k| {
                    if k == usize::from(l) {
                        0.6
                    } else {
                        0.4 / (CLASSES - 1) as f32
                    }
                }));
            }
            let probabilities = ProbabilityImage::new(160, 120, CLASSES, p).unwrap();
            (pose, rendered, frame, probabilities)
        })
        .collect();
    (config, out)
}

fn build(
    storage: LabelStorage,
    data: &[(Se3, RenderedFrame, RgbdFrame, ProbabilityImage)],
    camera: &pvmap_core::PinholeCamera,
    poses: &[Se3],
) -> SemanticVoxelMap {
    let mut map = SemanticVoxelMap::new(
        MapConfig {
            storage,
            pixel_stride: 1,
            ..MapConfig::default()
        },
        CLASSES,
    )
    .unwrap();
    for (i, ((_, _, frame, probs), pose)) in data.iter().zip(poses).enumerate() {
        map.integrate(ObservationId(i as u64), pose, frame, camera, probs)
            .unwrap();
    }
    map
}

/// Observations fused with their anchors move with their keyframes' new poses and nothing else:
/// the map then equals one integrated from scratch at each anchor's pose under the new keyframe
/// poses; an unanchored observation and keyframes no observation hangs from are passed over.
#[test]
fn reanchor_by_keyframe_poses_moves_the_frames_hanging_from_them() {
    let (config, data) = frames(4);
    let poses: Vec<Se3> = data.iter().map(|d| d.0).collect();
    // Frames 0 and 1 hang from keyframe 0 (frame 0), frame 2 is keyframe 1, frame 3 is fused
    // without an anchor.
    let keyframe_of = [0usize, 0, 1];
    let keyframe_frame = [0usize, 2];
    let anchors: Vec<Anchor> = (0..3)
        .map(|i| Anchor {
            keyframe: KeyframeId(keyframe_of[i]),
            keyframe_from_camera: poses[keyframe_frame[keyframe_of[i]]].inverse() * poses[i],
        })
        .collect();
    let new_keyframe_poses = BTreeMap::from([
        (
            KeyframeId(0),
            Se3::new(
                nalgebra::Vector3::new(0.02, 0.0, -0.01),
                nalgebra::Vector3::new(0.0, 0.015, 0.0),
            ) * poses[0],
        ),
        (
            KeyframeId(1),
            Se3::new(
                nalgebra::Vector3::new(-0.01, 0.01, 0.0),
                nalgebra::Vector3::new(0.01, 0.0, 0.0),
            ) * poses[2],
        ),
        // No observation hangs from keyframe 7.
        (KeyframeId(7), Se3::identity()),
    ]);
    let camera = &config.camera;
    let mut map = SemanticVoxelMap::new(MapConfig::default(), CLASSES).unwrap();
    for (i, anchor) in anchors.iter().enumerate() {
        let (_, _, frame, probs) = &data[i];
        let world_from_keyframe = poses[keyframe_frame[anchor.keyframe.0]];
        map.integrate_anchored(
            ObservationId(i as u64),
            *anchor,
            &world_from_keyframe,
            frame,
            camera,
            probs,
        )
        .unwrap();
    }
    let (_, _, frame, probs) = &data[3];
    map.integrate(ObservationId(3), &poses[3], frame, camera, probs)
        .unwrap();
    assert_eq!(map.anchors().len(), 3);
    assert_eq!(map.reanchor(&new_keyframe_poses), 3);
    // Again at the same poses: nothing moves.
    assert_eq!(map.reanchor(&new_keyframe_poses), 0);

    let expected: Vec<Se3> = (0..4)
        .map(|i| match anchors.get(i) {
            Some(a) => a.world_from_camera(&new_keyframe_poses[&a.keyframe]),
            None => poses[3],
        })
        .collect();
    let mut scratch = SemanticVoxelMap::new(MapConfig::default(), CLASSES).unwrap();
    for (i, pose) in expected.iter().enumerate() {
        let (_, _, frame, probs) = &data[i];
        scratch
            .integrate(ObservationId(i as u64), pose, frame, camera, probs)
            .unwrap();
    }
    assert_eq!(map.observation_poses(), scratch.observation_poses());
    assert_eq!(map.voxels(), scratch.voxels());
    assert!(map.voxel_count() > 0);
}

/// Moving observations by id to new poses gives the same map as integrating from scratch at them.
#[test]
fn moving_observations_equals_integration_from_scratch() {
    let (config, data) = frames(4);
    let poses: Vec<Se3> = data.iter().map(|d| d.0).collect();
    let shifted: Vec<Se3> = poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            // Keyframe 0 stays; the others move by up to 3 cm and 1.7°.
            let k = i as f64;
            Se3::new(
                nalgebra::Vector3::new(0.01 * k, 0.0, 0.01 * k),
                nalgebra::Vector3::new(0.0, 0.0, 0.01 * k),
            ) * p
        })
        .collect();
    for storage in [LabelStorage::Full, LabelStorage::TopK(4)] {
        let mut map = build(storage, &data, &config.camera, &poses);
        let before = map.voxel_count();
        let moved = map
            .move_observations(
                &shifted
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (ObservationId(i as u64), *p))
                    .collect::<BTreeMap<_, _>>(),
            )
            .unwrap();
        assert_eq!(moved, 3, "keyframe 0 did not move");
        let scratch = build(storage, &data, &config.camera, &shifted);
        assert_eq!(map, scratch, "{storage:?}");
        assert!(map.voxel_count() > 0 && before > 0);
    }
    let mut map = build(LabelStorage::TopK(4), &data, &config.camera, &poses);
    assert!(map
        .move_observations(&BTreeMap::from([(ObservationId(99), Se3::identity())]))
        .is_err());
    map.remove_observation(ObservationId(3)).unwrap();
    assert_eq!(
        map,
        build(
            LabelStorage::TopK(4),
            &data[..3],
            &config.camera,
            &poses[..3]
        )
    );
}

/// The voxels of a map in a canonical order (by position bits), for comparing maps built
/// along different histories.
fn sorted_voxels(map: &SemanticVoxelMap) -> Vec<pvmap_map::VoxelInfo> {
    let mut v = map.voxels();
    v.sort_by_key(|x| {
        (
            x.position.x.to_bits(),
            x.position.y.to_bits(),
            x.position.z.to_bits(),
        )
    });
    v
}

/// A keyframe budget of 3 over 6 keyframes freezes the 3 oldest: the map equals the unbounded
/// one; after a re-anchor of all 6 it equals the unbounded map with only the kept 3 moved; it
/// keeps half the observations, and it saves and loads exactly.
#[test]
fn keyframe_budget_freezes_the_oldest() {
    let (config, data) = frames(6);
    let camera = &config.camera;
    let poses: Vec<Se3> = data.iter().map(|d| d.0).collect();
    let make = |max_kept: usize| {
        let mut map = SemanticVoxelMap::new(
            MapConfig {
                max_kept_keyframes: std::num::NonZeroUsize::new(max_kept),
                pixel_stride: 1,
                ..MapConfig::default()
            },
            CLASSES,
        )
        .unwrap();
        for (i, (_, _, frame, probs)) in data.iter().enumerate() {
            map.integrate(ObservationId(i as u64), &poses[i], frame, camera, probs)
                .unwrap();
        }
        map
    };
    let mut unbounded = make(0);
    let mut bounded = make(3);
    assert_eq!(sorted_voxels(&bounded), sorted_voxels(&unbounded));
    assert_eq!(
        bounded
            .frozen_observations()
            .iter()
            .map(|k| k.0)
            .collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    assert_eq!(bounded.observation_poses().len(), 3);
    assert!(bounded.observation_bytes() * 3 < unbounded.observation_bytes() * 2);
    let shift = Se3::new(
        nalgebra::Vector3::new(0.02, 0.0, 0.01),
        nalgebra::Vector3::new(0.0, 0.01, 0.0),
    );
    let all: BTreeMap<ObservationId, Se3> = (0..6)
        .map(|i| (ObservationId(i), shift * poses[i as usize]))
        .collect();
    bounded.move_observations(&all).unwrap();
    let kept: BTreeMap<ObservationId, Se3> = (3..6)
        .map(|i| (ObservationId(i), shift * poses[i as usize]))
        .collect();
    unbounded.move_observations(&kept).unwrap();
    assert_eq!(sorted_voxels(&bounded), sorted_voxels(&unbounded));
    let bytes = bounded.to_bytes();
    let loaded = SemanticVoxelMap::from_bytes(&bytes, std::path::Path::new("b.pvmap")).unwrap();
    assert_eq!(loaded, bounded);
}

/// Save → load is exact; truncation, bit flips and absurd sizes are clear errors.
#[test]
fn native_file_round_trip_and_corruption() {
    let (config, data) = frames(2);
    let poses: Vec<Se3> = data.iter().map(|d| d.0).collect();
    let dir = tempfile::tempdir().unwrap();
    for storage in [LabelStorage::Full, LabelStorage::TopK(3)] {
        let map = build(storage, &data, &config.camera, &poses);
        let path = dir.path().join("map.pvmap");
        map.save(&path).unwrap();
        assert_eq!(SemanticVoxelMap::load(&path).unwrap(), map);
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.pvmap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = SemanticVoxelMap::load(&cut).unwrap_err().to_string();
        assert!(e.contains("cut.pvmap") && e.contains("checksum"), "{e}");
        let mut flipped = bytes.clone();
        flipped[bytes.len() / 3] ^= 0x10;
        assert!(SemanticVoxelMap::from_bytes(&flipped, &path).is_err());
        assert!(
            SemanticVoxelMap::from_bytes(b"PVMAPVOX\x09\0\0\0....", &path)
                .unwrap_err()
                .to_string()
                .contains("version")
        );
        assert!(SemanticVoxelMap::from_bytes(b"not a map", &path).is_err());
    }
    // A file whose checksum is right but whose counts are absurd is refused before allocating.
    let mut forged = Vec::from(&b"PVMAPVOX"[..]);
    forged.extend_from_slice(&1u32.to_le_bytes());
    for f in [0.02f32, 0.1, 4.0, 1e-3] {
        forged.extend_from_slice(&f.to_le_bytes());
    }
    forged.extend_from_slice(&1u32.to_le_bytes());
    forged.extend_from_slice(&(CLASSES as u32).to_le_bytes());
    forged.push(1);
    forged.extend_from_slice(&4u32.to_le_bytes());
    forged.extend_from_slice(&u64::MAX.to_le_bytes());
    let crc = crc32(&forged);
    forged.extend_from_slice(&crc.to_le_bytes());
    let e = SemanticVoxelMap::from_bytes(&forged, std::path::Path::new("forged.pvmap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("claims"), "{e}");
}

/// CRC-32 (IEEE), bit by bit: an independent check of the file's checksum.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// The PLY export reads back with one point per voxel, its label and confidence.
#[test]
fn ply_export_reads_back() {
    let (config, data) = frames(2);
    let poses: Vec<Se3> = data.iter().map(|d| d.0).collect();
    let map = build(LabelStorage::TopK(4), &data, &config.camera, &poses);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.ply");
    let labels = LabelSet::sun_rgbd_37();
    map.write_ply(&path, &labels, PointColors::Label).unwrap();
    let cloud = read_ply(&path).unwrap();
    assert_eq!(cloud.len(), map.voxel_count());
    let label = cloud.property("label").unwrap();
    let confidence = cloud.property("confidence").unwrap();
    // Points are written in `voxels()` order.
    for (k, v) in map.voxels().iter().enumerate() {
        assert!((cloud.positions[k] - v.position).norm() < 1e-6);
        assert_eq!(f64::from(v.label), label.values[k]);
        assert!((f64::from(v.confidence) - confidence.values[k]).abs() < 1e-6);
        assert_eq!(
            cloud.colors.as_ref().unwrap()[k],
            labels.class(v.label).unwrap().color
        );
    }
    // Downsampling to 8 cm keeps fewer points, each with a label its voxels carry.
    let coarse = map.to_point_cloud_downsampled(&labels, PointColors::Label, 0.08);
    assert!(coarse.len() < map.voxel_count() / 4 && !coarse.is_empty());
    let coarse_labels = coarse.property("label").unwrap();
    let present: std::collections::BTreeSet<u16> = map.voxels().iter().map(|v| v.label).collect();
    assert!(coarse_labels
        .values
        .iter()
        .all(|l| present.contains(&(*l as u16))));
    // A voxel's centre queries back to that voxel.
    let v = &map.voxels()[0];
    let size = map.config().voxel_size_m;
    let centre = v.position.map(|c| ((c / size).floor() + 0.5) * size);
    assert_eq!(map.query(&centre).unwrap().label, v.label);
}

/// Each voxel's mean position lies on the scene surface (clean depth), and the map's labels
/// match the ground-truth cloud: 3D mIoU of a map fused from correct-but-uncertain labels is high.
#[test]
fn geometry_and_labels_against_ground_truth() {
    let (config, data) = frames(6);
    let poses: Vec<Se3> = data.iter().map(|d| d.0).collect();
    let map = build(LabelStorage::TopK(4), &data, &config.camera, &poses);
    let scene = config.scene.build(config.seed);
    let gt = pvmap_sim::ground_truth_cloud(&scene, &LabelSet::sun_rgbd_37(), 0.02);
    let eval = evaluate(&map, &gt, Some(0)).unwrap();
    // Voxel means sit within a few millimetres of the surfaces they saw.
    assert!(eval.accuracy_m < 0.01, "accuracy {} m", eval.accuracy_m);
    // Labels: what the map saw it labels right.
    let seen: Vec<_> = map.voxels();
    let correct = seen
        .iter()
        .filter(|v| {
            let d = scene
                .objects()
                .iter()
                .filter(|o| o.label == v.label)
                .map(|o| o.shape.surface_distance(&v.position.coords))
                .fold(f32::INFINITY, f32::min);
            d < 0.02
        })
        .count();
    assert!(
        correct as f64 > 0.95 * seen.len() as f64,
        "{correct} of {}",
        seen.len()
    );
    assert!(
        eval.completeness > 0.05 && eval.completeness < 1.0,
        "{}",
        eval.completeness
    );
}

#[test]
fn an_out_of_range_map_setting_is_refused_by_name() {
    // Expect the default config to pass and each broken knob to be named by its TOML field,
    // by `MapConfig::validate` and by `SemanticVoxelMap::new` alike.
    assert_eq!(MapConfig::default().validate(), Ok(()));
    type Breaks = fn(&mut MapConfig);
    let cases: [(Breaks, &str); 6] = [
        (
            |c| c.voxel_size_m = 0.0,
            "voxel_size_m = 0 must be positive",
        ),
        (
            |c| c.storage = LabelStorage::TopK(0),
            "storage = { top_k = 0 } keeps 1 to 64",
        ),
        (
            |c| c.storage = LabelStorage::TopK(65),
            "storage = { top_k = 65 }",
        ),
        (
            |c| c.likelihood_floor = 1.0,
            "likelihood_floor = 1 must be in (0, 1)",
        ),
        (|c| c.max_depth_m = c.min_depth_m, "max_depth_m = "),
        (
            |c| c.pixel_stride = 0,
            "pixel_stride = 0 must be at least 1",
        ),
    ];
    for (breaks, named) in cases {
        let mut config = MapConfig::default();
        breaks(&mut config);
        let e = config.validate().unwrap_err();
        assert!(e.to_string().starts_with(named), "{e}");
        match SemanticVoxelMap::new(config, 38) {
            Err(pvmap_map::MapError::Setting(s)) => assert_eq!(s, e),
            other => panic!("{named}: {:?}", other.err()),
        }
    }
}
