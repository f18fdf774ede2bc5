//! The long fuzz campaign: every target (or the `--target`s named) for `--cases` mutated
//! cases or `--seconds`, then the table of cases, errors, crashes, hangs, over-allocations,
//! peak allocation and slowest case. `--replay SEED` / `--replay-dir DIR` run one case again.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use cfi2p_fuzz::harness::{self, DEFAULT_CASE_TIME, Outcome, Plan};
use cfi2p_fuzz::{Target, registry, report, seeds};
use clap::Parser;

#[global_allocator]
static ALLOC: cfi2p_fuzz::CountingAlloc = cfi2p_fuzz::CountingAlloc;

/// A campaign seed, in decimal or `0x` hex.
fn parse_seed(text: &str) -> Result<u64, String> {
    let parsed = match text.strip_prefix("0x") {
        Some(hex) => u64::from_str_radix(hex, 16),
        None => text.parse(),
    };
    parsed.map_err(|e| format!("seed {text:?}: {e}"))
}

#[derive(Debug, Parser)]
#[command(about = "Fuzz every file parser of cfi2p with seeded, structure-aware mutations")]
struct Args {
    /// Mutated cases per target (after its seeds); default 1000 when --seconds is not given.
    #[arg(long)]
    cases: Option<u64>,
    /// Wall-clock seconds per target (with --cases: whichever ends first).
    #[arg(long)]
    seconds: Option<f64>,
    /// The campaign seed (decimal or 0x hex); each case's seed derives from it.
    #[arg(long, value_parser = parse_seed, default_value = "0x13f022")]
    seed: u64,
    /// A target to run (repeatable; default all). `--list` names them.
    #[arg(long = "target")]
    targets: Vec<String>,
    /// Where crashing, hanging and over-allocating inputs are written.
    #[arg(long, default_value = "fuzz-crashes")]
    crash_dir: PathBuf,
    /// The time bound of one case, milliseconds.
    #[arg(long, default_value_t = DEFAULT_CASE_TIME.as_millis() as u64)]
    case_time_ms: u64,
    /// Runs the one case of this case seed (with one --target) and prints its outcome.
    #[arg(long, value_parser = parse_seed)]
    replay: Option<u64>,
    /// Runs the saved case in this folder (with one --target) and prints its outcome.
    #[arg(long)]
    replay_dir: Option<PathBuf>,
    /// Writes the replayed case's files into this folder as well.
    #[arg(long)]
    write_case: Option<PathBuf>,
    /// Lists the targets and their seeds, and exits.
    #[arg(long)]
    list: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let shared = seeds::shared_dir();
    let all = registry(shared.as_deref());
    let chosen: Vec<&Target> = if args.targets.is_empty() {
        all.iter().collect()
    } else {
        args.targets
            .iter()
            .map(|name| {
                all.iter().find(|t| t.name == name).with_context(|| {
                    let names: Vec<&str> = all.iter().map(|t| t.name).collect();
                    format!("unknown target {name:?} (targets: {})", names.join(", "))
                })
            })
            .collect::<anyhow::Result<_>>()?
    };
    if args.list {
        for t in &chosen {
            println!("{}: {} [{} seeds]", t.name, t.feeds, t.seeds.len());
            for s in &t.seeds {
                println!("    {} ({})", s.origin, report::bytes(s.len()));
            }
        }
        return Ok(());
    }
    let case_time = Duration::from_millis(args.case_time_ms);
    let scratch = std::env::temp_dir().join(format!("cfi2p-fuzz-{}", std::process::id()));
    if args.replay.is_some() || args.replay_dir.is_some() {
        let [target] = chosen.as_slice() else {
            bail!("--replay and --replay-dir need exactly one --target")
        };
        let (seed, files) = match (&args.replay_dir, args.replay) {
            (Some(dir), _) => (
                0,
                harness::read_case(dir).with_context(|| format!("reading {}", dir.display()))?,
            ),
            (None, Some(seed)) => (seed, target.generate(seed)),
            (None, None) => unreachable!("checked above"),
        };
        if let Some(dir) = &args.write_case {
            harness::write_case(dir, &files)
                .with_context(|| format!("writing {}", dir.display()))?;
        }
        let result = harness::run_case(target, seed, &files, &scratch.join(target.name), case_time);
        std::fs::remove_dir_all(&scratch).ok();
        println!(
            "{}: {:?} in {:.1} ms, peak {} live, largest request {}, bound {} ({} of input)",
            target.name,
            result.outcome,
            result.elapsed.as_secs_f64() * 1e3,
            report::bytes(result.alloc.peak_bytes),
            report::bytes(result.alloc.largest_request),
            report::bytes(result.bound),
            report::bytes(result.input_bytes),
        );
        let failed =
            !matches!(result.outcome, Outcome::Ok | Outcome::Error(_)) || result.over_allocated();
        if failed {
            bail!("the case fails");
        }
        return Ok(());
    }
    let cases = match (args.cases, args.seconds) {
        (None, None) => Some(1000),
        (cases, _) => cases,
    };
    let plan = Plan {
        cases,
        seconds: args.seconds,
        seed: args.seed,
        crash_dir: Some(args.crash_dir.clone()),
        case_time,
        scratch: scratch.clone(),
    };
    match &shared {
        Some(dir) => eprintln!("seeds: {} and built-in", dir.display()),
        None => eprintln!("seeds: built-in only (no shared folder; set CFI2P_SHARED)"),
    }
    let mut reports = Vec::new();
    for target in chosen {
        let r = harness::run_target(target, &plan);
        eprintln!(
            "{}: {} cases in {:.1} s, {} crashes, {} hangs, {} over-allocations",
            r.target,
            r.cases,
            r.elapsed.as_secs_f64(),
            r.crashes,
            r.hangs,
            r.over_allocations
        );
        reports.push(r);
    }
    std::fs::remove_dir_all(&scratch).ok();
    println!("{}", report::table(&reports));
    let findings: Vec<_> = reports.iter().flat_map(|r| &r.findings).collect();
    for f in &findings {
        println!("- {f}");
    }
    if !findings.is_empty() {
        bail!("{} findings (inputs under {})", findings.len(), args.crash_dir.display());
    }
    Ok(())
}
