//! `cfi2p-export --checkpoint CKPT --out FILE.safetensors`: weights under the official PyTorch
//! key names. `cfi2p-export --import kitti.pth --out CKPT [--config FILE]`: the authors'
//! checkpoint into ours, with a report of the key mapping.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::bail;
use cfi2p_model::Backend;
use cfi2p_model::fine::FineI2PConfig;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::checkpoint;
use cfi2p_train::export::{import_state_dict, to_pytorch, write_safetensors};
use clap::Parser;

/// Convert between our checkpoints and the official PyTorch state dict.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Export this checkpoint (folder, stage folder or run folder).
    #[arg(long, conflicts_with = "import")]
    checkpoint: Option<PathBuf>,
    /// Import this state dict (`.pth` or `.safetensors` with PyTorch key names).
    #[arg(long)]
    import: Option<PathBuf>,
    /// Output: a `.safetensors` file (export) or a checkpoint folder (import).
    #[arg(long)]
    out: PathBuf,
    /// Model sizes of an import (the `[model]` table); default: the official preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Key of the state dict inside the `.pth` (e.g. `state_dict`), if nested.
    #[arg(long)]
    top_level_key: Option<String>,
    /// Accept an import with missing or unused keys (they are listed).
    #[arg(long)]
    allow_partial: bool,
}

fn main() -> ExitCode {
    cfi2p_runtime::main_inference(run)
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let device = Backend::Flex.device()?;
    match (&args.checkpoint, &args.import) {
        (Some(ckpt), None) => {
            let dir = checkpoint::resolve(ckpt)?;
            // a coarse checkpoint is named as such by the config check
            let (model, _) =
                checkpoint::load_model(&dir, None::<&FineI2PConfig>, |c: &FineI2PConfig| {
                    c.init(&device)
                })?;
            let tensors = to_pytorch(&model)?;
            write_safetensors(&tensors, &args.out)?;
            let numbers: usize = tensors.iter().map(|t| t.shape.iter().product::<usize>()).sum();
            println!(
                "wrote {} tensors ({numbers} numbers) to {}",
                tensors.len(),
                args.out.display()
            );
        }
        (None, Some(file)) => {
            let config = match &args.config {
                Some(path) => {
                    ExperimentConfig::from_file(path)?.model_config().map_err(anyhow::Error::msg)?
                }
                None => FineI2PConfig::new(),
            };
            let (model, report) =
                import_state_dict(file, &config, &device, args.top_level_key.as_deref(), false)?;
            println!(
                "{}: {} tensors applied, {} ignored on purpose (BN step counters, duplicate registrations)",
                file.display(),
                report.applied.len(),
                report.ignored.len()
            );
            for key in &report.missing {
                println!("  missing (no tensor in the file): {key}");
            }
            for key in &report.unused {
                println!("  unused (no parameter took it): {key}");
            }
            if !report.is_complete() && !args.allow_partial {
                bail!(
                    "{}: {} missing and {} unused keys (use --allow-partial to accept)",
                    file.display(),
                    report.missing.len(),
                    report.unused.len()
                );
            }
            cfi2p_model::checkpoint::save_checkpoint(&model, &config, &args.out)?;
            let json = serde_json::json!({
                "source": file,
                "applied": report.applied,
                "missing": report.missing,
                "unused": report.unused,
                "ignored": report.ignored,
            });
            std::fs::write(args.out.join("import-report.json"), serde_json::to_vec_pretty(&json)?)?;
            println!("wrote checkpoint {}", args.out.display());
        }
        _ => bail!("give either --checkpoint CKPT (export) or --import FILE (import)"),
    }
    Ok(())
}
