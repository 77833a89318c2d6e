//! The native file's versions, forgeries and grid.

use std::path::Path;

use crate::map::{LabelStorage, MapConfig, ObservationId, SemanticVoxelMap};
use crate::observation::{grid_point, POINT_STEPS_PER_M};
use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame, Se3};
use pvmap_semantics::ProbabilityImage;

/// A small map with kept observations: a tilted plane seen from two poses.
fn small_map(storage: LabelStorage) -> SemanticVoxelMap {
    let camera = CameraPreset::PrimeSense.camera().scaled_to(64, 48).unwrap();
    let config = MapConfig {
        storage,
        ..MapConfig::default()
    };
    let mut map = SemanticVoxelMap::new(config, 5).unwrap();
    let frame = RgbdFrame::new(
        0.0,
        RgbImage::from_fn(64, 48, |x, y| [x as u8 * 3, y as u8 * 5, 7]),
        DepthImage::from_fn(64, 48, |x, y| 1.0 + 0.01 * x as f32 + 0.005 * y as f32),
    )
    .unwrap();
    let data: Vec<f32> = (0..64 * 48)
        .flat_map(|i| {
            let top = i % 5;
            (0..5).map(move |c| if c == top { 0.6 } else { 0.1 })
        })
        .collect();
    let p = ProbabilityImage::new(64, 48, 5, data).unwrap();
    let moved = Se3::translation(0.05, 0.0, 0.0);
    map.integrate(ObservationId(0), &Se3::identity(), &frame, &camera, &p)
        .unwrap();
    map.integrate(ObservationId(1), &moved, &frame, &camera, &p)
        .unwrap();
    map
}

/// Files of versions 2 (uncompressed), 3 (one deflate stream) and 4 (five) still load,
/// into the same map version 5 holds; each reads back exactly and re-anchors as the map in
/// memory does.
#[test]
fn older_versions_still_load() {
    for storage in [LabelStorage::Full, LabelStorage::TopK(3)] {
        let map = small_map(storage);
        assert!(map.observation_bytes() > 0);
        let files = [map.encode(2), map.encode(3), map.encode(4), map.to_bytes()];
        for (file, version) in files.iter().zip([2u32, 3, 4, 5]) {
            assert_eq!(
                u32::from_le_bytes([file[8], file[9], file[10], file[11]]),
                version
            );
        }
        assert!(files[1].len() < files[0].len());
        let loaded: Vec<SemanticVoxelMap> = files
            .iter()
            .map(|f| SemanticVoxelMap::from_bytes(f, Path::new("m.pvmap")).unwrap())
            .collect();
        for m in &loaded {
            assert_eq!(m, &map);
        }
        // Re-anchoring the loaded maps gives what re-anchoring the map in memory gives.
        let poses = std::collections::BTreeMap::from([
            (ObservationId(0), Se3::translation(0.0, 0.01, 0.0)),
            (ObservationId(1), Se3::translation(0.04, 0.0, 0.02)),
        ]);
        let mut mem = map.clone();
        mem.move_observations(&poses).unwrap();
        for mut m in loaded {
            m.move_observations(&poses).unwrap();
            assert_eq!(m, mem);
        }
        assert_ne!(mem, map, "the poses moved the map");
    }
}

/// Points are kept on the grid the file stores exactly: a version-3 file written before the
/// grid (points off it) loads with its points moved onto the grid, by at most half a step.
#[test]
fn points_are_on_the_grid() {
    let map = small_map(LabelStorage::TopK(3));
    for obs in map.observations.values().map(|k| &k.observation) {
        for p in &obs.points_in_camera {
            for v in p {
                assert_eq!(grid_point(*v), *v);
            }
        }
    }
    let mut off_grid = map.clone();
    for obs in off_grid
        .observations
        .values_mut()
        .map(|k| &mut k.observation)
    {
        for p in &mut obs.points_in_camera {
            p[0] += 0.3 / POINT_STEPS_PER_M;
        }
    }
    let loaded = SemanticVoxelMap::from_bytes(&off_grid.encode(3), Path::new("old.pvmap")).unwrap();
    assert_eq!(loaded, map);
}

/// A map that froze keyframes keeps its frozen signed distance field through its file
/// (version 5); a field with a value that is not finite or a negative weight is refused,
/// naming the file, and a version-4 file of the same map loads without the field.
#[test]
fn the_frozen_distance_field_survives_the_file_and_forgeries_are_refused() {
    let mut map = small_map(LabelStorage::TopK(3));
    map.config.max_kept_keyframes = std::num::NonZeroUsize::new(1);
    map.enforce_budget_for_tests();
    assert!(map.frozen_tsdf.is_some() && map.frozen_ids.len() == 1);
    let loaded = SemanticVoxelMap::from_bytes(&map.to_bytes(), Path::new("m.pvmap")).unwrap();
    assert_eq!(loaded, map);
    let old = SemanticVoxelMap::from_bytes(&map.encode(4), Path::new("old.pvmap")).unwrap();
    assert!(old.frozen_tsdf.is_none());
    let e = old.tsdf(&old.tsdf_config()).unwrap_err().to_string();
    assert!(e.contains("version 4 or older"), "{e}");
    for (value, weight) in [(f32::NAN, 1.0), (0.0, -1.0), (f32::INFINITY, 1.0)] {
        let mut forged = map.clone();
        let tsdf = forged.frozen_tsdf.as_mut().unwrap();
        let (sdf, weights) = tsdf.first_block_mut().unwrap();
        sdf[3] = value;
        weights[3] = weight;
        let e = SemanticVoxelMap::from_bytes(&forged.to_bytes(), Path::new("forged.pvmap"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("forged.pvmap: ") && e.contains("signed distance"),
            "{e}"
        );
    }
}

/// A version-3 or -4 payload whose claimed size is absurd, or whose deflate stream is cut, is
/// refused with the file named (checksums fixed up so only the payload is wrong).
#[test]
fn forged_payloads_are_refused() {
    let map = small_map(LabelStorage::TopK(3));
    for v3 in [map.encode(3), map.to_bytes()] {
        let header = 8 + 4 + 4 * 4 + 4 + 4 + 1 + 4;
        let seal = |mut b: Vec<u8>| {
            let crc = crc32fast::hash(&b);
            b.extend_from_slice(&crc.to_le_bytes());
            b
        };
        let mut huge = v3[..v3.len() - 4].to_vec();
        huge[header..header + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        let e = SemanticVoxelMap::from_bytes(&seal(huge), Path::new("huge.pvmap")).unwrap_err();
        assert!(
            e.to_string().contains("huge.pvmap") && e.to_string().contains("claims"),
            "{e}"
        );
        let cut = v3[..header + 8 + 10].to_vec();
        let e = SemanticVoxelMap::from_bytes(&seal(cut), Path::new("cut.pvmap")).unwrap_err();
        assert!(e.to_string().contains("cut.pvmap"), "{e}");
    }
}
