//! The CPU inference engine (`pvmap_pvnet::infer`) against burn's forward on the same weights.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Device, Distribution, Tensor};
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_pvnet::data::{batch, prepare, Prepared};
use pvmap_pvnet::infer::{CpuCloud, CpuPixelNet, CpuPvNet, CpuVoxelNet, Isa};
use pvmap_pvnet::{BackboneKind, Branch, PixelNetConfig, PvNetConfig, VoxelNetConfig};
use pvmap_semantics::LabelSet;
use pvmap_sim::{look_pose, render, ScenePreset};

/// Gives every rank-1 parameter (biases, batch-norm γ, β, running mean and variance) values
/// in [0.5, 1.5], so the folded batch norm is far from the identity.
struct Perturb {
    device: Device,
}

impl ModuleMapper for Perturb {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if D != 1 {
            return param;
        }
        let device = self.device.clone();
        param.map(|t| {
            let dims = t.dims();
            Tensor::random(dims, Distribution::Uniform(0.5, 1.5), &device)
        })
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    let scale = b.iter().map(|y| y.abs()).fold(0.0, f32::max);
    (diff, scale)
}

fn vec4(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Asserts that the compiled PixelNet of `config` (batch norm perturbed), on every kernel
/// choice this CPU supports, gives burn's scores on a 64x96 random image to 1e-4 of their
/// size, twice in a row (the second forward on reused buffers), and that the scores are not
/// degenerate.
fn assert_pixelnet_matches_burn(config: &PixelNetConfig, device: &Device) {
    let net = config.init(device).map(&mut Perturb {
        device: device.clone(),
    });
    let compiled = CpuPixelNet::compile(&net).unwrap();
    assert_eq!(compiled.isa(), Isa::detect());
    let [h, w] = [64, 96];
    let rgb = Tensor::<4>::random([1, 3, h, w], Distribution::Normal(0.0, 1.0), device);
    let input = rgb.clone().into_data().try_to_vec::<f32>().unwrap();
    let expected = vec4(net.forward(rgb));
    let trunk = config.backbone;
    for kernels in Isa::supported() {
        let engine = compiled.clone().with_isa(kernels).unwrap();
        for pass in 0..2 {
            let got = engine.forward(&input, [h, w]).unwrap();
            let (diff, scale) = max_abs_diff(&got, &expected);
            assert!(scale > 0.1, "{trunk:?}: degenerate scores (max {scale})");
            assert!(
                diff <= 1e-4 * scale.max(1.0),
                "{trunk:?} on {kernels} (pass {pass}): max diff {diff}, scale {scale}"
            );
        }
    }
}

#[test]
fn kernels_the_cpu_lacks_are_refused() {
    // Expect: with_isa accepts exactly the choices this CPU supports.
    let device = Device::flex();
    let engine = CpuPixelNet::compile(&PixelNetConfig::small(4).init(&device)).unwrap();
    for kernels in Isa::ALL {
        let result = engine.clone().with_isa(kernels);
        assert_eq!(result.is_ok(), kernels.is_supported(), "{kernels}");
        if let Ok(e) = result {
            assert_eq!(e.isa(), kernels);
        }
    }
}

fn frame(config: &PvNetConfig) -> Prepared {
    let labels = LabelSet::sun_rgbd_37();
    let scene = ScenePreset::LivingRoom.build(5);
    let camera = PinholeCamera::new(80.0, 80.0, 47.5, 31.5, 96, 64).unwrap();
    let centre = scene.free_space().centre().cast::<f64>();
    let pose = look_pose(centre, 0.7, -0.2);
    let r = render(&scene, &camera, &pose);
    let frame = RgbdFrame::new(0.0, r.rgb(), r.depth_m.clone()).unwrap();
    prepare(&frame, &camera, None, labels.void(), config).unwrap()
}

#[test]
fn small_network_matches_burn_on_every_branch() {
    // Expect: Pixel, Voxel and Fused scores of the compiled small model equal burn's to 1e-4
    // of their size, with batch norm far from the identity.
    let device = Device::flex();
    device.seed(11);
    let mut config = PvNetConfig::small(38);
    config.input_size = [64, 96];
    let net = config.init(&device).unwrap();
    let net = net.map(&mut Perturb {
        device: device.clone(),
    });
    let engine = CpuPvNet::compile(&net).unwrap();
    let prepared = frame(&config);
    let clouds = prepared.clouds.each_ref().map(|c| CpuCloud {
        points: &c.points,
        valid: &c.valid,
        grid: c.grid,
    });
    for branch in [Branch::Pixel, Branch::Voxel, Branch::Fused] {
        let (input, _) = batch(&[&prepared], &device).unwrap();
        let expected = vec4(net.forward(input, branch));
        let got = engine
            .forward(&prepared.rgb, prepared.size, clouds, branch)
            .unwrap();
        let (diff, scale) = max_abs_diff(&got, &expected);
        assert!(scale > 0.1, "{branch:?}: degenerate scores (max {scale})");
        assert!(
            diff <= 1e-4 * scale.max(1.0),
            "{branch:?}: max |engine - burn| {diff} (scores up to {scale})"
        );
    }
}

#[test]
fn vgg16_pixelnet_with_a_5x5_context_matches_burn() {
    // Expect: the VGG-16 trunk (no batch norm) with a 5x5 context stack on a 2x2 pool5 equals
    // burn's PixelNet forward to 1e-4 of the scores' size.
    let device = Device::flex();
    device.seed(12);
    let config = PixelNetConfig {
        backbone: BackboneKind::Vgg16,
        classes: 5,
        context_channels: 24,
        context_kernel: 5,
        context_layers: 2,
        skip_channels: 8,
    };
    assert_pixelnet_matches_burn(&config, &device);
}

#[test]
fn voxelnet_matches_burn_with_empty_cells_and_an_empty_cloud() {
    // Expect: per-point scores equal burn's (1e-4 relative) for a cloud with 30 % empty cells
    // and for one with no point at all (burn's max pool then sees only sunk features).
    let device = Device::flex();
    device.seed(13);
    let net = VoxelNetConfig::small(7).init(&device).map(&mut Perturb {
        device: device.clone(),
    });
    let engine = CpuVoxelNet::compile(&net).unwrap();
    let n = 1500;
    let points = Tensor::<3>::random([1, 6, n], Distribution::Normal(0.0, 1.0), &device);
    let keep = Tensor::<3>::random([1, 1, n], Distribution::Uniform(0.0, 1.0), &device)
        .greater_elem(0.3)
        .float();
    for valid in [keep, Tensor::<3>::zeros([1, 1, n], &device)] {
        let p = points.clone().into_data().try_to_vec::<f32>().unwrap();
        let v = valid.clone().into_data().try_to_vec::<f32>().unwrap();
        let expected = net
            .point_scores(points.clone(), valid)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let got = engine.point_scores(&p, &v).unwrap();
        let (diff, scale) = max_abs_diff(&got, &expected);
        assert!(
            diff <= 1e-4 * scale.max(1.0),
            "max diff {diff}, scale {scale}"
        );
    }
}

#[test]
fn resnet_pixelnets_match_burn() {
    // Expect: ResNet-18 (basic blocks) and ResNet-101 (bottlenecks) trunks, with their 7x7
    // stride-2 stem, 3x3 stride-2 pool, stride-2 blocks and shortcuts, give burn's PixelNet
    // scores to 1e-4 of their size.
    let device = Device::flex();
    for (seed, backbone) in [(15, BackboneKind::ResNet18), (16, BackboneKind::ResNet101)] {
        device.seed(seed);
        let config = PixelNetConfig {
            backbone,
            classes: 6,
            context_channels: 16,
            context_kernel: 3,
            context_layers: 2,
            skip_channels: 8,
        };
        assert_pixelnet_matches_burn(&config, &device);
    }
}

#[test]
fn bad_inputs_are_errors() {
    // Expect: inputs of the wrong size are errors naming the sizes, not panics.
    let device = Device::flex();
    let small = CpuPixelNet::compile(&PixelNetConfig::small(4).init(&device)).unwrap();
    let err = small.forward(&[0.0; 3 * 64 * 60], [64, 60]).unwrap_err();
    assert!(err.to_string().contains("64x60"), "{err}");
    let err = small.forward(&[0.0; 10], [64, 64]).unwrap_err();
    assert!(err.to_string().contains("10 values"), "{err}");
    let voxel = CpuVoxelNet::compile(&VoxelNetConfig::small(4).init(&device)).unwrap();
    assert!(voxel.point_scores(&[0.0; 11], &[1.0; 2]).is_err());
    assert!(voxel.point_scores(&[], &[]).is_err());
}

#[test]
fn segmenter_on_the_engine_gives_burns_probabilities() {
    // Expect: on the CPU device the segmenter uses the engine by default, and its
    // probabilities equal those of burn's forward (with_engine(false)) to 1e-5.
    use pvmap_pvnet::PvNetSegmenter;
    use pvmap_semantics::Segmenter;
    let device = Device::flex();
    device.seed(14);
    let labels = LabelSet::sun_rgbd_37();
    let mut config = PvNetConfig::small(labels.len());
    config.input_size = [64, 96];
    let net = config.init(&device).unwrap().map(&mut Perturb {
        device: device.clone(),
    });
    let scene = ScenePreset::Office.build(2);
    let camera = PinholeCamera::new(80.0, 80.0, 47.5, 31.5, 96, 64).unwrap();
    let pose = look_pose(scene.free_space().centre().cast::<f64>(), 2.0, -0.1);
    let r = render(&scene, &camera, &pose);
    let frame = RgbdFrame::new(0.0, r.rgb(), r.depth_m.clone()).unwrap();
    let mut fast =
        PvNetSegmenter::new(net.clone(), config.clone(), labels.clone(), device.clone()).unwrap();
    assert!(fast.uses_engine());
    let mut slow = PvNetSegmenter::new(net, config, labels, device)
        .unwrap()
        .with_engine(false)
        .unwrap();
    assert!(!slow.uses_engine());
    let a = fast.segment(&frame, &camera).unwrap();
    let b = slow.segment(&frame, &camera).unwrap();
    let (diff, _) = max_abs_diff(a.as_slice(), b.as_slice());
    assert!(diff <= 1e-5, "max probability difference {diff}");
}

#[test]
fn segmenter_at_native_resolution_gives_the_frame_output_before_its_resize() {
    // Expect: by default the segmenter answers at the network's 96x64 with a distribution per
    // pixel, and with_native_resolution(false)'s answer (192x128) is that image resized bilinearly with
    // half-pixel centres (an independent scalar resize here), to 1e-6.
    use pvmap_pvnet::PvNetSegmenter;
    use pvmap_semantics::Segmenter;
    let device = Device::flex();
    device.seed(15);
    let labels = LabelSet::sun_rgbd_37();
    let mut config = PvNetConfig::small(labels.len());
    config.input_size = [64, 96];
    let net = config.init(&device).unwrap().map(&mut Perturb {
        device: device.clone(),
    });
    let scene = ScenePreset::Office.build(2);
    let camera = PinholeCamera::new(160.0, 160.0, 95.5, 63.5, 192, 128).unwrap();
    let pose = look_pose(scene.free_space().centre().cast::<f64>(), 2.0, -0.1);
    let r = render(&scene, &camera, &pose);
    let frame = RgbdFrame::new(0.0, r.rgb(), r.depth_m.clone()).unwrap();
    let mut frame_size =
        PvNetSegmenter::new(net.clone(), config.clone(), labels.clone(), device.clone())
            .unwrap()
            .with_native_resolution(false);
    let mut native = PvNetSegmenter::new(net, config, labels, device).unwrap();
    assert!(native.native_resolution());
    assert_eq!(frame_size.output_size(192, 128), (192, 128));
    assert_eq!(native.output_size(192, 128), (96, 64));
    let small = native.segment(&frame, &camera).unwrap();
    let big = frame_size.segment(&frame, &camera).unwrap();
    assert_eq!((small.width(), small.height()), (96, 64));
    assert_eq!((big.width(), big.height()), (192, 128));
    let c = small.classes();
    let p = small.as_slice();
    for pixel in p.chunks_exact(c) {
        let sum: f32 = pixel.iter().sum();
        assert!((sum - 1.0).abs() < 1e-5, "a native pixel sums to {sum}");
    }
    // Half-pixel source coordinate of output index `o` (clamped below at 0), its two taps.
    let taps = |o: usize, from: usize, to: usize| {
        let s = ((o as f64 + 0.5) * from as f64 / to as f64 - 0.5).max(0.0);
        let lo = (s.floor() as usize).min(from - 1);
        let hi = (lo + 1).min(from - 1);
        (lo, hi, (s - lo as f64) as f32)
    };
    let mut worst = 0.0f32;
    for y in 0..128 {
        let (y0, y1, ty) = taps(y, 64, 128);
        for x in 0..192 {
            let (x0, x1, tx) = taps(x, 96, 192);
            let at = |yy: usize, xx: usize, k: usize| p[(yy * 96 + xx) * c + k];
            let got = big.pixel(x as u32, y as u32).unwrap();
            for (k, &g) in got.iter().enumerate() {
                let top = at(y0, x0, k) * (1.0 - tx) + at(y0, x1, k) * tx;
                let bottom = at(y1, x0, k) * (1.0 - tx) + at(y1, x1, k) * tx;
                let want = top * (1.0 - ty) + bottom * ty;
                worst = worst.max((g - want).abs());
            }
        }
    }
    assert!(
        worst <= 1e-6,
        "largest difference from the bilinear resize {worst}"
    );
}
