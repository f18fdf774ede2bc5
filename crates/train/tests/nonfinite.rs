//! Non-finite training steps (issue 13 §3): a NaN injected into one batch is skipped without
//! touching the weights, the BatchNorm statistics or the optimiser, and is logged with its
//! step, samples and cause; `max_nonfinite_in_a_row` of them stop the run with an error and
//! the last good checkpoint intact.

use std::path::PathBuf;

mod common;
use common::{StageState, last_state};

use cfi2p_model::Backend;
use cfi2p_train::checkpoint::LAST;
use cfi2p_train::report::read_jsonl;
use cfi2p_train::trainer::{METRICS, TrainOptions, create_run, train_coarse};
use cfi2p_train::{ExperimentConfig, TrainError};

fn tiny_run(tag: &str, edit: impl FnOnce(&mut ExperimentConfig)) -> PathBuf {
    let file = cfi2p_testkit::workspace_root().join("configs/test-tiny.toml");
    let mut config = ExperimentConfig::from_file(&file).unwrap();
    config.output.dir =
        std::env::temp_dir().join(format!("cfi2p-nan-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&config.output.dir);
    edit(&mut config);
    create_run(&config, &file).unwrap()
}

fn options(stop: Option<usize>, nan_at_steps: Vec<usize>) -> TrainOptions {
    TrainOptions { stop_after_step: stop, quiet: true, nan_at_steps }
}

#[test]
fn a_nan_batch_is_skipped_and_changes_nothing() {
    let run = tiny_run("skip", |_| {});
    train_coarse(&run, Backend::Flex, &options(Some(2), vec![])).unwrap();
    let before = last_state(&run, "coarse");
    assert_eq!(before.step, 2);
    // step index 2 (the third) gets a NaN pixel
    let out = train_coarse(&run, Backend::Flex, &options(Some(3), vec![2])).unwrap();
    let StageState { step, weights, optimizer } = last_state(&run, "coarse");
    assert_eq!(step, 3, "the skipped batch still counts as a step of the epoch");
    assert!(
        weights == before.weights,
        "a skipped step changed the weights or BatchNorm statistics"
    );
    assert!(optimizer == before.optimizer, "a skipped step changed the optimiser state");
    assert!(out.train_losses.is_empty());
    let [(skipped, what)] = out.skipped_steps.as_slice() else {
        panic!("one skipped step expected: {:?}", out.skipped_steps)
    };
    assert_eq!(*skipped, 2);
    assert!(
        what.contains("loss NaN") && what.contains("non-finite input: img of sample"),
        "{what}"
    );
    // the log says so, with the samples
    let records = read_jsonl(&run.join(METRICS)).unwrap();
    let line = records.iter().find(|r| r.kind == "nonfinite").expect("a nonfinite line");
    assert_eq!(line.step, 3);
    assert!(line.note.as_deref().is_some_and(|n| n.contains("in samples ")), "{line:?}");
    // and the run goes on: the rest of the stage trains on finite losses
    let rest = train_coarse(&run, Backend::Flex, &options(None, vec![])).unwrap();
    assert_eq!(rest.steps_done, rest.total_steps);
    assert!(rest.train_losses.iter().all(|(_, l)| l.is_finite()));
    std::fs::remove_dir_all(run.parent().unwrap()).ok();
}

#[test]
fn k_nonfinite_steps_in_a_row_stop_the_run_and_keep_its_checkpoint() {
    let run = tiny_run("stop", |c| c.train.max_nonfinite_in_a_row = 2);
    train_coarse(&run, Backend::Flex, &options(Some(1), vec![])).unwrap();
    let first = last_state(&run, "coarse");
    // one skipped step is tolerated, a finite one resets the count, two in a row stop
    let err = train_coarse(&run, Backend::Flex, &options(None, vec![1, 3, 4])).unwrap_err();
    let TrainError::NonFinite { count, step, ref checkpoint, .. } = err else {
        panic!("expected a non-finite stop, got {err}")
    };
    assert_eq!((count, step), (2, 4), "{err}");
    let message = err.to_string();
    assert!(
        message.contains("2 non-finite coarse steps in a row") && message.contains("last.json"),
        "{message}"
    );
    assert_eq!(checkpoint, &run.join("coarse").join(LAST));
    // the last checkpoint is the one after the finite step 2 (index 2, step count 3) and its
    // skipped neighbour 3: step 4 was never checkpointed, and it loads
    let last = last_state(&run, "coarse");
    assert_eq!(last.step, 4);
    assert!(last.weights != first.weights, "the finite step 2 trained");
    let records = read_jsonl(&run.join(METRICS)).unwrap();
    let skipped: Vec<usize> =
        records.iter().filter(|r| r.kind == "nonfinite").map(|r| r.step).collect();
    assert_eq!(skipped, vec![2, 4, 5]);
    // resuming without the fault finishes the stage
    let rest = train_coarse(&run, Backend::Flex, &options(None, vec![])).unwrap();
    assert_eq!(rest.steps_done, rest.total_steps);
    std::fs::remove_dir_all(run.parent().unwrap()).ok();
}

#[test]
fn a_zero_tolerance_is_a_config_error() {
    let file = cfi2p_testkit::workspace_root().join("configs/test-tiny.toml");
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("seed = 5", "seed = 5\nmax_nonfinite_in_a_row = 0");
    let path = std::env::temp_dir().join(format!("cfi2p-nan-zero-{}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    let err = ExperimentConfig::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("max_nonfinite_in_a_row"), "{err}");
    std::fs::remove_file(&path).ok();
}
