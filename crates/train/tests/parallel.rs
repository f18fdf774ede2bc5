//! The data-parallel path (`[train] devices`) on the CPU: with one flex device it trains
//! exactly like the plain loop (every loss, validation, host read count, weight, BatchNorm
//! statistic and optimiser entry), resumes exactly, and device lists that cannot run are errors
//! before any step. Two or more devices need collectives, which only cuda has: those runs are
//! `tests/tests/data_parallel.rs`, in the device check.

use std::path::PathBuf;

mod common;
use common::last_state;

use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::report::read_jsonl;
use cfi2p_train::trainer::{
    METRICS, StageOutcome, TrainOptions, create_run, train_coarse, train_fine,
};

/// flex's random generator (dropout, initialisation) is one per process: trainings that are
/// compared with each other take turns, or the other test's draws interleave with theirs.
static ONE_TRAINING_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn turn() -> std::sync::MutexGuard<'static, ()> {
    ONE_TRAINING_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

const QUIET: TrainOptions =
    TrainOptions { stop_after_step: None, quiet: true, nan_at_steps: Vec::new() };

fn tiny_run(tag: &str, devices: &[&str]) -> PathBuf {
    let file = cfi2p_testkit::workspace_root().join("configs/test-tiny.toml");
    let mut config = ExperimentConfig::from_file(&file).unwrap();
    config.output.dir =
        std::env::temp_dir().join(format!("cfi2p-parallel-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&config.output.dir);
    config.train.devices = devices.iter().map(|d| d.to_string()).collect();
    create_run(&config, &file).unwrap()
}

/// Every line of `metrics.jsonl` without its timing (samples/s).
fn records(run: &std::path::Path) -> Vec<String> {
    read_jsonl(&run.join(METRICS))
        .unwrap()
        .into_iter()
        .map(|mut r| {
            r.samples_per_s = None;
            format!("{r:?}")
        })
        .collect()
}

fn both_stages(run: &std::path::Path) -> (StageOutcome, StageOutcome) {
    (
        train_coarse(run, Backend::Flex, &QUIET).unwrap(),
        train_fine(run, Backend::Flex, &QUIET).unwrap(),
    )
}

#[test]
fn one_device_through_the_data_parallel_path_trains_like_the_plain_loop() {
    let _turn = turn();
    let plain = tiny_run("plain", &[]);
    let parallel = tiny_run("one", &["flex"]);
    let (plain_coarse, plain_fine) = both_stages(&plain);
    let (coarse, fine) = both_stages(&parallel);
    assert!(!plain_coarse.train_losses.is_empty() && !plain_fine.train_losses.is_empty());
    assert_eq!(
        coarse,
        StageOutcome { best_checkpoint: coarse.best_checkpoint.clone(), ..plain_coarse }
    );
    assert_eq!(fine, StageOutcome { best_checkpoint: fine.best_checkpoint.clone(), ..plain_fine });
    // losses, validations, candidates and host reads of every step, in order
    assert_eq!(records(&parallel), records(&plain));
    for stage in ["coarse", "fine"] {
        assert!(last_state(&parallel, stage) == last_state(&plain, stage), "{stage} checkpoint");
    }
    for run in [plain, parallel] {
        let _ = std::fs::remove_dir_all(run.parent().unwrap());
    }
}

#[test]
fn the_data_parallel_path_resumes_exactly() {
    let _turn = turn();
    let whole = tiny_run("whole", &["flex"]);
    let killed = tiny_run("killed", &["flex"]);
    train_coarse(&whole, Backend::Flex, &QUIET).unwrap();
    let stop = TrainOptions { stop_after_step: Some(2), ..QUIET };
    let first = train_coarse(&killed, Backend::Flex, &stop).unwrap();
    assert_eq!(first.steps_done, 2);
    let rest = train_coarse(&killed, Backend::Flex, &QUIET).unwrap();
    assert_eq!(rest.steps_done, rest.total_steps);
    assert!(last_state(&killed, "coarse") == last_state(&whole, "coarse"));
    for run in [whole, killed] {
        let _ = std::fs::remove_dir_all(run.parent().unwrap());
    }
}

#[test]
fn device_lists_that_cannot_run_are_errors_before_any_step() {
    let other = tiny_run("other", &["cuda:0"]);
    let e = train_coarse(&other, Backend::Flex, &QUIET).unwrap_err().to_string();
    assert!(e.contains("train.devices lists `cuda:0` but the run's backend is `flex`"), "{e}");
    // two wgpu adapters: wgpu has no collectives (checked before any device is created, so
    // this holds in builds without the wgpu feature too)
    let two = tiny_run("two", &["wgpu:0", "wgpu:1"]);
    let e = train_coarse(&two, Backend::Wgpu, &QUIET).unwrap_err().to_string();
    assert!(e.contains("needs Burn's collectives") && e.contains("only the cuda backend"), "{e}");
    for run in [other, two] {
        assert!(!run.join("coarse").exists(), "nothing was trained or written");
        let _ = std::fs::remove_dir_all(run.parent().unwrap());
    }
}

#[test]
fn a_non_finite_step_is_skipped_like_the_plain_loop_skips_it() {
    let _turn = turn();
    let nan = TrainOptions { nan_at_steps: vec![1], ..QUIET };
    let plain = tiny_run("nan-plain", &[]);
    let parallel = tiny_run("nan-one", &["flex"]);
    let a = train_coarse(&plain, Backend::Flex, &nan).unwrap();
    let b = train_coarse(&parallel, Backend::Flex, &nan).unwrap();
    assert_eq!(a.skipped_steps.len(), 1);
    assert_eq!(b.skipped_steps, a.skipped_steps, "the same step, samples and cause");
    assert_eq!(records(&parallel), records(&plain));
    assert!(last_state(&parallel, "coarse") == last_state(&plain, "coarse"));
    for run in [plain, parallel] {
        let _ = std::fs::remove_dir_all(run.parent().unwrap());
    }
}
