//! Running cases: each on a fresh thread with panics caught (a quiet panic hook keeps the
//! message), a wall-clock bound (the worker is abandoned past it: a thread cannot be killed,
//! so the target stops there), and the counting allocator's peak and largest request held
//! against the target's bound. Findings are written to `<crash dir>/<target>/<seed>/`.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, Once, mpsc};
use std::time::{Duration, Instant};

use crate::alloc;
use crate::targets::{CaseFile, Target, Verdict};

/// The stack of a case thread: the main thread's 8 MiB, so that a parser's recursion limit is
/// judged as in the binaries (a stack overflow aborts the process; the thread's name, which
/// the abort message prints, names the case).
const CASE_STACK_BYTES: usize = 8 << 20;
/// The default bound of one case: the slowest seed case takes ~20 ms on one loaded core, so
/// 2 s is 100× that, far above any honest parse of these inputs and well below what a loop
/// that never ends (or a quadratic walk over a huge claimed count) takes.
pub const DEFAULT_CASE_TIME: Duration = Duration::from_secs(2);
/// Findings of one kind a target writes to the crash folder at most (the counts go on).
const SAVED_PER_KIND: usize = 16;

/// How to run one target.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Mutated cases to run (after the seeds themselves); `None` with `seconds` set: until
    /// the time is up.
    pub cases: Option<u64>,
    /// Wall-clock budget of the target, seconds.
    pub seconds: Option<f64>,
    /// The campaign seed; with the target name and the case index it gives each case seed.
    pub seed: u64,
    /// Where findings are written (`None`: not written).
    pub crash_dir: Option<PathBuf>,
    /// The bound of one case; a case past it is a hang.
    pub case_time: Duration,
    /// Folder for the case files (one target at a time uses it).
    pub scratch: PathBuf,
}

/// The kind of a finding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FindingKind {
    /// A panic.
    Crash,
    /// A case that ran past the time bound.
    Hang,
    /// A case that allocated more than its bound (or asked for more than the hard caps).
    OverAllocation,
    /// A property that must hold did not ([`Verdict::Broken`]).
    Broken,
    /// An unmutated seed the parser must accept was rejected (the target itself is wrong).
    SeedRejected,
}

/// One failure, with what replays it.
#[derive(Debug, Clone)]
pub struct Finding {
    pub kind: FindingKind,
    pub target: &'static str,
    /// The case seed (`--replay`); for an unmutated seed, its index in the target's seeds.
    pub seed: u64,
    /// Whether `seed` is a seed index rather than a case seed.
    pub unmutated: bool,
    pub message: String,
    /// The folder holding the case's files, when written.
    pub saved: Option<PathBuf>,
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let what = if self.unmutated { "seed #" } else { "case seed " };
        write!(
            f,
            "{:?} in {} ({what}{:#018x}): {}",
            self.kind, self.target, self.seed, self.message
        )?;
        if let Some(dir) = &self.saved {
            write!(f, " [input: {}]", dir.display())?;
        }
        Ok(())
    }
}

/// What a target's cases came to.
#[derive(Debug, Clone)]
pub struct TargetReport {
    pub target: &'static str,
    pub cases: u64,
    pub ok: u64,
    pub errors: u64,
    pub crashes: u64,
    pub hangs: u64,
    pub over_allocations: u64,
    pub broken: u64,
    /// The largest peak of live bytes of a case, and that case's input size.
    pub peak_bytes: usize,
    pub peak_input_bytes: usize,
    /// The slowest case and its seed.
    pub slowest: Duration,
    pub slowest_seed: u64,
    pub elapsed: Duration,
    /// Whether a hang stopped the target early.
    pub stopped: bool,
    pub findings: Vec<Finding>,
}

impl TargetReport {
    fn new(target: &'static str) -> Self {
        Self {
            target,
            cases: 0,
            ok: 0,
            errors: 0,
            crashes: 0,
            hangs: 0,
            over_allocations: 0,
            broken: 0,
            peak_bytes: 0,
            peak_input_bytes: 0,
            slowest: Duration::ZERO,
            slowest_seed: 0,
            elapsed: Duration::ZERO,
            stopped: false,
            findings: Vec::new(),
        }
    }
}

/// How one case ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    Error(String),
    Broken(String),
    Crash(String),
    Hang,
}

/// One case's outcome, time and allocation.
#[derive(Debug, Clone)]
pub struct CaseResult {
    pub outcome: Outcome,
    pub elapsed: Duration,
    pub alloc: alloc::CaseStats,
    pub input_bytes: usize,
    /// The allocation bound of this input.
    pub bound: usize,
}

impl CaseResult {
    /// Whether the case broke its allocation bound.
    pub fn over_allocated(&self) -> bool {
        self.alloc.refused
            || self.alloc.peak_bytes > self.bound
            || self.alloc.largest_request > self.bound
    }
}

static PANIC_MESSAGE: Mutex<Option<String>> = Mutex::new(None);
static QUIET_HOOK: Once = Once::new();

/// Case threads are named so; the hook is quiet for them only.
const THREAD_PREFIX: &str = "fuzz-case";

/// Installs a panic hook that keeps the message of a case thread's panic (with its location)
/// instead of printing it; other threads get the previous hook.
fn install_quiet_hook() {
    QUIET_HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if std::thread::current().name().is_some_and(|n| n.starts_with(THREAD_PREFIX)) {
                *PANIC_MESSAGE.lock().unwrap_or_else(|e| e.into_inner()) = Some(info.to_string());
            } else {
                previous(info);
            }
        }));
    });
}

/// The seed of case `index` of `target` in a campaign of `seed` (SplitMix64 of the three).
pub fn case_seed(seed: u64, target: &str, index: u64) -> u64 {
    let name = target
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    let mut z = seed ^ name ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Writes the case files into `dir` (emptied first).
pub fn write_case(dir: &Path, files: &[CaseFile]) -> std::io::Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir)?;
    }
    std::fs::create_dir_all(dir)?;
    for file in files {
        let path = dir.join(&file.name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(path, &file.bytes)?;
    }
    Ok(())
}

/// Reads a saved case folder back (every file but `finding.txt`), for `--replay-dir`.
pub fn read_case(dir: &Path) -> std::io::Result<Vec<CaseFile>> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<CaseFile>) -> std::io::Result<()> {
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            if path.is_dir() {
                walk(root, &path, out)?;
            } else if path.file_name().is_some_and(|n| n != "finding.txt") {
                let name =
                    path.strip_prefix(root).expect("under root").to_string_lossy().into_owned();
                out.push(CaseFile { name, bytes: std::fs::read(&path)? });
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out)?;
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Runs one case of `target` held in `files` (written to `scratch` first).
///
/// # Panics
/// When the counting allocator is not the global allocator, or the scratch folder cannot be
/// written: the result would say nothing.
pub fn run_case(
    target: &Target,
    seed: u64,
    files: &[CaseFile],
    scratch: &Path,
    case_time: Duration,
) -> CaseResult {
    assert!(alloc::is_installed(), "declare cfi2p_fuzz::CountingAlloc as the #[global_allocator]");
    install_quiet_hook();
    write_case(scratch, files)
        .unwrap_or_else(|e| panic!("cannot write the case to {}: {e}", scratch.display()));
    let input_bytes: usize = files.iter().map(|f| f.bytes.len()).sum();
    let bound = target.alloc.for_input(input_bytes);
    let (tx, rx) = mpsc::channel();
    let run = target.run;
    let dir = scratch.to_path_buf();
    *PANIC_MESSAGE.lock().unwrap_or_else(|e| e.into_inner()) = None;
    alloc::begin_case(target.name, seed);
    let worker = std::thread::Builder::new()
        .name(format!("{THREAD_PREFIX} {} {seed:#018x}", target.name))
        .stack_size(CASE_STACK_BYTES)
        .spawn(move || {
            let start = Instant::now();
            let result = std::panic::catch_unwind(|| run(&dir));
            let _ = tx.send((result, start.elapsed()));
        })
        .expect("spawn a case thread");
    let (outcome, elapsed) = match rx.recv_timeout(case_time) {
        Ok((result, elapsed)) => {
            let _ = worker.join();
            let outcome = match result {
                Ok(Ok(())) => Outcome::Ok,
                Ok(Err(Verdict::Rejected(message))) => Outcome::Error(message),
                Ok(Err(Verdict::Broken(message))) => Outcome::Broken(message),
                Err(payload) => Outcome::Crash(
                    PANIC_MESSAGE
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .take()
                        .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                        .or_else(|| payload.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "a panic without a message".into()),
                ),
            };
            (outcome, elapsed)
        }
        // the worker is left to run (detached): nothing can stop a thread from outside
        Err(_) => (Outcome::Hang, case_time),
    };
    let alloc = alloc::end_case();
    CaseResult { outcome, elapsed, alloc, input_bytes, bound }
}

/// Writes a finding's files and a `finding.txt` describing it; returns the folder.
fn save(
    crash_dir: &Path,
    target: &str,
    seed: u64,
    files: &[CaseFile],
    text: &str,
) -> Option<PathBuf> {
    let dir = crash_dir.join(target).join(format!("{seed:016x}"));
    write_case(&dir, files).ok()?;
    std::fs::write(dir.join("finding.txt"), text).ok()?;
    Some(dir)
}

fn human(bytes: usize) -> String {
    crate::report::bytes(bytes)
}

/// Runs the seeds of `target` unmutated, then mutated cases as `plan` says.
pub fn run_target(target: &Target, plan: &Plan) -> TargetReport {
    let mut report = TargetReport::new(target.name);
    let start = Instant::now();
    let scratch = plan.scratch.join(target.name);
    let mut saved = std::collections::HashMap::<&'static str, usize>::new();
    let total =
        target.seeds.len() as u64 + plan.cases.unwrap_or(u64::MAX - target.seeds.len() as u64);
    for index in 0..total {
        if let Some(seconds) = plan.seconds
            && index >= target.seeds.len() as u64
            && start.elapsed().as_secs_f64() >= seconds
        {
            break;
        }
        let unmutated = index < target.seeds.len() as u64;
        let (seed, files) = if unmutated {
            (index, target.seed_case(index as usize))
        } else {
            let seed = case_seed(plan.seed, target.name, index);
            (seed, target.generate(seed))
        };
        let result = run_case(target, seed, &files, &scratch, plan.case_time);
        report.cases += 1;
        if result.elapsed > report.slowest {
            report.slowest = result.elapsed;
            report.slowest_seed = seed;
        }
        if result.alloc.peak_bytes > report.peak_bytes {
            report.peak_bytes = result.alloc.peak_bytes;
            report.peak_input_bytes = result.input_bytes;
        }
        let mut found = Vec::new();
        match &result.outcome {
            Outcome::Ok => report.ok += 1,
            Outcome::Error(message) => {
                report.errors += 1;
                if unmutated && target.seeds[index as usize].expect_ok {
                    found.push((FindingKind::SeedRejected, message.clone()));
                }
            }
            Outcome::Broken(message) => {
                report.broken += 1;
                found.push((FindingKind::Broken, message.clone()));
            }
            Outcome::Crash(message) => {
                report.crashes += 1;
                found.push((FindingKind::Crash, message.clone()));
            }
            Outcome::Hang => {
                report.hangs += 1;
                found.push((FindingKind::Hang, format!("no result within {:?}", plan.case_time)));
            }
        }
        if result.over_allocated() {
            report.over_allocations += 1;
            found.push((
                FindingKind::OverAllocation,
                format!(
                    "peak {} live, largest request {}{}, bound {} for {} of input",
                    human(result.alloc.peak_bytes),
                    human(result.alloc.largest_request),
                    if result.alloc.refused { " (refused)" } else { "" },
                    human(result.bound),
                    human(result.input_bytes),
                ),
            ));
        }
        for (kind, message) in found {
            let key: &'static str = match kind {
                FindingKind::Crash => "crash",
                FindingKind::Hang => "hang",
                FindingKind::OverAllocation => "alloc",
                FindingKind::Broken => "broken",
                FindingKind::SeedRejected => "seed",
            };
            let count = saved.entry(key).or_insert(0);
            let dir = match &plan.crash_dir {
                Some(crash_dir) if *count < SAVED_PER_KIND => {
                    *count += 1;
                    let replay = if unmutated {
                        format!("seed #{index} of the target, unmutated")
                    } else {
                        format!("cfi2p-fuzz --target {} --replay {seed:#018x}", target.name)
                    };
                    let text = format!(
                        "target: {}\nkind: {kind:?}\nseed: {seed:#018x}\nmessage: {message}\nreplay: {replay}\n\
                         or: cfi2p-fuzz --target {} --replay-dir <this folder>\n",
                        target.name, target.name
                    );
                    save(crash_dir, target.name, seed, &files, &text)
                }
                _ => None,
            };
            report.findings.push(Finding {
                kind,
                target: target.name,
                seed,
                unmutated,
                message,
                saved: dir,
            });
        }
        if matches!(result.outcome, Outcome::Hang) {
            // the abandoned worker still runs and allocates: later counts would be wrong
            report.stopped = true;
            break;
        }
    }
    std::fs::remove_dir_all(&scratch).ok();
    report.elapsed = start.elapsed();
    report
}
