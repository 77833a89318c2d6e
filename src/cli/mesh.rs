//! `pvmap mesh RUN`: the semantic mesh of a finished run's map, again, at other settings.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use pvmap::map::{PointColors, SemanticVoxelMap, TsdfConfig, UNLABELLED};
use pvmap::semantics::LabelSet;

/// How mesh vertices are coloured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MeshColors {
    /// The colour of the vertex's class (the other colour is kept as `image_red` …).
    Label,
    /// The mean colour the images gave its voxel (the class colour as `label_red` …).
    Observed,
}

/// Arguments of `pvmap mesh`.
#[derive(Debug, Args)]
pub struct MeshArgs {
    /// A run folder written by `pvmap map` (its `map.pvmap` and `labels.tsv`).
    run: PathBuf,
    /// Voxel edge of the signed distance field, metres (default: the map's).
    #[arg(long)]
    voxel_size: Option<f32>,
    /// Truncation, voxels (default: the map's, `mapping.truncation_voxels`).
    #[arg(long)]
    truncation: Option<f32>,
    /// Smallest fused weight (pixels) of a voxel that is meshed.
    #[arg(long, default_value_t = 1.0)]
    min_weight: f32,
    /// Vertex colours.
    #[arg(long, value_enum, default_value_t = MeshColors::Label)]
    colors: MeshColors,
    /// Output file (default RUN/mesh.ply).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Runs `pvmap mesh`.
pub fn run(args: &MeshArgs) -> Result<ExitCode> {
    let map_path = args.run.join("map.pvmap");
    let map = SemanticVoxelMap::load(&map_path)?;
    let labels_path = args.run.join("labels.tsv");
    let labels = LabelSet::read_tsv(&labels_path).with_context(|| {
        format!(
            "{}: the run's label set (written by pvmap map beside map.pvmap)",
            labels_path.display()
        )
    })?;
    if labels.len() != map.classes() {
        anyhow::bail!(
            "{} holds {} classes but {} has {}",
            labels_path.display(),
            labels.len(),
            map_path.display(),
            map.classes()
        );
    }
    let own = map.tsdf_config();
    let config = TsdfConfig {
        voxel_size_m: args.voxel_size.unwrap_or(own.voxel_size_m),
        truncation_voxels: args.truncation.unwrap_or(own.truncation_voxels),
        min_weight: args.min_weight,
    };
    let started = std::time::Instant::now();
    let tsdf = map
        .tsdf(&config)
        .with_context(|| format!("meshing {}", map_path.display()))?;
    let integrated = started.elapsed().as_secs_f64();
    let geometry = tsdf.mesh();
    let extracted = started.elapsed().as_secs_f64();
    let mesh = map.label_mesh(geometry);
    let seconds = started.elapsed().as_secs_f64();
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("mesh.ply"));
    let colors = match args.colors {
        MeshColors::Label => PointColors::Label,
        MeshColors::Observed => PointColors::Observed,
    };
    mesh.write_ply(&out, &labels, colors)?;
    let unlabelled = mesh.labels.iter().filter(|&&l| l == UNLABELLED).count();
    let keyframes = map.observation_poses().len();
    println!(
        "{}: {} vertices ({unlabelled} unlabelled), {} triangles at {} m voxels, truncation {} \
         voxels, in {seconds:.2} s: integrating {keyframes} kept keyframes {:.1} ms ({:.2} ms a \
         keyframe; {} voxels, {:.1} MB), marching cubes {:.1} ms, labels {:.1} ms",
        out.display(),
        mesh.mesh.vertex_count(),
        mesh.mesh.triangle_count(),
        config.voxel_size_m,
        config.truncation_voxels,
        1e3 * integrated,
        1e3 * integrated / keyframes.max(1) as f64,
        tsdf.voxel_count(),
        tsdf.memory_bytes() as f64 / 1e6,
        1e3 * (extracted - integrated),
        1e3 * (seconds - extracted),
    );
    Ok(ExitCode::SUCCESS)
}
