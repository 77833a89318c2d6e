//! The built-in room's classes and closure.

use super::*;

/// The class constants are the SUN RGB-D 37 ids of their names.
#[test]
fn class_ids_match_sun_rgbd() {
    assert!(class_names_match(&LabelSet::sun_rgbd_37()));
}

/// Every ray from inside an empty room hits a wall, the floor or the ceiling.
#[test]
fn room_is_closed() {
    let scene = SceneBuilder::room(
        "t",
        [4.0, 3.0, 2.5],
        colors::WHITE,
        Material::Tiles {
            color: [0.7; 3],
            size_m: 0.3,
        },
        1,
    )
    .build(Aabb {
        min: Vec3::new(1.0, 1.0, 1.0),
        max: Vec3::new(3.0, 2.0, 1.5),
    });
    let mut rng = crate::rng::Rng::new(2);
    for _ in 0..1000 {
        let d = Vec3::new(
            rng.normal() as f32,
            rng.normal() as f32,
            rng.normal() as f32,
        );
        let (i, hit) = scene
            .intersect(&Ray::new(Vec3::new(2.0, 1.5, 1.2), d))
            .unwrap();
        assert!([class::WALL, class::FLOOR, class::CEILING].contains(&scene.objects()[i].label));
        assert!(hit.t > 0.0);
    }
    assert!(scene.is_solid(&Vec3::new(-0.1, 1.0, 1.0), 0.0));
    assert!(!scene.is_solid(&Vec3::new(0.1, 1.0, 1.0), 0.0));
}
