//! Inputs the fuzz targets (`fuzz/`) once crashed on, each read as the target reads it; every
//! one must now give a value or an error, and a parsed value must round-trip.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use pvmap::core::Trajectory;

fn input(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/fuzz")
            .join(name),
    )
    .unwrap()
}

/// tum_trajectory: a quaternion component of 1e206 made the norm overflow and the parsed pose a
/// zero rotation, which wrote back as text that no longer parsed. Now it normalises.
#[test]
fn huge_quaternion_component() {
    let text = String::from_utf8(input("tum_trajectory-huge-quaternion.txt")).unwrap();
    let t = Trajectory::parse_tum(&text, Path::new("crash.txt")).unwrap();
    for p in t.poses() {
        let q = p.world_from_camera.rotation.quaternion();
        assert!((q.norm() - 1.0).abs() < 1e-12, "{q:?}");
    }
    let again = Trajectory::parse_tum(&t.to_tum_string(), Path::new("again.txt")).unwrap();
    assert_eq!(again.len(), t.len());
}
