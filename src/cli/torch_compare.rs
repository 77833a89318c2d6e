//! `pvmap bench pvnet --torch DIR`: PixelNet and VoxelNet with weights made in PyTorch, timed
//! and compared with PyTorch's outputs (the folder is written by `bench/compare_pvnet.py`), on
//! pvmap's CPU inference engine (`pvmap_pvnet::infer`) and on burn's own forward.
//!
//! The folder holds `meta.json` (the architectures and input sizes), `pixelnet.pt` and
//! `voxelnet.pt` (PyTorch state dicts under pvmap's module paths), the inputs and PyTorch's
//! outputs as raw little-endian f32 (`pixel_input.f32`, `pixel_output.f32`,
//! `voxel_points.f32`, `voxel_valid.f32`, `voxel_output.f32`). pvmap's figures go to
//! `pvmap.json` beside them.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use burn::tensor::{Device, Tensor, TensorData};
use pvmap::core::cpu::CpuInfo;
use pvmap::pvnet::infer::{CpuPixelNet, CpuVoxelNet, Isa};
use pvmap::pvnet::net::BackboneKind;
use pvmap::pvnet::net::PixelNetConfig;
use pvmap::pvnet::net::VoxelNetConfig;
use pvmap::pvnet::weights::{import_into, NameMap};
use serde::Deserialize;
use serde_json::json;

#[derive(Debug, Deserialize)]
struct Meta {
    pixel: PixelMeta,
    voxel: VoxelMeta,
    repeats: usize,
}

#[derive(Debug, Deserialize)]
struct PixelMeta {
    trunk: String,
    classes: usize,
    context_channels: usize,
    context_kernel: usize,
    context_layers: usize,
    skip_channels: usize,
    size: [usize; 2],
}

#[derive(Debug, Deserialize)]
struct VoxelMeta {
    classes: usize,
    local: Vec<usize>,
    global: Vec<usize>,
    head: Vec<usize>,
    points: usize,
}

/// Reads `len` little-endian f32 values from `path`.
fn read_f32(path: &Path, len: usize) -> Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    ensure!(
        bytes.len() == 4 * len,
        "{}: {} bytes, expected {} ({len} f32 values)",
        path.display(),
        bytes.len(),
        4 * len
    );
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> (f64, f64) {
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| f64::from((x - y).abs()))
        .fold(0.0, f64::max);
    let scale = b.iter().map(|y| f64::from(y.abs())).fold(0.0, f64::max);
    (diff, scale)
}

/// Median seconds of `repeats` runs of `f` after one warm-up, and the last output.
fn time<T>(repeats: usize, mut f: impl FnMut() -> Result<T>) -> Result<(f64, T)> {
    let mut out = f()?;
    let mut samples = Vec::new();
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        out = f()?;
        samples.push(t.elapsed().as_secs_f64());
    }
    samples.sort_by(f64::total_cmp);
    Ok((samples[samples.len() / 2], out))
}

/// Runs the comparison in `dir` on `kernels`, timing burn's forward too where `with_burn`.
pub fn run(dir: &Path, with_burn: bool, kernels: Isa) -> Result<ExitCode> {
    let meta_path = dir.join("meta.json");
    let meta: Meta = serde_json::from_str(
        &std::fs::read_to_string(&meta_path)
            .with_context(|| format!("reading {}", meta_path.display()))?,
    )
    .with_context(|| format!("parsing {}", meta_path.display()))?;
    let device = Device::flex();
    let names = NameMap::default();

    // PixelNet.
    let p = &meta.pixel;
    let Some(backbone) = BackboneKind::parse(&p.trunk) else {
        bail!(
            "{}: trunk {:?} is not one pvmap knows",
            meta_path.display(),
            p.trunk
        );
    };
    let config = PixelNetConfig {
        backbone,
        classes: p.classes,
        context_channels: p.context_channels,
        context_kernel: p.context_kernel,
        context_layers: p.context_layers,
        skip_channels: p.skip_channels,
    };
    let (pixel, report) = import_into(config.init(&device), &dir.join("pixelnet.pt"), &names)?;
    println!(
        "pixelnet.pt: {} tensors loaded, {} unused {:?}",
        report.applied,
        report.unused.len(),
        report.unused.iter().take(3).collect::<Vec<_>>()
    );
    let [h, w] = p.size;
    let input = read_f32(&dir.join("pixel_input.f32"), 3 * h * w)?;
    let expected = read_f32(&dir.join("pixel_output.f32"), p.classes * h * w)?;
    let pixel_burn = with_burn
        .then(|| {
            let (s, out) = time(meta.repeats, || {
                let x =
                    Tensor::<4>::from_data(TensorData::new(input.clone(), [1, 3, h, w]), &device);
                pixel
                    .forward(x)
                    .into_data()
                    .try_to_vec::<f32>()
                    .map_err(|e| anyhow::anyhow!("reading PixelNet's output: {e:?}"))
            })?;
            anyhow::Ok((s, max_abs_diff(&out, &expected).0))
        })
        .transpose()?;
    let engine = CpuPixelNet::compile(&pixel)?.with_isa(kernels)?;
    let (pixel_s, out) = time(meta.repeats, || Ok(engine.forward(&input, [h, w])?))?;
    let (pixel_diff, pixel_scale) = max_abs_diff(&out, &expected);
    let pixel_held_mb = engine.held_bytes() as f64 / (1 << 20) as f64;

    // VoxelNet.
    let v = &meta.voxel;
    let config = VoxelNetConfig {
        classes: v.classes,
        local: v.local.clone(),
        global: v.global.clone(),
        head: v.head.clone(),
    };
    let (voxel, report) = import_into(config.init(&device), &dir.join("voxelnet.pt"), &names)?;
    println!(
        "voxelnet.pt: {} tensors loaded, {} unused {:?}",
        report.applied,
        report.unused.len(),
        report.unused.iter().take(3).collect::<Vec<_>>()
    );
    let n = v.points;
    let points = read_f32(&dir.join("voxel_points.f32"), 6 * n)?;
    let valid = read_f32(&dir.join("voxel_valid.f32"), n)?;
    let expected = read_f32(&dir.join("voxel_output.f32"), v.classes * n)?;
    let voxel_burn = with_burn
        .then(|| {
            let (s, out) = time(meta.repeats, || {
                let x = Tensor::<3>::from_data(TensorData::new(points.clone(), [1, 6, n]), &device);
                let m = Tensor::<3>::from_data(TensorData::new(valid.clone(), [1, 1, n]), &device);
                voxel
                    .point_scores(x, m)
                    .into_data()
                    .try_to_vec::<f32>()
                    .map_err(|e| anyhow::anyhow!("reading VoxelNet's output: {e:?}"))
            })?;
            anyhow::Ok((s, max_abs_diff(&out, &expected).0))
        })
        .transpose()?;
    let engine = CpuVoxelNet::compile(&voxel)?;
    let (voxel_s, out) = time(meta.repeats, || Ok(engine.point_scores(&points, &valid)?))?;
    let (voxel_diff, voxel_scale) = max_abs_diff(&out, &expected);

    let threads = rayon::current_num_threads();
    let median = meta.repeats.max(1);
    let cpu = CpuInfo::detect();
    let burn_text = |b: Option<(f64, f64)>| match b {
        Some((s, d)) => format!("; burn flex {:.1} ms, max |diff| {d:.2e}", s * 1e3),
        None => "; burn not timed".to_owned(),
    };
    println!(
        "pvmap ({threads} threads, median of {median}), CPU engine on {kernels} kernels \
         (faer GEMM {}): PixelNet-{} at {h}x{w} {:.1} ms, max |diff| {pixel_diff:.2e} (outputs \
         up to {pixel_scale:.2}, {pixel_held_mb:.0} MiB of buffers kept for reuse){}; VoxelNet at {n} points {:.1} ms, max |diff| \
         {voxel_diff:.2e} (outputs up to {voxel_scale:.2}){}",
        Isa::faer_gemm(),
        p.trunk,
        pixel_s * 1e3,
        burn_text(pixel_burn),
        voxel_s * 1e3,
        burn_text(voxel_burn),
    );
    let report = json!({
        "cpu": cpu,
        "kernels": kernels.name(),
        "faer_gemm": Isa::faer_gemm(),
        "threads": threads,
        "pixel_ms": pixel_s * 1e3,
        "pixel_max_abs_diff": pixel_diff,
        "pixel_max_abs_output": pixel_scale,
        "pixel_buffers_held_mib": pixel_held_mb,
        "pixel_burn_ms": pixel_burn.map(|b| b.0 * 1e3),
        "pixel_burn_max_abs_diff": pixel_burn.map(|b| b.1),
        "voxel_ms": voxel_s * 1e3,
        "voxel_max_abs_diff": voxel_diff,
        "voxel_max_abs_output": voxel_scale,
        "voxel_burn_ms": voxel_burn.map(|b| b.0 * 1e3),
        "voxel_burn_max_abs_diff": voxel_burn.map(|b| b.1),
    });
    let out_path = dir.join("pvmap.json");
    std::fs::write(&out_path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", out_path.display()))?;
    Ok(ExitCode::SUCCESS)
}
