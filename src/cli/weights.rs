//! `pvmap weights`: bring weights trained elsewhere into pvmap, and take pvmap's out.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Subcommand};
use pvmap::pvnet::weights::{self, export_safetensors, import_into, ModelCard, NameMap};

/// What to do with weights.
#[derive(Debug, Subcommand)]
pub enum WeightsCommand {
    /// Import a PyTorch state dict (.pt/.pth/.bin) or a SafeTensors file into a pvmap weight
    /// file (.bpk + .toml card) for `--weights`.
    Import(ImportArgs),
    /// Write a pvmap weight file's tensors to SafeTensors under pvmap's module paths (PyTorch's
    /// batch-norm naming): what a PyTorch mirror of the network loads with `load_state_dict`.
    Export(ExportArgs),
}

/// Arguments of `pvmap weights import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The state dict.
    file: PathBuf,
    /// The model card (TOML) describing the architecture the tensors belong to, as
    /// `pvmap train` writes it (preset, backbone, classes, input_size, fusion, trained_on).
    #[arg(long)]
    card: PathBuf,
    /// Name map (TOML, `rename = [["PATTERN", "REPLACEMENT"], ...]`) from the file's tensor
    /// names to pvmap's module paths; default: the names are pvmap's already.
    #[arg(long)]
    names: Option<PathBuf>,
    /// The pvmap weight file to write (its card goes beside it).
    #[arg(long)]
    out: PathBuf,
}

/// Arguments of `pvmap weights export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A pvmap weight file (.bpk with its .toml card).
    weights: PathBuf,
    /// The SafeTensors file to write.
    #[arg(long)]
    out: PathBuf,
}

/// Runs `pvmap weights ...`.
pub fn run(command: &WeightsCommand) -> Result<ExitCode> {
    let device = pvmap::pvnet::Backend::Cpu.device();
    match command {
        WeightsCommand::Import(args) => {
            let card = ModelCard::read(&args.card)?;
            let names = match &args.names {
                Some(path) => NameMap::read(path)?,
                None => NameMap::default(),
            };
            let net = card.config()?.init(&device)?;
            let (net, report) = import_into(net, &args.file, &names)?;
            weights::save(&net, &card, &args.out)?;
            println!(
                "{}: {} tensors loaded into {} {} ({} classes); written to {}",
                args.file.display(),
                report.applied,
                card.preset,
                card.backbone,
                card.classes,
                args.out.display()
            );
            if !report.unused.is_empty() {
                println!(
                    "{} tensors of the file were not used: {}",
                    report.unused.len(),
                    report.unused.join(", ")
                );
            }
        }
        WeightsCommand::Export(args) => {
            let (net, _, _) = weights::load(&args.weights, &device)?;
            export_safetensors(&net, &args.out)?;
            println!("wrote {}", args.out.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
