//! Training on a GPU backend equals training on flex: `configs/test-tiny.toml`'s coarse and
//! fine stages for a few steps on each backend, from the same weights (drawn on the host) and
//! the same batches, give the same losses and the same device → host reads per step. Behind
//! the `wgpu` or `cuda` feature; the backend is `CFI2P_GPU_BACKEND` (default: the one compiled
//! in, wgpu first). Without a GPU, wgpu runs on Mesa's software Vulkan driver (lavapipe); with
//! no device the test skips with one line:
//!
//! ```sh
//! apt-get install -y --no-install-recommends mesa-vulkan-drivers libvulkan1
//! cargo test --release -p cfi2p-tests --features wgpu --test gpu_training
//! ```
#![cfg(any(feature = "wgpu", feature = "cuda"))]

use std::path::{Path, PathBuf};

use cfi2p_model::Backend;
use cfi2p_testkit::model::gpu_backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::report::read_jsonl;
use cfi2p_train::trainer::{StageOutcome, TrainOptions, create_run, train_coarse, train_fine};

/// The first coarse step's loss: one forward of equal weights on the same batch, f32 with
/// other reduction orders (lavapipe, 2026-12-21: 3.0e-6).
const FIRST_STEP_REL_TOLERANCE: f32 = 1e-4;
/// Every later step, after Adam updates: Adam's first update is lr · m̂ / (√v̂ + ε) = ±lr for
/// every entry whatever its gradient's size, so an entry whose gradient is zero up to rounding
/// moves by ±lr in a direction each backend's rounding picks, and the losses drift apart far
/// beyond the forward's error (lavapipe, 2026-12-21: ≤ 3.5e-3 over 4 coarse and 2 fine steps;
/// the host-init bug this test found gave 55 % at step 0).
const AFTER_ADAM_REL_TOLERANCE: f32 = 1e-2;

const QUIET: TrainOptions =
    TrainOptions { stop_after_step: None, quiet: true, nan_at_steps: Vec::new() };

fn run(backend: Backend) -> (PathBuf, StageOutcome, StageOutcome) {
    let root = cfi2p_testkit::workspace_root();
    let file = root.join("configs/test-tiny.toml");
    let mut config = ExperimentConfig::from_file(&file).unwrap();
    let out = std::env::temp_dir().join(format!("cfi2p-gpu-{backend}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    config.output.dir = out;
    config.train.coarse.epochs = 2; // 4 steps of batch 2
    // each backend has its own generator, so dropout would draw other masks on each: the
    // comparison trains without it (every other random draw is seeded per step on the host)
    let model = config.model_config().unwrap().without_dropout();
    config.model.overrides = toml::Table::try_from(&model).unwrap();
    let run = create_run(&config, &file).unwrap();
    let coarse = train_coarse(&run, backend, &QUIET).unwrap();
    let fine = train_fine(&run, backend, &QUIET).unwrap();
    (run, coarse, fine)
}

/// `(stage, step, host reads, fine candidates)` of every train line.
fn step_counts(run: &Path) -> Vec<(String, usize, Option<u64>, Option<usize>)> {
    let lines = read_jsonl(&run.join("metrics.jsonl")).unwrap();
    lines
        .into_iter()
        .filter(|l| l.kind == "train")
        .map(|l| (l.stage, l.step, l.host_reads, l.candidates))
        .collect()
}

fn assert_close(stage: &str, flex: &[(usize, f32)], gpu: &[(usize, f32)]) {
    assert_eq!(flex.len(), gpu.len(), "{stage}: steps");
    assert!(!flex.is_empty(), "{stage}: no steps ran");
    for ((step, a), (step_g, b)) in flex.iter().zip(gpu) {
        assert_eq!(step, step_g);
        let rel = (a - b).abs() / a.abs().max(1e-6);
        eprintln!("{stage} step {step}: flex {a:.6} gpu {b:.6} (relative {rel:.2e})");
        let first = stage == "coarse" && *step == 1;
        let tolerance = if first { FIRST_STEP_REL_TOLERANCE } else { AFTER_ADAM_REL_TOLERANCE };
        assert!(rel <= tolerance, "{stage} step {step}: {a} vs {b} (tolerance {tolerance:.0e})");
    }
}

#[test]
fn tiny_coarse_and_fine_steps_on_the_gpu_match_flex() {
    let gpu = gpu_backend();
    if let Err(e) = gpu.device() {
        eprintln!(
            "skipping: {e} (for wgpu on lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)"
        );
        return;
    }
    let (run_flex, coarse_flex, fine_flex) = run(Backend::Flex);
    let (run_gpu, coarse_gpu, fine_gpu) = run(gpu);
    assert_close("coarse", &coarse_flex.train_losses, &coarse_gpu.train_losses);
    assert_close("fine", &fine_flex.train_losses, &fine_gpu.train_losses);
    let (reads_flex, reads_gpu) = (step_counts(&run_flex), step_counts(&run_gpu));
    eprintln!("host reads per step: flex {reads_flex:?}, {gpu} {reads_gpu:?}");
    assert!(reads_flex.iter().all(|(_, _, r, _)| r.is_some_and(|r| r > 0)));
    // the GPU runs the reference compositions where flex has host kernels: neither may read
    // more; and the fine steps sample the same candidates
    assert_eq!(reads_flex, reads_gpu, "device → host reads or fine candidates per step differ");
    for run in [run_flex, run_gpu] {
        std::fs::remove_dir_all(run.parent().unwrap()).ok();
    }
}
