//! Fault injection on the real `cfi2p-train` process (issue 13 §3): SIGKILL at random moments
//! (start-up, steps, validation, the test protocol, checkpoint writes), a full disk and a
//! read-only run folder. Every resume must load, lose at most one checkpoint interval, and end
//! on the weights and optimiser state of an uninterrupted run, bit for bit.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cfi2p_train::checkpoint::LAST;
use cfi2p_train::report::read_jsonl;
use cfi2p_train::trainer::METRICS;
use rand::{RngExt, SeedableRng};

mod common;
use common::{StageState, last_state};

/// Kills the issue asks for.
const KILLS: usize = 20;
/// `checkpoint_every_steps` of the config below: the most a kill may lose.
const CHECKPOINT_INTERVAL: usize = 1;
/// Kill delays after a start, seconds: from before the run folder exists to a few steps in.
const KILL_DELAY_S: std::ops::Range<f64> = 0.05..2.5;
/// A whole tiny run takes seconds; anything near this is a hang.
const PROCESS_TIMEOUT: Duration = Duration::from_secs(300);

fn scratch(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cfi2p-kill-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `configs/test-tiny.toml` with its runs under `out` and a longer coarse stage (more moments
/// to kill), checkpointing every step.
fn write_config(out: &Path) -> PathBuf {
    let text =
        std::fs::read_to_string(cfi2p_testkit::workspace_root().join("configs/test-tiny.toml"))
            .unwrap();
    let edited = text
        .replace("dir = \"runs\"", &format!("dir = {:?}", out.display().to_string()))
        .replacen("epochs = 3", "epochs = 5", 1);
    assert!(edited.contains(&out.display().to_string()) && edited.contains("epochs = 5"));
    let path = out.join("config.toml");
    std::fs::write(&path, edited).unwrap();
    path
}

/// The run folder under `out`, if one was created (hidden temporaries are not runs).
fn run_dir(out: &Path) -> Option<PathBuf> {
    std::fs::read_dir(out)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir() && !p.file_name().unwrap().to_string_lossy().starts_with('.'))
}

fn train(config: &Path, run: Option<&Path>, log: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cfi2p-train"));
    match run {
        Some(run) => cmd.arg("--resume").arg(run),
        None => cmd.arg("--config").arg(config),
    };
    cmd.args(["--stage", "all"]).stdout(Stdio::null());
    cmd.stderr(std::fs::File::create(log).unwrap());
    cmd
}

/// Waits for the child, at most `limit`; `None` while it still runs.
fn wait_for(child: &mut Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return Some(status);
        }
        if start.elapsed() >= limit {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn finish(mut child: Child, log: &Path) {
    let status = wait_for(&mut child, PROCESS_TIMEOUT).unwrap_or_else(|| {
        let _ = child.kill();
        panic!("cfi2p-train ran past {PROCESS_TIMEOUT:?}")
    });
    assert!(status.success(), "cfi2p-train failed: {}", std::fs::read_to_string(log).unwrap());
}

/// Asserts two runs ended in the same state, naming what differs.
fn assert_same(run: (StageState, StageState), reference: &(StageState, StageState), what: &str) {
    let mut diffs = common::differences(&run.0, &reference.0);
    diffs
        .extend(common::differences(&run.1, &reference.1).into_iter().map(|d| format!("fine {d}")));
    assert!(
        diffs.is_empty(),
        "{what}: the final state differs from the uninterrupted run's: {:?}",
        &diffs[..diffs.len().min(8)]
    );
}

/// The final checkpoints of both stages.
fn final_states(run: &Path) -> (StageState, StageState) {
    (last_state(run, "coarse"), last_state(run, "fine"))
}

/// Where a killed run stood.
fn phase(run: Option<&Path>) -> &'static str {
    let Some(run) = run else { return "before the run folder" };
    let stage_dir = |s: &str| run.join(s);
    let temp = ["coarse", "fine"].iter().any(|s| {
        std::fs::read_dir(stage_dir(s)).is_ok_and(|entries| {
            entries.flatten().any(|e| e.file_name().to_string_lossy().starts_with(".tmp-"))
        })
    });
    if temp {
        "checkpoint write"
    } else if run.join("eval").exists() {
        "final evaluation"
    } else if !stage_dir("coarse").join(LAST).exists() {
        "start-up"
    } else {
        within_stage(run)
    }
}

/// A kill inside a stage: after a step, was it validating or running the test protocol?
fn within_stage(run: &Path) -> &'static str {
    let config = cfi2p_train::trainer::open_run(run).unwrap();
    let records = read_jsonl(&run.join(METRICS)).unwrap_or_default();
    let stage = if run.join("fine").join(LAST).exists() { "fine" } else { "coarse" };
    let Some(step) =
        records.iter().filter(|r| r.stage == stage && r.kind == "train").map(|r| r.step).max()
    else {
        return "step";
    };
    let settings = if stage == "fine" { &config.train.fine } else { &config.train.coarse };
    let validated = records.iter().any(|r| r.stage == stage && r.kind == "val" && r.step == step);
    let evaluated =
        cfi2p_train::report::read_registration(&run.join(cfi2p_train::trainer::REGISTRATION))
            .is_ok_and(|r| r.iter().any(|r| r.step == step));
    if step.is_multiple_of(settings.val_every_steps) && !validated {
        "validation"
    } else if settings.eval_every_steps.is_some_and(|k| step.is_multiple_of(k)) && !evaluated {
        "test protocol"
    } else {
        "step"
    }
}

/// Steps the metrics log has past each stage's last checkpoint.
fn steps_lost(run: &Path) -> usize {
    let Ok(records) = read_jsonl(&run.join(METRICS)) else { return 0 };
    ["coarse", "fine"]
        .iter()
        .map(|stage| {
            let logged = records
                .iter()
                .filter(|r| r.stage == *stage && r.kind == "train")
                .map(|r| r.step)
                .max();
            let Some(logged) = logged else { return 0 };
            let pointer = cfi2p_train::checkpoint::read_pointer(&run.join(stage).join(LAST))
                .unwrap_or_else(|e| {
                    panic!("{stage} trained to step {logged} without a checkpoint: {e}")
                });
            logged.saturating_sub(pointer.step)
        })
        .max()
        .unwrap_or(0)
}

/// The uninterrupted run's final checkpoints, trained once for all the tests here.
fn reference() -> &'static (StageState, StageState) {
    static REFERENCE: std::sync::OnceLock<(StageState, StageState)> = std::sync::OnceLock::new();
    REFERENCE.get_or_init(|| {
        let base = scratch("base");
        let config = write_config(&base);
        finish(train(&config, None, &base.join("log")).spawn().unwrap(), &base.join("log"));
        let states = final_states(&run_dir(&base).unwrap());
        std::fs::remove_dir_all(&base).ok();
        states
    })
}

#[test]
fn sigkill_at_random_moments_resumes_to_the_uninterrupted_weights() {
    let reference = reference();

    let mut rng = rand_pcg::Pcg64::seed_from_u64(0x5191_4b11);
    let mut kills: Vec<(f64, &str)> = Vec::new();
    let mut max_lost = 0;
    let mut campaigns = 0;
    while kills.len() < KILLS {
        // one run killed until it finishes (or until enough kills, then left to finish)
        let out = scratch(&format!("c{campaigns}"));
        let config = write_config(&out);
        let log = out.join("log");
        loop {
            let run = run_dir(&out);
            let mut child = train(&config, run.as_deref(), &log).spawn().unwrap();
            if kills.len() >= KILLS {
                finish(child, &log);
                break;
            }
            let delay = rng.random_range(KILL_DELAY_S);
            if let Some(status) = wait_for(&mut child, Duration::from_secs_f64(delay)) {
                assert!(status.success(), "{}", std::fs::read_to_string(&log).unwrap());
                break;
            }
            child.kill().unwrap();
            child.wait().unwrap();
            let run = run_dir(&out);
            kills.push((delay, phase(run.as_deref())));
            if let Some(run) = &run {
                let lost = steps_lost(run);
                assert!(lost <= CHECKPOINT_INTERVAL, "kill {} lost {lost} steps", kills.len());
                max_lost = max_lost.max(lost);
            }
        }
        let run = run_dir(&out).unwrap();
        assert_same(final_states(&run), reference, &format!("campaign {campaigns}"));
        std::fs::remove_dir_all(&out).ok();
        campaigns += 1;
    }
    let mut phases: Vec<(&str, usize)> = Vec::new();
    for (_, p) in &kills {
        match phases.iter_mut().find(|(q, _)| q == p) {
            Some((_, n)) => *n += 1,
            None => phases.push((p, 1)),
        }
    }
    eprintln!(
        "{} kills in {campaigns} runs, all resumed to the uninterrupted weights bit for bit; at most {max_lost} step lost; phases: {phases:?}",
        kills.len()
    );
}

/// A mount made for a test, undone when dropped.
struct Mount(PathBuf);

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// `mount ARGS… TARGET`, or `None` where this machine does not allow it (no privileges).
fn mount(args: &[&str], target: &Path) -> Option<Mount> {
    let status = Command::new("mount").args(args).arg(target).stderr(Stdio::null()).status();
    status.is_ok_and(|s| s.success()).then(|| Mount(target.to_path_buf()))
}

/// One stderr line of a failed run that names a file of the run and the cause.
fn assert_names_the_failure(log: &Path, run: &Path, causes: &[&str]) {
    let text = std::fs::read_to_string(log).unwrap();
    let line = text.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or_default();
    assert!(
        line.contains(&run.display().to_string()) && causes.iter().any(|c| line.contains(c)),
        "expected the last line to name a file in {} and one of {causes:?}:\n{text}",
        run.display()
    );
}

#[test]
fn a_full_disk_fails_clearly_and_keeps_the_last_checkpoint() {
    let reference = reference();
    let out = scratch("full");
    let disk = out.join("disk");
    std::fs::create_dir_all(&disk).unwrap();
    let config = write_config(&out);
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        text.replace(
            &format!("{:?}", out.display().to_string()),
            &format!("{:?}", disk.display().to_string()),
        ),
    )
    .unwrap();
    let log = out.join("log");
    // 1 MiB holds the run files and the step-0 checkpoint (a 0.3 MB model, no Adam state yet),
    // not the step-1 one beside it (model and 0.7 MB of Adam moments)
    let tmpfs = mount(&["-t", "tmpfs", "-o", "size=1m", "tmpfs"], &disk);
    let status = match &tmpfs {
        Some(_) => train(&config, None, &log).status().unwrap(),
        None => {
            // no mounts here: a 500 kB file-size limit fails the same writes (EFBIG)
            eprintln!("no tmpfs (mount not permitted): the full disk is a file-size limit");
            let mut cmd = Command::new("sh");
            cmd.arg("-c")
                .arg("trap '' XFSZ; ulimit -f 1000; exec \"$0\" \"$@\"")
                .arg(env!("CARGO_BIN_EXE_cfi2p-train"))
                .arg("--config")
                .arg(&config)
                .args(["--stage", "all"])
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(&log).unwrap());
            cmd.status().unwrap()
        }
    };
    assert!(
        !status.success(),
        "the run cannot have fit: {}",
        std::fs::read_to_string(&log).unwrap()
    );
    let run = run_dir(&disk).expect("the run folder was created");
    assert_names_the_failure(&log, &run, &["No space left on device", "File too large"]);
    // the last checkpoint is whole: it loads, and no partial folder is left
    let before = last_state(&run, "coarse");
    assert_eq!(before.step, 0);
    let leftovers: Vec<_> = std::fs::read_dir(run.join("coarse"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "partial checkpoint left: {leftovers:?}");
    // with space again (the run moved off the small disk), it resumes to the same weights
    let moved = out.join("moved");
    let copied = Command::new("cp").arg("-r").arg(&run).arg(&moved).status().unwrap();
    assert!(copied.success());
    drop(tmpfs);
    finish(train(&config, Some(&moved), &log).spawn().unwrap(), &log);
    assert_same(final_states(&moved), reference, "after the full disk");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn a_read_only_run_folder_fails_clearly_and_resumes_once_writable() {
    let reference = reference();
    let out = scratch("ro");
    let config = write_config(&out);
    let log = out.join("log");
    // two coarse steps, then the folder turns read-only
    let mut child = train(&config, None, &log).spawn().unwrap();
    let run = loop {
        if let Some(run) = run_dir(&out)
            && read_jsonl(&run.join(METRICS))
                .is_ok_and(|r| r.iter().any(|r| r.kind == "train" && r.step >= 2))
        {
            child.kill().unwrap();
            child.wait().unwrap();
            break run;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it was made read-only");
        std::thread::sleep(Duration::from_millis(5));
    };
    let before = last_state(&run, "coarse");
    let source = run.display().to_string();
    let guard = mount(&["--bind", &source], &run).filter(|_| {
        let ro = Command::new("mount").args(["-o", "remount,bind,ro"]).arg(&run).status();
        ro.is_ok_and(|s| s.success())
    });
    let chmod = |mode: &str| {
        let ok = Command::new("chmod").args(["-R", mode]).arg(&run).status().unwrap();
        assert!(ok.success());
    };
    if guard.is_none() {
        chmod("a-w");
    }
    if std::fs::write(run.join("probe"), b"x").is_ok() {
        // root without mount rights writes through modes: nothing here can refuse a write
        let _ = std::fs::remove_file(run.join("probe"));
        chmod("u+w");
        eprintln!("skipping: no way to make a folder read-only on this machine");
        return;
    }
    let status = train(&config, Some(&run), &log).status().unwrap();
    assert!(!status.success());
    assert_names_the_failure(&log, &run, &["Read-only file system", "Permission denied"]);
    drop(guard);
    chmod("u+w");
    assert!(last_state(&run, "coarse") == before, "the failed resume changed the checkpoint");
    finish(train(&config, Some(&run), &log).spawn().unwrap(), &log);
    assert_same(final_states(&run), reference, "after the read-only folder");
    std::fs::remove_dir_all(&out).ok();
}
