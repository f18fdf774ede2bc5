//! One backend's training part of `scripts/device-check.sh`: `--steps` coarse steps of a config
//! through the trainer itself (its loader, batcher, optimiser and checks), as one JSON object:
//! the device, samples/s, the loss trend, the device → host reads per step and the device
//! memory the backend reports.
//!
//! ```sh
//! cargo run --release -p cfi2p-train --features wgpu --example device_check -- \
//!     --backend wgpu --config configs/kitti-seq04.toml --steps 100 --out wgpu-train.json
//! ```
//!
//! A backend that is compiled in but has no working device writes `"available": false` and
//! the runtime's reason, and exits 0: the script records it and goes on.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::report::read_jsonl;
use cfi2p_train::trainer::{TrainOptions, create_run, train_coarse};
use serde_json::{Value, json};

/// Steps at the start left out of the throughput median: allocator, shader compilation and
/// autotuning happen there. A short run (`--quick`: 4 steps) leaves out its first half instead,
/// so that it still reports a median.
const WARM_UP_STEPS: usize = 5;

struct Args {
    backend: Backend,
    config: PathBuf,
    steps: usize,
    out: PathBuf,
}

fn parse_args() -> Result<Args> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |name: &str| -> Result<Option<String>> {
        match args.iter().position(|a| a == name) {
            None => Ok(None),
            Some(i) => {
                args.get(i + 1).cloned().map(Some).with_context(|| format!("{name} needs a value"))
            }
        }
    };
    for a in args.iter().filter(|a| a.starts_with("--")) {
        if !["--backend", "--config", "--steps", "--out"].contains(&a.as_str()) {
            bail!("unknown option {a} (expected --backend, --config, --steps, --out)");
        }
    }
    Ok(Args {
        backend: value("--backend")?.context("--backend is required")?.parse()?,
        config: value("--config")?.map_or("configs/kitti-seq04.toml".into(), PathBuf::from),
        steps: value("--steps")?.map_or(Ok(100), |s| s.parse()).context("--steps")?,
        out: value("--out")?.context("--out is required")?.into(),
    })
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    (!v.is_empty()).then(|| v[v.len() / 2])
}

fn mean(v: &[f32]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64)
}

fn memory(device: &burn::prelude::Device) -> Value {
    match device.memory_pool_usage() {
        Some(m) => json!({
            "bytes_in_use": m.bytes_in_use,
            "bytes_reserved": m.bytes_reserved,
            "allocations": m.number_allocs,
        }),
        None => Value::Null,
    }
}

/// The adapter or card as the runtime names it (`llvmpipe (LLVM 15.0.6, 256 bits)`,
/// `NVIDIA H100 PCIe`) and what its kernels are compiled for: the device's `Debug` form says
/// only `DefaultDevice`.
#[cfg(any(feature = "wgpu", feature = "cuda"))]
fn adapter(device: &burn::prelude::Device) -> Value {
    match device.identity() {
        Some(id) => json!({ "name": id.name, "compiled_for": id.fingerprint }),
        None => Value::Null,
    }
}

#[cfg(not(any(feature = "wgpu", feature = "cuda")))]
fn adapter(_device: &burn::prelude::Device) -> Value {
    Value::Null
}

fn check(args: &Args) -> Result<Value> {
    let device = match args.backend.device() {
        Ok(d) => d,
        Err(e) => {
            return Ok(
                json!({ "backend": args.backend.name(), "available": false, "error": e.to_string() }),
            );
        }
    };
    let mut config = ExperimentConfig::from_file(&args.config)?;
    let out = std::env::temp_dir().join(format!("cfi2p-device-check-{}", std::process::id()));
    config.output.dir = out.clone();
    // `--steps` steps whatever the config's epochs (an epoch is at least one step)
    config.train.coarse.epochs = config.train.coarse.epochs.max(args.steps);
    config.train.coarse.max_steps = Some(args.steps);
    let run = create_run(&config, &args.config)?;
    let options = TrainOptions { stop_after_step: None, quiet: true, nan_at_steps: Vec::new() };
    let start = Instant::now();
    let outcome = train_coarse(&run, args.backend, &options)?;
    let wall_s = start.elapsed().as_secs_f64();
    let memory_after = memory(&device);
    let lines = read_jsonl(&run.join("metrics.jsonl"))?;
    let train: Vec<_> = lines.iter().filter(|l| l.kind == "train").collect();
    let warm_up = WARM_UP_STEPS.min(train.len() / 2);
    let speeds = train.iter().skip(warm_up).filter_map(|l| l.samples_per_s).collect();
    let mut reads: Vec<u64> = train.iter().filter_map(|l| l.host_reads).collect();
    reads.dedup();
    let losses: Vec<f32> = outcome.train_losses.iter().map(|(_, l)| *l).collect();
    let ten = losses.len().min(10);
    let result = json!({
        "backend": args.backend.name(),
        "available": true,
        "device": format!("{device:?}"),
        "adapter": adapter(&device),
        "config": args.config.display().to_string(),
        "steps": outcome.train_losses.len(),
        "batch_size": config.train.coarse.batch_size,
        "skipped_steps": outcome.skipped_steps.len(),
        "wall_s": wall_s,
        "samples_per_s_median": median(speeds),
        "warm_up_steps_excluded": warm_up,
        "loss_first_10_mean": mean(&losses[..ten]),
        "loss_last_10_mean": mean(&losses[losses.len() - ten..]),
        "losses": losses,
        "val_losses": outcome.val_losses,
        "host_reads_per_step": reads,
        "device_memory_after": memory_after,
    });
    std::fs::remove_dir_all(&out).ok();
    Ok(result)
}

fn main() -> Result<()> {
    cfi2p_runtime::start()?;
    let args = parse_args()?;
    let result = check(&args)?;
    let text = serde_json::to_string_pretty(&result)?;
    std::fs::write(&args.out, format!("{text}\n"))
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!("{text}");
    Ok(())
}
