//! The CI fuzz run: every parser of the workspace over a bounded, deterministic number of
//! mutated inputs (its seeds first, unmutated), failing with every crash, hang,
//! over-allocation and broken property listed with its replay seed.
//!
//! `cargo test --workspace --release --test fuzz_ci -- --nocapture` prints the table. Inputs
//! of findings go to `target/tmp/fuzz-crashes/<target>/<seed>/`.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use cfi2p_fuzz::harness::{FindingKind, Plan, run_target};
use cfi2p_fuzz::targets::{AllocBound, Seed, Target, Verdict};
use cfi2p_fuzz::{CountingAlloc, registry, report};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

/// Mutated cases per target: most targets take well under a millisecond a case, `.pth` (a
/// 600 KB zip) ~12 ms; 17 targets × 500 cases took 11 s on the idle 2-core machine (300 took
/// 13 s beside two training runs), well under a minute. The long campaign
/// (`scripts/fuzz-campaign.sh`) runs 20 000.
const CI_CASES: u64 = 500;
/// A case past this is a hang: ~100× the slowest seed case on a loaded core (see
/// `harness::DEFAULT_CASE_TIME`), so only a loop that does not end, or work out of all
/// proportion to the input, reaches it.
const CASE_TIME: Duration = Duration::from_secs(2);
/// Fixed, so that CI runs the same cases every time (a finding replays with its case seed).
const CI_SEED: u64 = 0x13f0_22c1;

/// The accounting is process-wide: one test at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn scratch(name: &str) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("fuzz-scratch-{name}-{}", std::process::id()))
}

#[test]
fn every_parser_survives_mutated_input() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let shared = cfi2p_testkit::shared_dir();
    let targets = registry(shared.as_deref());
    let plan = Plan {
        cases: Some(CI_CASES),
        seconds: None,
        seed: CI_SEED,
        crash_dir: Some(Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-crashes")),
        case_time: CASE_TIME,
        scratch: scratch("ci"),
    };
    // this run's findings only
    std::fs::remove_dir_all(plan.crash_dir.as_ref().unwrap()).ok();
    let start = Instant::now();
    let mut reports = Vec::new();
    for target in &targets {
        assert!(!target.seeds.is_empty(), "target {} has no seed", target.name);
        reports.push(run_target(target, &plan));
    }
    std::fs::remove_dir_all(&plan.scratch).ok();
    eprintln!("{}", report::table(&reports));
    eprintln!("fuzz CI: {} targets in {:.1} s", reports.len(), start.elapsed().as_secs_f64());
    let findings: Vec<String> =
        reports.iter().flat_map(|r| &r.findings).map(|f| format!("  {f}")).collect();
    assert!(findings.is_empty(), "{} findings:\n{}", findings.len(), findings.join("\n"));
    for r in &reports {
        assert_eq!(
            r.cases,
            CI_CASES + targets.iter().find(|t| t.name == r.target).unwrap().seeds.len() as u64
        );
    }
}

fn fake(name: &'static str, run: fn(&Path) -> Result<(), Verdict>) -> Target {
    let mut seed =
        Seed::one("test", "input.bin", cfi2p_fuzz::mutate::Format::Binary, vec![1, 2, 3, 4]);
    seed.expect_ok = false;
    Target {
        name,
        feeds: "test",
        seeds: vec![seed],
        alloc: AllocBound { per_input_byte: 16, base: 1 << 20 },
        run,
    }
}

#[test]
fn the_harness_sees_a_panic_a_hang_and_an_over_allocation() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let plan = Plan {
        cases: Some(3),
        seconds: None,
        seed: 1,
        crash_dir: Some(scratch("harness-crashes")),
        case_time: Duration::from_millis(300),
        scratch: scratch("harness"),
    };
    let kinds = |target: &Target| -> Vec<FindingKind> {
        run_target(target, &plan).findings.iter().map(|f| f.kind).collect()
    };
    let panics = fake("panics", |dir| {
        let n = std::fs::read(dir.join("input.bin")).unwrap().len();
        let v: Vec<u8> = Vec::new();
        Err(Verdict::Rejected(format!("{}", v[n])))
    });
    assert_eq!(kinds(&panics), vec![FindingKind::Crash; 4]);
    let saved = plan.crash_dir.as_ref().unwrap().join("panics");
    assert!(std::fs::read_dir(&saved).unwrap().count() == 4, "the inputs are written");

    let allocates = fake("allocates", |_| {
        std::hint::black_box(vec![1u8; 64 << 20]);
        Ok(())
    });
    assert_eq!(kinds(&allocates), vec![FindingKind::OverAllocation; 4]);

    let rejects = fake("rejects", |_| Err(Verdict::Rejected("no".into())));
    assert!(kinds(&rejects).is_empty(), "an error is what bad input should get");

    // last: the abandoned worker parks for good
    let hangs = fake("hangs", |_| {
        loop {
            std::thread::park();
        }
    });
    let report = run_target(&hangs, &plan);
    assert_eq!(report.findings.iter().map(|f| f.kind).collect::<Vec<_>>(), vec![FindingKind::Hang]);
    assert!(report.stopped && report.cases == 1, "a hang stops the target");
    std::fs::remove_dir_all(plan.crash_dir.unwrap()).ok();
    std::fs::remove_dir_all(plan.scratch).ok();
}
