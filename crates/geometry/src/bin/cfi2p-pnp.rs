//! `cfi2p-pnp --problems DIR --out FILE [--method default|epnp5] [--repeat N] [--baseline FILE]`
//! (`cargo run --release -p cfi2p-geometry --bin cfi2p-pnp -- …`): solves every problem of a
//! pose-problem set (the format of `shared/fixtures/pnp`), writes the records, and prints a
//! table per (camera, outlier ratio). It is also the PnP benchmark: `--repeat N` keeps the
//! fastest of N solves of each problem (single-threaded, like the OpenCV oracle's minimum of 3).
//!
//! An error is one line on stderr and exit code 1, as in the other cfi2p binaries (their
//! runner lives in `cfi2p-runtime`, which would bring mimalloc and rayon into this crate, so
//! a small copy of it is at the end of this file).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use cfi2p_geometry::pnp::problems::{
    GroupSummary, ResultFile, ResultRecord, load_problem_set, load_results, pose_errors, summarise,
};
use cfi2p_geometry::pnp::{PnpMethod, RansacParams, solve_pnp_ransac};
use clap::Parser;

#[derive(Debug, Parser)]
#[command(about = "Solve a PnP problem set and print success / accuracy / time per group")]
struct Args {
    /// Folder with problems.json and problems.bin.
    #[arg(long)]
    problems: PathBuf,
    /// Where to write {"records": [...]}.
    #[arg(long)]
    out: PathBuf,
    /// `default` (P3P LO-RANSAC + LM) or `epnp5` (OpenCV solvePnPRansac EPNP parity).
    #[arg(long, default_value = "default")]
    method: PnpMethod,
    /// Seed of the RANSAC sampler.
    #[arg(long, default_value_t = RansacParams::default().seed)]
    seed: u64,
    /// Solve each problem N times and keep the fastest time.
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Another results file (e.g. results_opencv-4.12.0.json) to print side by side.
    #[arg(long)]
    baseline: Option<PathBuf>,
    /// The method of the baseline file to compare with.
    #[arg(long, default_value = "cv_ransac_epnp")]
    baseline_method: String,
}

/// The fewest correspondences a pose can be solved from.
const MIN_CORRESPONDENCES: usize = 4;

fn main() -> ExitCode {
    one_line_panics();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {}", one_line(&error));
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<()> {
    let args = Args::parse();
    if args.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    if !args.problems.is_dir() {
        let what = if args.problems.exists() { "not a folder" } else { "no such folder" };
        bail!("--problems {}: {what}", args.problems.display());
    }
    // before the solves, whose failures print a line each
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        bail!("--out {}: {} is not a folder", args.out.display(), dir.display());
    }
    let problems = load_problem_set(&args.problems)?;
    if problems.is_empty() {
        bail!("{}: no problems", args.problems.join("problems.json").display());
    }
    // the format allows any `n`; a set meant as a benchmark with unsolvable problems is a
    // mistake in the set, not a failed solve to count
    if let Some(p) = problems.iter().find(|p| p.world.len() < MIN_CORRESPONDENCES) {
        bail!(
            "{}: problem {}: {} correspondences, a pose needs at least {MIN_CORRESPONDENCES}",
            args.problems.join("problems.json").display(),
            p.id,
            p.world.len()
        );
    }
    let params = RansacParams { method: args.method, seed: args.seed, ..RansacParams::default() };
    let mut records = Vec::with_capacity(problems.len());
    for problem in &problems {
        let mut best_ms = f64::INFINITY;
        let mut outcome = None;
        for _ in 0..args.repeat {
            let start = Instant::now();
            let result = solve_pnp_ransac(
                &problem.world,
                &problem.pixels,
                &problem.camera.intrinsics,
                &params,
            );
            best_ms = best_ms.min(start.elapsed().as_secs_f64() * 1e3);
            outcome = Some(result);
        }
        let record = match outcome.expect("repeat ≥ 1") {
            Ok(solution) => {
                let (rre_deg, rte_m) = pose_errors(&solution.pose, &problem.pose_gt);
                ResultRecord {
                    id: problem.id,
                    method: args.method.name().to_string(),
                    ok: true,
                    time_ms: best_ms,
                    rre_deg: Some(rre_deg),
                    rte_m: Some(rte_m),
                    n_inliers: Some(solution.inliers.len()),
                }
            }
            Err(error) => {
                eprintln!("problem {}: {error}", problem.id);
                ResultRecord {
                    id: problem.id,
                    method: args.method.name().to_string(),
                    ok: false,
                    time_ms: best_ms,
                    rre_deg: None,
                    rte_m: None,
                    n_inliers: None,
                }
            }
        };
        records.push(record);
    }
    let file = ResultFile { records };
    let json = serde_json::to_string_pretty(&file)?;
    std::fs::write(&args.out, json).with_context(|| format!("writing {}", args.out.display()))?;

    let ours = summarise(&problems, &file.records.iter().collect::<Vec<_>>())
        .map_err(anyhow::Error::msg)?;
    let baseline = match &args.baseline {
        Some(path) => {
            let baseline = load_results(path)?;
            let selected: Vec<_> =
                baseline.records.iter().filter(|r| r.method == args.baseline_method).collect();
            if selected.is_empty() {
                bail!("{}: no records of method `{}`", path.display(), args.baseline_method);
            }
            Some(
                summarise(&problems, &selected)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
            )
        }
        None => None,
    };
    print_table(
        args.method.name(),
        &ours,
        baseline.as_deref().map(|b| (args.baseline_method.as_str(), b)),
    );
    println!("wrote {} records to {}", file.records.len(), args.out.display());
    Ok(())
}

fn cell(group: &GroupSummary) -> String {
    let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    format!(
        "{:>4.0}% {:>7} {:>7} {:>8.2}",
        100.0 * group.success_rate(),
        fmt(group.median_rre_deg),
        fmt(group.median_rte_m),
        group.mean_time_ms
    )
}

fn print_table(name: &str, ours: &[GroupSummary], baseline: Option<(&str, &[GroupSummary])>) {
    let header = "succ  rre°    rte m   mean ms";
    print!("{:<12} {:>5} | {name:<29}", "camera", "out");
    if let Some((baseline_name, _)) = baseline {
        print!(" | {baseline_name:<29} | speed-up");
    }
    println!();
    print!("{:<12} {:>5} | {header:<29}", "", "");
    if baseline.is_some() {
        print!(" | {header:<29} |");
    }
    println!();
    for (i, group) in ours.iter().enumerate() {
        print!("{:<12} {:>4.0}% | {}", group.camera, 100.0 * group.outlier_ratio, cell(group));
        if let Some((_, base)) = baseline {
            let b = &base[i];
            print!(" | {} | {:>6.1}x", cell(b), b.mean_time_ms / group.mean_time_ms.max(1e-9));
        }
        println!();
    }
}

/// The error and its causes on one line, `a: b: c`, a cause not repeated when its parent's
/// text already holds it (`cfi2p_runtime::cli::one_line`).
fn one_line(error: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in error.chain() {
        let text = cause.to_string().lines().map(str::trim).collect::<Vec<_>>().join("; ");
        if text.is_empty() || line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

/// A panic as one line, `error: internal error: <message> (at <file>:<line>)`;
/// `RUST_BACKTRACE=full` keeps Rust's own hook.
fn one_line_panics() {
    if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v == "full") {
        return;
    }
    std::panic::set_hook(Box::new(|info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic".into());
        let at = info.location().map(|l| format!(" (at {}:{})", l.file(), l.line()));
        eprintln!(
            "error: internal error: {}{}",
            message.replace('\n', "; "),
            at.unwrap_or_default()
        );
    }));
}
