//! `cfi2p-eval --config FILE --checkpoint CKPT [--out DIR] [--pnp default|epnp5] [--write-matches]`: the paper's
//! tables on the deterministic test split, `summary.json`, `pairs.csv` and curve PNGs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::bail;
use cfi2p_geometry::pnp::PnpMethod;
use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::eval::{EvalOptions, evaluate};
use clap::Parser;

/// Evaluate a trained CFI2P model (spec §5).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Experiment config (TOML); a run folder's `config.toml` works too.
    #[arg(long)]
    config: PathBuf,
    /// Checkpoint folder, stage folder (`RUN/fine`) or run folder.
    #[arg(long, required_unless_present = "untrained")]
    checkpoint: Option<PathBuf>,
    /// Evaluate the untrained model (initialised with `[train] seed`) instead.
    #[arg(long, conflicts_with = "checkpoint")]
    untrained: bool,
    /// Output folder (default: `eval/` inside the checkpoint's run, or `eval-untrained/`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// PnP solver (overrides `[evaluation] pnp`).
    #[arg(long)]
    pnp: Option<PnpMethod>,
    /// Evaluate at most this many pairs.
    #[arg(long)]
    max_pairs: Option<usize>,
    /// Also write each pair's correspondences, their ground truth and PnP's inliers to
    /// `OUT/matches/<index>.json` (for inspecting failures).
    #[arg(long)]
    write_matches: bool,
    /// Compute backend.
    #[arg(long, default_value = "flex")]
    backend: Backend,
}

fn main() -> ExitCode {
    cfi2p_runtime::main_inference(run)
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let config = ExperimentConfig::from_file(&args.config)?;
    let out = match (&args.out, &args.checkpoint) {
        (Some(dir), _) => dir.clone(),
        (None, Some(ckpt)) => ckpt.join("eval"),
        (None, None) if args.untrained => PathBuf::from("eval-untrained"),
        (None, None) => bail!("give --checkpoint CKPT or --untrained"),
    };
    let options = EvalOptions {
        checkpoint: args.checkpoint.clone(),
        out_dir: out.clone(),
        pnp: args.pnp,
        max_pairs: args.max_pairs,
        backend: args.backend,
        quiet: false,
        write_matches: args.write_matches,
    };
    evaluate(&config, &options)?;
    println!("wrote {}", out.display());
    Ok(())
}
