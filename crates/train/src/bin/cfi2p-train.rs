//! `cfi2p-train --config FILE [--stage coarse|fine|all] [--resume RUN_DIR] [--backend …]`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::eval::{EvalOptions, evaluate};
use cfi2p_train::trainer::{self, TrainOptions};
use clap::{Parser, ValueEnum};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum StageArg {
    Coarse,
    Fine,
    All,
}

/// Train CFI2P: the coarse stage, then the fine stage on the frozen coarse network.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Experiment config (TOML); not needed with --resume (the run's own config is used).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Which stage(s) to run; `all` runs coarse, fine, then the evaluation (into `RUN/eval`).
    #[arg(long, value_enum, default_value = "all")]
    stage: StageArg,
    /// Continue the run in this folder from its last checkpoints.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Compute backend (flex / ndarray / wgpu / cuda, as compiled in).
    #[arg(long, default_value = "flex")]
    backend: Backend,
}

fn main() -> ExitCode {
    cfi2p_runtime::main(run)
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let run = match (&args.resume, &args.config) {
        (Some(dir), _) => {
            trainer::open_run(dir).with_context(|| format!("cannot resume {}", dir.display()))?;
            dir.clone()
        }
        (None, Some(file)) => {
            let config = ExperimentConfig::from_file(file)?;
            let dir = trainer::create_run(&config, file)?;
            println!("run folder: {}", dir.display());
            dir
        }
        (None, None) => bail!("give --config FILE (a new run) or --resume RUN_DIR"),
    };
    let options = TrainOptions::default();
    if matches!(args.stage, StageArg::Coarse | StageArg::All) {
        let out = trainer::train_coarse(&run, args.backend, &options)?;
        println!("coarse: {} steps, best validation {:?}", out.steps_done, out.best);
    }
    if matches!(args.stage, StageArg::Fine | StageArg::All) {
        let out = trainer::train_fine(&run, args.backend, &options)?;
        println!("fine: {} steps, best validation {:?}", out.steps_done, out.best);
    }
    if args.stage == StageArg::All {
        let config = trainer::open_run(&run)?;
        let options = EvalOptions {
            checkpoint: Some(run.clone()),
            out_dir: run.join("eval"),
            pnp: None,
            max_pairs: None,
            backend: args.backend,
            quiet: false,
            write_matches: false,
        };
        evaluate(&config, &options)?;
        println!("evaluation: {}", run.join("eval").display());
    }
    println!("run folder: {}", run.display());
    Ok(())
}
