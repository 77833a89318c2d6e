//! `pvmap bench pvnet` and `pvmap bench onnx`: the networks' forward times.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{ensure, Result};

use super::{median_ms, OnnxArgs, PvnetArgs};

fn parse_pair(text: &str, what: &str) -> Result<[usize; 2]> {
    use anyhow::Context;
    let (a, b) = text
        .split_once('x')
        .with_context(|| format!("{what} {text}: expected AxB, e.g. 224x288"))?;
    Ok([a.trim().parse()?, b.trim().parse()?])
}

/// `--kernels NAME`: the named kernels, or the best this CPU has (`with_isa` refuses
/// ones the CPU lacks).
fn kernels_arg(name: Option<&str>) -> Result<pvmap::pvnet::infer::Isa> {
    use pvmap::pvnet::infer::Isa;
    match name {
        None => Ok(Isa::detect()),
        Some(n) => Isa::parse(n)
            .ok_or_else(|| anyhow::anyhow!("--kernels {n}: choose portable, avx2-fma or avx512")),
    }
}

/// Forward times of the Pixel-Voxel network.
pub(super) fn run_pvnet(args: &PvnetArgs) -> Result<ExitCode> {
    if let Some(dir) = &args.torch {
        return super::super::torch_compare::run(
            dir,
            !args.no_burn,
            kernels_arg(args.kernels.as_deref())?,
        );
    }
    use pvmap::core::{DepthImage, PinholeCamera, RgbImage, RgbdFrame};
    use pvmap::pvnet::net::BackboneKind;

    use pvmap::pvnet::data::{batch, prepare};
    use pvmap::pvnet::infer::{CpuCloud, CpuPvNet};
    use pvmap::pvnet::{Branch, PvNetConfig, PvNetSegmenter};
    use pvmap::semantics::{LabelSet, Segmenter};
    let labels = LabelSet::sun_rgbd_37();
    let mut config = match args.model.as_str() {
        "small" => PvNetConfig::small(labels.len()),
        other => {
            let Some(kind) = other.strip_prefix("paper-").and_then(BackboneKind::parse) else {
                anyhow::bail!(
                    "--model {other}: choose small or paper-vgg16/resnet18/resnet34/resnet101"
                );
            };
            PvNetConfig::paper(kind, labels.len())
        }
    };
    if let Some(size) = &args.size {
        config.input_size = parse_pair(size, "--size")?;
    }
    let [fw, fh] = parse_pair(&args.frame, "--frame")?;
    let device = pvmap::pvnet::Backend::Cpu.device();
    let net = config.init(&device)?;
    // A synthetic frame: a tilted plane with a colour gradient.
    let camera = PinholeCamera::new(
        fw as f64 * 0.82,
        fw as f64 * 0.82,
        fw as f64 / 2.0,
        fh as f64 / 2.0,
        fw as u32,
        fh as u32,
    )?;
    let rgb = RgbImage::from_fn(fw as u32, fh as u32, |x, y| {
        [(x % 256) as u8, (y % 256) as u8, 128]
    });
    let depth = DepthImage::from_fn(fw as u32, fh as u32, |_, y| 1.5 + y as f32 / fh as f32);
    let frame = RgbdFrame::new(0.0, rgb, depth)?;
    let prepared = prepare(&frame, &camera, None, None, &config)?;
    let time = |f: &mut dyn FnMut()| {
        f();
        let samples: Vec<f64> = (0..args.repeats.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect();
        median_ms(samples)
    };
    let [h, w] = config.input_size;
    let kernels = kernels_arg(args.kernels.as_deref())?;
    println!(
        "pvmap bench pvnet: {} at {h}x{w}, {} threads, median of {}; CPU engine (on {kernels} \
         kernels, faer GEMM {}) and burn flex",
        args.model,
        rayon::current_num_threads(),
        args.repeats.max(1),
        pvmap::pvnet::infer::Isa::faer_gemm()
    );
    // A network the engine cannot compile is timed on burn alone.
    let engine = match CpuPvNet::compile(&net) {
        Ok(e) => Some(e.with_isa(kernels)?),
        Err(_) => None,
    };
    let clouds = prepared.clouds.each_ref().map(|g| CpuCloud {
        points: &g.points,
        valid: &g.valid,
        grid: g.grid,
    });
    for branch in [Branch::Pixel, Branch::Voxel, Branch::Fused] {
        let burn_ms = (!args.no_burn).then(|| {
            time(&mut || {
                if let Ok((input, _)) = batch(&[&prepared], &device) {
                    let out = net.forward(input, branch);
                    let _ = out.into_data();
                }
            })
        });
        let engine_ms = engine.as_ref().map(|e| {
            time(&mut || {
                let _ = e.forward(&prepared.rgb, prepared.size, clouds, branch);
            })
        });
        let note = match branch {
            Branch::Voxel => format!(" ({} points)", (h / 4) * (w / 4)),
            _ => String::new(),
        };
        match (engine_ms, burn_ms) {
            (Some(ms), Some(burn_ms)) => println!(
                "{branch:?}_ms {ms:.1} (engine), {burn_ms:.1} (burn), {:.2}x{note}",
                burn_ms / ms
            ),
            (Some(ms), None) => println!("{branch:?}_ms {ms:.1} (engine){note}"),
            (None, Some(burn_ms)) => {
                println!("{branch:?}_ms {burn_ms:.1} (burn; the engine cannot compile this network){note}")
            }
            (None, None) => println!("{branch:?}_ms: the engine does not run this network"),
        }
    }
    let mut segmenter = PvNetSegmenter::new(net, config, labels, device)?;
    let ms = time(&mut || {
        let _ = segmenter.segment(&frame, &camera);
    });
    println!(
        "segment_{fw}x{fh}_ms {ms:.1} ({:.2} Hz, {})",
        1e3 / ms,
        if segmenter.uses_engine() {
            "engine"
        } else {
            "burn"
        }
    );
    Ok(ExitCode::SUCCESS)
}

pub(super) fn run_onnx(args: &OnnxArgs) -> Result<ExitCode> {
    ensure!(args.repeats > 0, "--repeats must be at least 1");
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()?;
    }
    let segmenter = super::super::map::onnx_segmenter(
        args.model.as_deref(),
        args.input_size.as_deref(),
        None,
        args.memory_limit,
    )?;
    let rgb = match &args.image {
        Some(p) => pvmap::core::io::images::read_rgb(p)?,
        None => pvmap::core::RgbImage::from_fn(640, 480, |x, y| {
            [(x % 256) as u8, (y % 256) as u8, ((x + y) % 256) as u8]
        }),
    };
    let [h, w] = segmenter.input_size();
    let input = segmenter.input_for(&rgb)?;
    let time = |f: &mut dyn FnMut() -> Result<()>| -> Result<Vec<f64>> {
        f()?;
        let mut t = Vec::with_capacity(args.repeats);
        for _ in 0..args.repeats {
            let s = Instant::now();
            f()?;
            t.push(s.elapsed().as_secs_f64() * 1e3);
        }
        t.sort_by(f64::total_cmp);
        Ok(t)
    };
    // The output buffer goes back to the engine's pool, as `OnnxSegmenter` does.
    let forward = time(&mut || {
        let scores = segmenter.model().run(&input, [h, w])?;
        segmenter.model().recycle(scores.data);
        Ok(())
    })?;
    // As the pipeline does: each output handed back for the next frame.
    let mut segmenter = segmenter;
    let segment = time(&mut || {
        let p = segmenter.probabilities(&rgb)?;
        pvmap::semantics::Segmenter::recycle(&mut segmenter, p);
        Ok(())
    })?;
    if args.profile {
        let (_, steps) = segmenter.model().run_profiled(&input, [h, w])?;
        let mut by_kind: std::collections::BTreeMap<&str, (usize, f64)> = Default::default();
        for t in &steps {
            let e = by_kind.entry(t.kind).or_default();
            e.0 += 1;
            e.1 += t.ms;
        }
        for (kind, (n, ms)) in &by_kind {
            eprintln!("{kind:>12}: {n:3} steps {ms:8.1} ms");
        }
        let mut slow = steps.clone();
        slow.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        for t in slow.iter().take(12) {
            eprintln!(
                "  {:7.1} ms {:>12} -> {:?} {}",
                t.ms, t.kind, t.output_shape, t.node
            );
        }
    }
    let out = serde_json::json!({
        "model": pvmap::semantics::Segmenter::name(&segmenter),
        "input_size": [h, w],
        "threads": rayon::current_num_threads(),
        "forward_ms_median": forward[forward.len() / 2],
        "forward_ms_min": forward[0],
        "segment_ms_median": segment[segment.len() / 2],
        "frame": [rgb.width(), rgb.height()],
        "repeats": args.repeats,
    });
    println!("{out}");
    Ok(ExitCode::SUCCESS)
}
