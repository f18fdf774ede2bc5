//! Data-parallel training on the hardware (`crates/train/src/parallel.rs`), behind the `wgpu`
//! or `cuda` feature; the backend is `CFI2P_GPU_BACKEND`. `scripts/device-check.sh` runs it.
//!
//! - Every GPU: `configs/test-tiny.toml` through the data-parallel path with one device (on
//!   cuda, the single-rank `all_reduce` runs) trains like the plain loop.
//! - With ≥ 2 cuda devices: a step of two replicas on `B/2` each, gradients averaged by Burn's
//!   `all_reduce`, equals one device's step on the mean of the two halves' losses (the DDP
//!   definition with each replica's own BatchNorm batch statistics), and two such steps leave
//!   both replicas with the same weights; and the trainer runs, checkpoints once and resumes
//!   on two devices.
//!
//! Without the devices a test prints one line and passes.
#![cfg(any(feature = "wgpu", feature = "cuda"))]

use std::collections::HashSet;
use std::path::PathBuf;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;
use cfi2p_data::kitti::Split;
use cfi2p_model::{Backend, CoarseI2P, DeviceSpec};
use cfi2p_testkit::model::gpu_backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::parallel::{Shard, all_reduce_gradients, gradient_ids, reduce_operation};
use cfi2p_train::stage::coarse_loss;
use cfi2p_train::trainer::{
    StageOutcome, TrainOptions, batcher, create_run, open_source, optimizer, train_coarse,
};

/// Losses of the same steps on one GPU through two code paths (the same kernels; a reduction
/// may be scheduled differently between runs).
const SAME_GPU_LOSS_REL_TOLERANCE: f32 = 1e-5;
/// Weights after two Adam steps from gradients reduced in another order (NCCL's mean against
/// one device's two-forward sum): Adam divides by √v, so an entry whose gradient is near zero
/// moves by up to ~lr whatever its rounding.
const WEIGHT_ABS_TOLERANCE: f32 = 2e-3;

const QUIET: TrainOptions =
    TrainOptions { stop_after_step: None, quiet: true, nan_at_steps: Vec::new() };

/// `configs/test-tiny.toml` without dropout: each device has its own generator, so a replica on
/// another device would draw other masks than the one-device reference.
fn tiny_config() -> (ExperimentConfig, PathBuf) {
    let file = cfi2p_testkit::workspace_root().join("configs/test-tiny.toml");
    let mut config = ExperimentConfig::from_file(&file).unwrap();
    let model = config.model_config().unwrap().without_dropout();
    config.model.overrides = toml::Table::try_from(&model).unwrap();
    (config, file)
}

fn tiny_run(tag: &str, devices: &[String]) -> PathBuf {
    let (mut config, file) = tiny_config();
    config.output.dir = std::env::temp_dir().join(format!("cfi2p-dp-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&config.output.dir);
    config.train.devices = devices.to_vec();
    config.train.coarse.epochs = 2; // 4 steps of batch 2
    create_run(&config, &file).unwrap()
}

/// The cuda devices present, by probing indices (at most 8).
fn cuda_devices() -> Vec<DeviceSpec> {
    if gpu_backend() != Backend::Cuda {
        return Vec::new();
    }
    (0..8)
        .map(|index| DeviceSpec { backend: Backend::Cuda, index })
        .take_while(|d| d.device().is_ok())
        .collect()
}

/// The first two cuda devices, or `None` with the skip line when there are fewer.
fn two_cuda_devices() -> Option<Vec<DeviceSpec>> {
    let specs = cuda_devices();
    if specs.len() < 2 {
        eprintln!("skipping: {} cuda device(s), the test needs 2", specs.len());
        return None;
    }
    Some(specs[..2].to_vec())
}

fn assert_losses_close(what: &str, a: &StageOutcome, b: &StageOutcome) {
    assert_eq!(a.train_losses.len(), b.train_losses.len(), "{what}: steps");
    for ((step, x), (_, y)) in a.train_losses.iter().zip(&b.train_losses) {
        let rel = (x - y).abs() / x.abs().max(1e-6);
        eprintln!("{what} step {step}: {x:.6} {y:.6} ({rel:.1e})");
        assert!(rel <= SAME_GPU_LOSS_REL_TOLERANCE, "{what} step {step}: {x} vs {y}");
    }
}

#[test]
fn one_gpu_through_the_data_parallel_path_trains_like_the_plain_loop() {
    let gpu = gpu_backend();
    if let Err(e) = gpu.device() {
        eprintln!("skipping: {e}");
        return;
    }
    let plain = tiny_run("plain", &[]);
    let one = tiny_run("one", &[format!("{gpu}:0")]);
    let a = train_coarse(&plain, gpu, &QUIET).unwrap();
    let b = train_coarse(&one, gpu, &QUIET).unwrap();
    assert!(!a.train_losses.is_empty());
    assert_losses_close("plain vs one-device data-parallel", &a, &b);
    for run in [plain, one] {
        let _ = std::fs::remove_dir_all(run.parent().unwrap());
    }
}

/// The trainable weights of a model, read back, by module order.
fn weights(model: &CoarseI2P) -> Vec<Vec<f32>> {
    struct Read(Vec<Vec<f32>>);
    impl ModuleVisitor for Read {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.is_require_grad() {
                self.0.push(param.val().into_data().convert::<f32>().try_to_vec().unwrap());
            }
        }
    }
    let mut read = Read(Vec::new());
    model.visit(&mut read);
    read.0
}

fn max_abs_difference(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs()))
        .fold(0.0, f32::max)
}

#[test]
fn two_replicas_step_like_one_device_on_the_mean_of_the_halves() {
    let Some(specs) = two_cuda_devices() else { return };
    let (config, _) = tiny_config();
    let set = open_source(&config, Split::Train).unwrap();
    let devices: Vec<Device> = specs.iter().map(|d| d.device().unwrap().autodiff()).collect();
    let inner: Vec<Device> = devices.iter().map(|d| d.clone().inner()).collect();
    let host = Backend::Flex.device().unwrap().autodiff();
    host.seed(config.train.seed);
    let model_cfg = config.model_config().unwrap().coarse;
    // held while each replica forks from it, so every parameter initialises here, on the host
    let start: CoarseI2P = model_cfg.init(&host);
    let batcher = batcher(&config).unwrap();
    let op = reduce_operation(config.supervision.loss.coarse_reduction);
    let lr = config.schedule.coarse.lr;
    let batches: &[Vec<usize>] = &[vec![0, 1], vec![2, 3]];

    // the replicas, one thread each (NCCL's ranks join concurrently)
    let replicas: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..2)
            .map(|rank| {
                let (device, inner, start, set, batcher) =
                    (&devices[rank], &inner, &start, &set, &batcher);
                let config = &config;
                scope.spawn(move || {
                    let mut model = start.clone().fork(device);
                    let mut optim = optimizer(&config.optimizer);
                    for batch in batches {
                        let shard = Shard { rank, world: 2 }.of_batch(batch);
                        let samples = set.get_many(shard, 0).unwrap();
                        let input = batcher.try_batch(samples, device).unwrap();
                        let loss = coarse_loss(&model, &input, &config.supervision).unwrap();
                        let grads = GradientsParams::from_grads(loss.backward(), &model);
                        // both replicas have the same structure, so the same ids
                        let ids: HashSet<_> = gradient_ids(&model, &grads).into_iter().collect();
                        let grads = all_reduce_gradients(&model, grads, &ids, (op, inner), device);
                        model = optim.step(lr, model, grads);
                    }
                    weights(&model)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });

    // one device, the mean of the halves' losses
    let device = &devices[0];
    let mut model = start.clone().fork(device);
    let mut optim = optimizer(&config.optimizer);
    for batch in batches {
        let halves: Vec<Tensor<1>> = (0..2)
            .map(|rank| {
                let samples = set.get_many(Shard { rank, world: 2 }.of_batch(batch), 0).unwrap();
                let input = batcher.try_batch(samples, device).unwrap();
                coarse_loss(&model, &input, &config.supervision).unwrap()
            })
            .collect();
        let loss = Tensor::cat(halves, 0).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(lr, model, grads);
    }
    let reference = weights(&model);
    assert_eq!(replicas[0], replicas[1], "the replicas' weights differ after two steps");
    let worst = max_abs_difference(&replicas[0], &reference);
    eprintln!("two replicas against one device: max |Δw| = {worst:.2e}");
    assert!(worst <= WEIGHT_ABS_TOLERANCE, "{worst}");
}

#[test]
fn two_gpus_train_checkpoint_once_and_resume_through_the_trainer() {
    let Some(specs) = two_cuda_devices() else { return };
    let names: Vec<String> = specs.iter().map(|d| d.to_string()).collect();
    let whole = tiny_run("whole", &names);
    let killed = tiny_run("killed", &names);
    let a = train_coarse(&whole, Backend::Cuda, &QUIET).unwrap();
    let stop = TrainOptions { stop_after_step: Some(2), ..QUIET };
    train_coarse(&killed, Backend::Cuda, &stop).unwrap();
    let rest = train_coarse(&killed, Backend::Cuda, &QUIET).unwrap();
    let tail = StageOutcome { train_losses: a.train_losses[2..].to_vec(), ..a.clone() };
    assert_losses_close("resumed vs whole (2 devices)", &tail, &rest);
    // `checkpoint_every_steps = 1`: one folder per step and the fresh one, each written once
    let folders = std::fs::read_dir(whole.join("coarse"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("ckpt-"))
        .count();
    assert_eq!(folders, a.total_steps + 1);
    for run in [whole, killed] {
        let _ = std::fs::remove_dir_all(run.parent().unwrap());
    }
}
