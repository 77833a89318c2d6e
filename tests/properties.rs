//! Round-trip and no-panic properties of every file format pvmap reads (proptest, seeded by
//! proptest's deterministic default config): writing then reading gives back what was
//! written, and arbitrary bytes give a value or an error, never a panic. The coverage-guided
//! fuzz targets in `fuzz/` run the no-panic half for much longer.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use pvmap::core::io::camera_file::CameraFile;
use pvmap::core::io::tum::{parse_associations, parse_image_list};
use pvmap::core::ply::{encode_ply, parse_ply};
use pvmap::core::trajectory::parse_log;
use pvmap::core::{
    Image, PinholeCamera, PlyEncoding, PointCloud, PointProperty, RgbdFrame, ScalarKind, Se3,
    StampedPose, Trajectory,
};
use pvmap::map::{MapConfig, SemanticVoxelMap};
use pvmap::pipeline::PipelineConfig;
use pvmap::semantics::ProbabilityImage;
use pvmap::slam::g2o::{parse_g2o, InformationPolicy};

fn pose() -> impl Strategy<Value = Se3> {
    (
        prop::array::uniform3(-50.0f64..50.0),
        prop::array::uniform3(-3.0f64..3.0),
    )
        .prop_map(|(t, r)| {
            Se3::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2])),
            )
        })
}

fn close(a: &Se3, b: &Se3) -> bool {
    (a.translation.vector - b.translation.vector).norm() < 1e-9
        && a.rotation.angle_to(&b.rotation) < 1e-9
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 64,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// A trajectory written as TUM text parses back to the same timestamps and poses.
    #[test]
    fn tum_trajectory_round_trips(
        start in -1e6f64..1e6,
        steps in prop::collection::vec((1e-3f64..10.0, pose()), 0..40),
    ) {
        let mut t = start;
        let poses: Vec<StampedPose> = steps
            .into_iter()
            .map(|(dt, p)| {
                t += dt;
                StampedPose { timestamp_s: t, world_from_camera: p }
            })
            .collect();
        let trajectory = Trajectory::new(poses).unwrap();
        let again = Trajectory::parse_tum(&trajectory.to_tum_string(), Path::new("t.txt")).unwrap();
        prop_assert_eq!(again.len(), trajectory.len());
        for (a, b) in again.poses().iter().zip(trajectory.poses()) {
            prop_assert_eq!(a.timestamp_s, b.timestamp_s);
            prop_assert!(close(&a.world_from_camera, &b.world_from_camera));
        }
    }

    /// An image list written line by line parses back to the same entries.
    #[test]
    fn image_list_round_trips(
        stamps in prop::collection::btree_set(0u64..10_000_000, 0..50),
        comment in "[ -~]{0,30}",
    ) {
        let mut text = format!("# {comment}\n");
        for s in &stamps {
            text.push_str(&format!("{}.{:06} rgb/{s}.png\n", s / 1_000_000, s % 1_000_000));
        }
        let entries = parse_image_list(&text, Path::new("rgb.txt")).unwrap();
        prop_assert_eq!(entries.len(), stamps.len());
        for (e, s) in entries.iter().zip(&stamps) {
            prop_assert!((e.timestamp_s - *s as f64 * 1e-6).abs() < 1e-9);
            let expected = format!("rgb/{s}.png");
            prop_assert_eq!(e.relative_path.to_str().unwrap(), expected.as_str());
        }
    }

    /// A cloud with colours and typed properties survives binary PLY exactly and ASCII PLY to
    /// f32 precision.
    #[test]
    fn ply_round_trips(
        points in prop::collection::vec(
            (prop::array::uniform3(-1e4f32..1e4), prop::array::uniform3(any::<u8>()), any::<u16>(), -1.0f32..1.0),
            0..200,
        ),
    ) {
        let cloud = PointCloud {
            positions: points.iter().map(|(p, ..)| Point3::from(*p)).collect(),
            colors: Some(points.iter().map(|(_, c, ..)| *c).collect()),
            properties: vec![
                PointProperty {
                    name: "label".into(),
                    kind: ScalarKind::U16,
                    values: points.iter().map(|(_, _, l, _)| f64::from(*l)).collect(),
                },
                PointProperty {
                    name: "confidence".into(),
                    kind: ScalarKind::F32,
                    values: points.iter().map(|(.., c)| f64::from(*c)).collect(),
                },
            ],
        };
        let binary = encode_ply(&cloud, PlyEncoding::BinaryLittleEndian).unwrap();
        prop_assert_eq!(&parse_ply(&binary, Path::new("b.ply")).unwrap(), &cloud);
        let ascii = encode_ply(&cloud, PlyEncoding::Ascii).unwrap();
        prop_assert_eq!(&parse_ply(&ascii, Path::new("a.ply")).unwrap(), &cloud);
    }

    /// g2o text → graph → text → graph gives the same graph.
    #[test]
    fn g2o_round_trips(
        nodes in prop::collection::vec(pose(), 1..12),
        edges in prop::collection::vec((any::<prop::sample::Index>(), any::<prop::sample::Index>(), pose(), 0.1f64..1e4), 0..20),
    ) {
        let mut text = String::new();
        for (i, p) in nodes.iter().enumerate() {
            let v = pvmap::core::se3::tum_from_pose(p);
            text.push_str(&format!("VERTEX_SE3:QUAT {} {} {} {} {} {} {} {}\n", i * 3, v[0], v[1], v[2], v[3], v[4], v[5], v[6]));
        }
        for (a, b, m, w) in edges.iter().filter(|_| nodes.len() > 1) {
            // Two distinct nodes (a self-edge is refused).
            let n = nodes.len();
            let a = a.index(n);
            let b = (a + 1 + b.index(n - 1)) % n;
            let (a, b) = (a * 3, b * 3);
            let v = pvmap::core::se3::tum_from_pose(m);
            text.push_str(&format!("EDGE_SE3:QUAT {a} {b} {} {} {} {} {} {} {}", v[0], v[1], v[2], v[3], v[4], v[5], v[6]));
            for r in 0..6 {
                for c in r..6 {
                    text.push_str(if r == c { " " } else { " 0" });
                    if r == c {
                        text.push_str(&w.to_string());
                    }
                }
            }
            text.push('\n');
        }
        text.push_str("FIX 0\n");
        let first = parse_g2o(&text, Path::new("g.g2o"), InformationPolicy::Reject).unwrap();
        let second = parse_g2o(&first.to_g2o_string(), Path::new("again.g2o"), InformationPolicy::Reject).unwrap();
        prop_assert_eq!(&second.ids, &first.ids);
        prop_assert_eq!(&second.graph.fixed(), &first.graph.fixed());
        prop_assert_eq!(second.graph.edges().len(), first.graph.edges().len());
        for (a, b) in second.graph.poses().iter().zip(first.graph.poses()) {
            prop_assert!(close(a, b));
        }
        for (a, b) in second.g2o_information.iter().zip(&first.g2o_information) {
            prop_assert!((a - b).abs().max() < 1e-9 * b.abs().max());
        }
    }

    /// A camera file written by pvmap reads back to the same intrinsics and depth factor.
    #[test]
    fn camera_file_round_trips(
        f in prop::array::uniform2(10.0f64..2000.0),
        size in (2u32..4000, 2u32..4000),
        c in prop::array::uniform2(0.0f64..1.0),
        depth_factor in prop::option::of(1.0f32..1e5),
    ) {
        let camera = PinholeCamera::new(f[0], f[1], c[0] * f64::from(size.0 - 1), c[1] * f64::from(size.1 - 1), size.0, size.1).unwrap();
        let file = CameraFile { depth_factor, ..CameraFile::from(&camera) };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("camera.toml");
        file.write(&path).unwrap();
        prop_assert_eq!(CameraFile::read(&path).unwrap(), file);
    }

    /// A pipeline config written as TOML reads back equal.
    #[test]
    fn pipeline_config_round_trips(
        voxel in 0.005f32..0.2,
        top_k in 0usize..=64,
        stride in 1usize..8,
        features in 100usize..3000,
        seed in any::<u64>(),
        loop_closure in any::<bool>(),
    ) {
        let mut config = PipelineConfig::default();
        config.mapping.voxel_size_m = voxel;
        config.mapping.storage = match top_k {
            0 => pvmap::map::LabelStorage::Full,
            k => pvmap::map::LabelStorage::TopK(k),
        };
        config.mapping.pixel_stride = stride;
        config.tracking.orb.features = features;
        config.tracking.seed = seed;
        config.tracking.loop_closure.enabled = loop_closure;
        config.reanchor_every_loops = std::num::NonZeroUsize::new(top_k % 3);
        let text = toml::to_string(&config).unwrap();
        prop_assert_eq!(PipelineConfig::from_toml(&text, Path::new("c.toml")).unwrap(), config);
    }

    /// A map encoded to the native format decodes to a map that encodes to the same bytes.
    #[test]
    fn map_file_round_trips(
        depth in prop::collection::vec(0.3f32..6.0, 24 * 16),
        classes in 2usize..8,
        logits in prop::collection::vec(-3.0f32..3.0, 24 * 16 * 8),
        keyframe in any::<u64>(),
        at in pose(),
    ) {
        let (w, h) = (24u32, 16u32);
        let camera = PinholeCamera::new(20.0, 20.0, 11.5, 7.5, w, h).unwrap();
        let rgb = Image::from_fn(w, h, |x, y| [x as u8 * 9, y as u8 * 13, 77]);
        let depth = Image::from_vec(w, h, depth).unwrap();
        let frame = RgbdFrame::new(0.0, rgb, depth).unwrap();
        let mut probabilities = Vec::with_capacity((w * h) as usize * classes);
        for px in logits.chunks(8).take((w * h) as usize) {
            let e: Vec<f32> = px[..classes].iter().map(|l| l.exp()).collect();
            let sum: f32 = e.iter().sum();
            probabilities.extend(e.iter().map(|v| v / sum));
        }
        let probabilities = ProbabilityImage::new(w, h, classes, probabilities).unwrap();
        let mut map = SemanticVoxelMap::new(
            MapConfig {
                pixel_stride: 1,
                ..MapConfig::default()
            },
            classes,
        ).unwrap();
        map.integrate(pvmap::map::ObservationId(keyframe), &at, &frame, &camera, &probabilities).unwrap();
        let bytes = map.to_bytes();
        let again = SemanticVoxelMap::from_bytes(&bytes, Path::new("m.pvmap")).unwrap();
        prop_assert_eq!(again.voxel_count(), map.voxel_count());
        prop_assert_eq!(again.to_bytes(), bytes);
    }

    /// Arbitrary text never panics any text parser.
    #[test]
    fn text_parsers_never_panic(text in "(?s).{0,400}") {
        let p = Path::new("x");
        let _ = parse_image_list(&text, p);
        let _ = parse_associations(&text, p);
        let _ = Trajectory::parse_tum(&text, p);
        let _ = parse_log(&text, p);
        let _ = parse_g2o(&text, p, InformationPolicy::Repair);
        let _ = CameraFile::parse(&text, p);
        let _ = PipelineConfig::from_toml(&text, p);
    }

    /// Numbers in the right places but wrong values (NaN, huge, negative ids) never panic.
    #[test]
    fn g2o_and_tum_lines_with_hostile_numbers_never_panic(
        words in prop::collection::vec(prop::sample::select(vec![
            "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", "FIX", "0", "1", "-1", "nan", "inf", "1e308",
            "-9223372036854775808", "0.5", "\n",
        ]), 0..80),
    ) {
        let text = words.join(" ");
        let p = Path::new("x");
        let _ = parse_g2o(&text, p, InformationPolicy::Repair);
        let _ = parse_g2o(&text, p, InformationPolicy::Reject);
        let _ = Trajectory::parse_tum(&text, p);
        let _ = parse_log(&text, p);
    }

    /// Arbitrary bytes never panic the binary decoders (PLY, the map file).
    #[test]
    fn binary_decoders_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..600), header in 0usize..3) {
        let p = Path::new("x");
        let prefix: &[u8] = match header {
            0 => b"",
            1 => b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
            _ => b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nend_header\n",
        };
        let data = [prefix, &bytes].concat();
        let _ = parse_ply(&data, p);
        let _ = SemanticVoxelMap::from_bytes(&data, p);
    }
}
