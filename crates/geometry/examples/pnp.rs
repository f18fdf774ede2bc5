//! The `pnp` example (`cargo run --release -p cfi2p-geometry --example pnp -- …`): solves every problem of a pose-problem set (the format of
//! `shared/fixtures/pnp`), writes the records, and prints a table per (camera, outlier ratio).
//! It is also the PnP benchmark: `--repeat N` keeps the fastest of N solves of each problem
//! (single-threaded, like the OpenCV oracle's minimum of 3).

use std::path::PathBuf;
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

fn main() -> Result<()> {
    let args = Args::parse();
    if args.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let problems = load_problem_set(&args.problems)?;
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
