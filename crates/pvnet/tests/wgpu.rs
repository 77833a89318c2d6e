//! burn's wgpu backend gives the CPU backend's outputs (max |diff| ≤ 1e-3) for the same weights
//! and input, on every branch of the small network at 224×288, and its forward time.
//!
//! Needs the `wgpu` feature and a Vulkan (or Metal/DX12) driver; on Debian the software driver
//! of `mesa-vulkan-drivers` (lavapipe) will do:
//! `cargo test --release -p pvmap-pvnet --features wgpu --test wgpu -- --nocapture`.
#![allow(clippy::unwrap_used, clippy::expect_used)]
#![cfg(feature = "wgpu")]

use std::time::Instant;

use burn::tensor::{Device, DeviceKind, Distribution, Tensor};
use pvmap_pvnet::net::{PointGrid, PvInput, POINT_STRIDES};
use pvmap_pvnet::weights::{self, ModelCard};
use pvmap_pvnet::{Branch, PvNetConfig};

/// A seeded input made on the CPU, copied to `device`.
fn input(config: &PvNetConfig, device: &Device) -> PvInput {
    let cpu = Device::flex();
    cpu.seed(11);
    let [h, w] = config.input_size;
    let to = |t: Tensor<3>| Tensor::<3>::from_data(t.into_data(), device);
    let cloud = |s: usize| {
        let grid = [h / s, w / s];
        let n = grid[0] * grid[1];
        let valid = Tensor::<3>::random([1, 1, n], Distribution::Uniform(0.0, 1.0), &cpu)
            .greater_elem(0.2)
            .float();
        PointGrid {
            points: to(Tensor::random(
                [1, 6, n],
                Distribution::Normal(0.0, 1.0),
                &cpu,
            )),
            valid: to(valid),
            grid,
        }
    };
    let rgb = Tensor::<4>::random([1, 3, h, w], Distribution::Normal(0.0, 1.0), &cpu);
    PvInput {
        rgb: Tensor::from_data(rgb.into_data(), device),
        clouds: POINT_STRIDES.map(cloud),
    }
}

#[test]
fn wgpu_outputs_match_the_cpu_backend() {
    let cpu = Device::flex();
    cpu.seed(5);
    let config = PvNetConfig::small(38);
    let net = config.init(&cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.bpk");
    weights::save(&net, &ModelCard::describe(&config, "small", "test"), &path).unwrap();
    let gpu = Device::wgpu(DeviceKind::DefaultDevice);
    let (gpu_net, _, _) = weights::load(&path, &gpu).unwrap();
    for branch in [Branch::Pixel, Branch::Voxel, Branch::Fused] {
        let a = net
            .forward(input(&config, &cpu), branch)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let t = Instant::now();
        let b = gpu_net
            .forward(input(&config, &gpu), branch)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        assert_eq!(a.len(), b.len());
        let diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        let scale = a.iter().map(|x| x.abs()).fold(0.0f32, f32::max);
        println!("{branch:?}: max |cpu − wgpu| {diff:.2e} (outputs up to {scale:.2}), wgpu forward {ms:.0} ms (first call compiles shaders)");
        assert!(diff <= 1e-3, "{branch:?}: max |cpu − wgpu| = {diff}");
    }
}
