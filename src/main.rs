//! The `pvmap` command-line tool.

mod cli;

use clap::{Parser, Subcommand};

/// Dense RGB-D semantic mapping.
#[derive(Debug, Parser)]
#[command(name = "pvmap", version, about, long_about = None)]
struct Args {
    /// More log output (-v info, -vv debug).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Map a sequence (default: the built-in synthetic living room): trajectory, semantic map,
    /// pictures and a report.
    Map(cli::map::MapArgs),
    /// Segment images or a sequence's frames with a segmenter (default: the shipped ADE20K
    /// model): label images, colour pictures, overlays, and scores against ground truth.
    Segment(cli::segment::SegmentArgs),
    /// Score a finished run against ground truth.
    Eval(cli::map::EvalArgs),
    /// Mesh a finished run's map again (`mesh.ply`), e.g. at another voxel size.
    Mesh(cli::mesh::MeshArgs),
    /// Project a finished run's fused labels into its keyframes as training targets, and
    /// compare them with the teacher's own labels.
    Targets(cli::targets::TargetsArgs),
    /// Train the Pixel-Voxel network on the shipped real trunk from finished runs' fused maps
    /// (their labels projected into the keyframes as targets) and write its weights.
    Adapt(cli::adapt::AdaptArgs),
    /// Describe an RGB-D sequence: frames, timing, resolution, intrinsics, depth, ground truth.
    Info(cli::info::InfoArgs),
    /// Render a synthetic RGB-D sequence with exact poses, labels and a labelled 3D reference.
    Synth(cli::synth::SynthArgs),
    /// Write a sequence as pvmap loads it (registered, undistorted) as a TUM-format folder.
    Export(cli::export::ExportArgs),
    /// Train the Pixel-Voxel network on synthetic worlds (PixelNet, VoxelNet, then the fusion
    /// stacks) and write its weights.
    Train(cli::train::TrainArgs),
    /// Import weights trained elsewhere (PyTorch, SafeTensors), or export pvmap's.
    #[command(subcommand)]
    Weights(cli::weights::WeightsCommand),
    /// Measure pvmap's own speed on a sequence.
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
}

/// A closed pipe (`pvmap info SEQ | head`) ends the process quietly, as it does other
/// command-line tools, instead of Rust's default (SIGPIPE ignored, so the next `println!`
/// panics on the write error). Outputs are files written before anything is printed about
/// them, so a reader that goes away loses nothing already written.
#[cfg(unix)]
fn restore_default_sigpipe() {
    // SAFETY: called first thing in `main`, before any other thread exists; `SIG_DFL` is a
    // valid disposition for SIGPIPE and no handler of ours is replaced.
    #[allow(unsafe_code)]
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> std::process::ExitCode {
    #[cfg(unix)]
    restore_default_sigpipe();
    let args = Args::parse();
    let filter = match args.verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter)),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match args.command {
        Command::Map(a) => cli::map::run(&a),
        Command::Eval(a) => cli::map::run_eval(&a),
        Command::Mesh(a) => cli::mesh::run(&a),
        Command::Targets(a) => cli::targets::run(&a),
        Command::Adapt(a) => cli::adapt::run(&a),
        Command::Segment(a) => cli::segment::run(&a),
        Command::Info(a) => cli::info::run(&a),
        Command::Synth(a) => cli::synth::run(&a),
        Command::Export(a) => cli::export::run(&a),
        Command::Train(a) => cli::train::run(&a),
        Command::Bench(b) => cli::bench::run(&b),
        Command::Weights(w) => cli::weights::run(&w),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            // The chain of causes, each once: a typed error may name its source in its own
            // message as well.
            let mut message = String::new();
            for cause in e.chain() {
                let text = cause.to_string();
                if !message.contains(&text) {
                    if !message.is_empty() {
                        message.push_str(": ");
                    }
                    message.push_str(&text);
                }
            }
            eprintln!("error: {message}");
            std::process::ExitCode::FAILURE
        }
    }
}
