//! Our own training loop (burn-notes §4.5): Adam with L2 decay and value clipping, StepLR per
//! epoch, validation every k steps (step 0 included), atomic best/last checkpoints and exact
//! resume.
//!
//! Run folder:
//! ```text
//! RUN/config.toml     resolved experiment config        RUN/run.json     git commit, command
//! RUN/metrics.jsonl   one line per step / validation    RUN/loss.png     loss curves
//! RUN/coarse/{last,best}.json + ckpt-<step>/            RUN/fine/…       same for the fine stage
//! ```
//!
//! Determinism: the model is initialised after `device.seed(seed)`; before step `s` the device
//! is seeded from `(seed, stage, s)` (dropout) and the fine sampling's fills use the same
//! per-step seed; the data are drawn per `(data.seed, epoch, index)` and the epoch order per
//! `(data.seed, epoch)`. Resuming at step `s` therefore replays exactly what an uninterrupted
//! run does next.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use burn::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer, decay::WeightDecayConfig};
use burn::prelude::*;
use cfi2p_data::Sample;
use cfi2p_data::batch::epoch_order;
use cfi2p_data::dataset::Dataset;
use cfi2p_data::kitti::Split;
use cfi2p_kernels::readback;
use cfi2p_model::fine::{FineI2P, FineI2PConfig};
use cfi2p_model::{Backend, CoarseI2P, CoarseI2PConfig};
use cfi2p_supervision::Reduction;
use serde::{Deserialize, Serialize};

use crate::batch::{Cfi2pBatcher, TrainBatch};
use crate::checkpoint::{self, BEST, LAST, LoopState};
use crate::config::{BestCheckpoint, ExperimentConfig, OptimizerConfig, StageConfig, StepLrConfig};
use crate::error::{Result, TrainError};
use crate::eval::{EvalRun, evaluate_model};
use crate::finite::{non_finite_gradients, non_finite_input, sample_name};
use crate::parallel::{Parallel, Shard, ValPart, rank_seed};
use crate::report::{
    MetricRecord, Progress, RegistrationRecord, append_jsonl, append_registration, plot_losses,
    plot_registration,
};
use crate::source::SampleSource;
use crate::stage::{StageKind, coarse_loss, fine_loss};

/// The resolved config inside a run folder.
pub const RUN_CONFIG: &str = "config.toml";
/// Provenance of a run.
pub const RUN_INFO: &str = "run.json";
/// The metrics log.
pub const METRICS: &str = "metrics.jsonl";
/// The loss curves.
pub const LOSS_PNG: &str = "loss.png";
/// The test protocol run during training (`[train.fine] eval_every_steps`).
pub const REGISTRATION: &str = "registration.jsonl";
/// Its curves against training wall time.
pub const REGISTRATION_PNG: &str = "registration.png";

/// `run.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    /// `git rev-parse HEAD` of the working tree (with `-dirty` when tracked files changed), or
    /// `unknown` outside a repository.
    pub git_commit: String,
    /// The command line.
    pub command: Vec<String>,
    /// The config file the run started from.
    pub config_file: PathBuf,
    /// Seconds since the Unix epoch at creation.
    pub created_unix_s: u64,
}

/// Knobs that are not part of the experiment (they never change results).
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Return after this global step as if the process were killed there (resume tests).
    pub stop_after_step: Option<usize>,
    /// Print nothing.
    pub quiet: bool,
    /// Fault injection: write a NaN into the first image of the batch at these global steps
    /// (the non-finite-step tests).
    pub nan_at_steps: Vec<usize>,
}

/// What a stage did.
#[derive(Debug, Clone, PartialEq)]
pub struct StageOutcome {
    /// `(step, loss)` of every step run by this call.
    pub train_losses: Vec<(usize, f32)>,
    /// `(step, loss)` of every validation run by this call.
    pub val_losses: Vec<(usize, Option<f32>)>,
    /// `(step, what went non-finite)` of every step skipped by this call.
    pub skipped_steps: Vec<(usize, String)>,
    /// Best validation `(step, loss)` of the stage.
    pub best: Option<(usize, f32)>,
    /// Steps done in all.
    pub steps_done: usize,
    /// Steps of the whole stage.
    pub total_steps: usize,
    /// The checkpoint folder of the best model.
    pub best_checkpoint: Option<PathBuf>,
}

fn git_commit(dir: &Path) -> String {
    let run = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .current_dir(dir)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match run(&["rev-parse", "HEAD"]) {
        Some(head) => {
            let dirty = run(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty { format!("{head}-dirty") } else { head }
        }
        None => "unknown".into(),
    }
}

/// Creates a new run folder under `[output] dir` with the resolved config and `run.json`. The
/// folder appears complete or not at all (written as a hidden temporary, then renamed), so a
/// process killed while creating it leaves nothing that `--resume` would half-read.
pub fn create_run(config: &ExperimentConfig, config_file: &Path) -> Result<PathBuf> {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let name = format!("{}-{now}", config.output.name);
    // unique per process and call (threads of one process may create runs at once)
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = config.output.dir.join(format!(".tmp-{name}-{}-{call}", std::process::id()));
    std::fs::create_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    checkpoint::write_atomic(&tmp.join(RUN_CONFIG), config.to_toml().as_bytes())?;
    let from = config_file.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let info = RunInfo {
        git_commit: git_commit(from),
        command: std::env::args().collect(),
        config_file: config_file.to_path_buf(),
        created_unix_s: now,
    };
    let json = serde_json::to_vec_pretty(&info).expect("run info serialises");
    checkpoint::write_atomic(&tmp.join(RUN_INFO), &json)?;
    // the first free name: renaming onto a run (a non-empty folder) fails, also when a
    // process started in the same second took the name a moment ago
    let base = config.output.dir.join(&name);
    for k in 0.. {
        let dir = match k {
            0 => base.clone(),
            k => PathBuf::from(format!("{}-{k}", base.display())),
        };
        match std::fs::rename(&tmp, &dir) {
            Ok(()) => return Ok(dir),
            Err(_) if dir.exists() => continue,
            Err(e) => return Err(TrainError::io(&dir, e)),
        }
    }
    unreachable!("the names are unbounded")
}

/// Reads the resolved config of a run folder.
pub fn open_run(dir: &Path) -> Result<ExperimentConfig> {
    Ok(ExperimentConfig::from_file(dir.join(RUN_CONFIG))?)
}

/// The Adam optimizer of the config (L2 decay added to the gradient, value clipping).
pub fn optimizer(config: &OptimizerConfig) -> ModuleOptimizer {
    AdamConfig::new()
        .with_beta_1(config.beta1)
        .with_beta_2(config.beta2)
        .with_epsilon(config.epsilon)
        .with_weight_decay(
            (config.weight_decay > 0.0).then(|| WeightDecayConfig::new(config.weight_decay)),
        )
        .with_grad_clipping(config.grad_clip_value.map(GradientClippingConfig::Value))
        .init()
}

/// The per-step seed of dropout and sampling.
pub fn step_seed(seed: u64, stage: StageKind, step: usize) -> u64 {
    let salt = match stage {
        StageKind::Coarse => 0xC0A5_u64,
        StageKind::Fine => 0xF1E_u64,
    };
    cfi2p_data::dataset::sample_seed(seed ^ salt, Some(step as u64), 0)
}

/// The batcher of an experiment.
pub fn batcher(config: &ExperimentConfig) -> Result<Cfi2pBatcher> {
    let model = config.model_config().map_err(TrainError::Other)?;
    Ok(Cfi2pBatcher {
        grid: config.patch_grid().map_err(TrainError::Other)?,
        num_proxy: model.coarse.point.num_proxy,
        coarse: config.supervision.coarse,
    })
}

/// Opens a split of the experiment's dataset, printing what it holds (samples kept, and any
/// rejected by the screening with the reason) so that no skipped sample goes unreported.
pub fn open_split(config: &ExperimentConfig, split: Split) -> Result<Dataset> {
    let (dataset, summary) = Dataset::open(&config.data, split)?;
    eprintln!("{split:?} split: {} samples ({summary})", dataset.len());
    Ok(dataset)
}

/// Opens a split with the synthetic-frame cache ([`SampleSource`]).
pub fn open_source(config: &ExperimentConfig, split: Split) -> Result<SampleSource> {
    open_split(config, split).map(SampleSource::new)
}

/// A model the loop can train.
pub(crate) trait Trainable: Module + Sized {
    type Cfg: Config + Sync;
    const KIND: StageKind;
    /// The loss of a batch and the fine candidate count (fine only).
    fn loss(
        &self,
        batch: &TrainBatch,
        config: &ExperimentConfig,
        training: bool,
        seed: u64,
    ) -> Result<(Tensor<1>, Option<usize>)>;
    /// How the loss reduces over the batch: the shards of a data-parallel step combine the
    /// same way.
    fn reduction(config: &ExperimentConfig) -> Reduction;
    /// The model as a whole FineI2P, which registers (the coarse stage alone does not).
    fn as_fine(&self) -> Option<&FineI2P> {
        None
    }
}

impl Trainable for CoarseI2P {
    type Cfg = CoarseI2PConfig;
    const KIND: StageKind = StageKind::Coarse;
    fn loss(
        &self,
        batch: &TrainBatch,
        config: &ExperimentConfig,
        _training: bool,
        _seed: u64,
    ) -> Result<(Tensor<1>, Option<usize>)> {
        Ok((coarse_loss(self, batch, &config.supervision)?, None))
    }
    fn reduction(config: &ExperimentConfig) -> Reduction {
        config.supervision.loss.coarse_reduction
    }
}

impl Trainable for FineI2P {
    type Cfg = FineI2PConfig;
    const KIND: StageKind = StageKind::Fine;
    fn loss(
        &self,
        batch: &TrainBatch,
        config: &ExperimentConfig,
        training: bool,
        seed: u64,
    ) -> Result<(Tensor<1>, Option<usize>)> {
        let (loss, l) = fine_loss(self, batch, &config.supervision, training, seed)?;
        Ok((loss, Some(l)))
    }
    fn reduction(config: &ExperimentConfig) -> Reduction {
        config.supervision.loss.fine_reduction
    }
    fn as_fine(&self) -> Option<&FineI2P> {
        Some(self)
    }
}

/// Trains (or resumes) the coarse stage of the run in `run_dir`.
pub fn train_coarse(
    run_dir: &Path,
    backend: Backend,
    options: &TrainOptions,
) -> Result<StageOutcome> {
    let config = open_run(run_dir)?;
    let model_cfg = config.model_config().map_err(TrainError::Other)?.coarse;
    let target = Target::of(&config, backend)?;
    let host = host_device()?;
    let init = |c: &CoarseI2PConfig, device: &Device| {
        Ok(init_on_host(&host, device, config.train.seed, |d| c.init(d)))
    };
    run_stage::<CoarseI2P>(run_dir, &config, &model_cfg, &target, init, 0.0, options)
}

/// Trains (or resumes) the fine stage: the coarse stage's best checkpoint is loaded into the
/// fine model's `coarse_model` and stays frozen (no gradient reaches it).
pub fn train_fine(
    run_dir: &Path,
    backend: Backend,
    options: &TrainOptions,
) -> Result<StageOutcome> {
    let config = open_run(run_dir)?;
    let model_cfg = config.model_config().map_err(TrainError::Other)?;
    let target = Target::of(&config, backend)?;
    let host = host_device()?;
    let coarse_dir = run_dir.join(StageKind::Coarse.name());
    let ckpt = checkpoint::resolve(&coarse_dir).map_err(|_| {
        TrainError::checkpoint(&coarse_dir, "no coarse checkpoint: train the coarse stage first")
    })?;
    // each replica loads the frozen coarse network onto its own device
    let init_fine = |c: &FineI2PConfig, device: &Device| {
        let mut model = init_on_host(&host, device, config.train.seed, |d| c.init(d));
        let (coarse, _) =
            checkpoint::load_model(&ckpt, Some(&model_cfg.coarse), |c: &CoarseI2PConfig| {
                c.init(device)
            })?;
        model.coarse_model = coarse;
        Ok(model)
    };
    // the run's wall-time count continues from the coarse stage's last checkpoint
    let coarse_elapsed_s = checkpoint::read_pointer(&coarse_dir.join(LAST))
        .and_then(|p| checkpoint::load_state(&coarse_dir.join(p.dir)))
        .map_or(0.0, |s| s.elapsed_s);
    run_stage::<FineI2P>(
        run_dir,
        &config,
        &model_cfg,
        &target,
        init_fine,
        coarse_elapsed_s,
        options,
    )
}

/// Where a stage trains: the `--backend` device, or the config's device list (data-parallel,
/// [`crate::parallel`]).
pub(crate) enum Target {
    /// One device, the plain loop.
    Single(Device, Backend),
    /// One replica per device (autodiff devices), possibly only one.
    Parallel(Vec<Device>, Backend),
}

impl Target {
    /// The devices of `[train] devices`, which must be of `backend`, or `backend`'s device.
    fn of(config: &ExperimentConfig, backend: Backend) -> Result<Self> {
        let specs = config.train.device_specs().map_err(TrainError::Other)?;
        if specs.is_empty() {
            return Ok(Target::Single(backend.device()?.autodiff(), backend));
        }
        if let Some(other) = specs.iter().find(|d| d.backend != backend) {
            return Err(TrainError::Other(format!(
                "train.devices lists `{other}` but the run's backend is `{backend}` (--backend)"
            )));
        }
        if specs.len() > 1 && !backend.has_collectives() {
            return Err(TrainError::Other(format!(
                "train.devices: data-parallel training over {} devices needs Burn's collectives \
                 (all_reduce), which only the cuda backend implements (not `{backend}`)",
                specs.len()
            )));
        }
        let devices = specs
            .iter()
            .map(|d| d.device().map(|d| d.autodiff()))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok(Target::Parallel(devices, backend))
    }
}

/// The device fresh weights are drawn on: flex with autodiff, whatever the run's backend.
fn host_device() -> Result<Device> {
    Ok(Backend::Flex.device()?.autodiff())
}

/// A fresh model drawn on `host` from `seed`, then moved to `device`. Each backend has its own
/// random generator, so drawing on the run's device would start wgpu and flex from different
/// weights; drawn on the host, every backend trains the same network (and flex, where `host`
/// is the run's device, draws exactly what it drew on its own).
fn init_on_host<M: Module>(
    host: &Device,
    device: &Device,
    seed: u64,
    init: impl FnOnce(&Device) -> M,
) -> M {
    // replicas are created on their own threads: one draw at a time from the host's generator
    static HOST_DRAWS: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = HOST_DRAWS.lock().unwrap_or_else(|e| e.into_inner());
    host.seed(seed);
    let model = init(host);
    // Burn initializes parameters lazily, and moving a parameter that is not initialized yet
    // retargets its initializer to the new device (whose generator draws other weights) unless
    // a clone shares it: the clone makes every parameter initialize here, on the host, in
    // module order, and only then move (`fork`: as leaves of the new device's graph).
    let shared = model.clone();
    let model = model.fork(device);
    drop(shared);
    model
}

fn stage_config(config: &ExperimentConfig, kind: StageKind) -> (&StageConfig, &StepLrConfig) {
    match kind {
        StageKind::Coarse => (&config.train.coarse, &config.schedule.coarse),
        StageKind::Fine => (&config.train.fine, &config.schedule.fine),
    }
}

/// Loads training batches on a background thread (rayon inside), one step ahead: of each
/// batch, only `shard`'s samples (the whole batch for [`Shard::ALL`]).
pub(crate) fn prefetch(
    dataset: &SampleSource,
    data_seed: u64,
    batch_size: usize,
    steps_per_epoch: usize,
    (from, count): ((usize, usize), usize),
    shard: Shard,
    tx: mpsc::SyncSender<Result<Vec<Sample>>>,
) {
    let (mut epoch, mut b) = from;
    let mut order = epoch_order(dataset.len(), data_seed, epoch as u64);
    for _ in 0..count {
        let batch = &order[b * batch_size..(b + 1) * batch_size];
        let samples = dataset.get_many(shard.of_batch(batch), epoch as u64);
        if tx.send(samples).is_err() {
            return;
        }
        b += 1;
        if b == steps_per_epoch {
            (epoch, b) = (epoch + 1, 0);
            order = epoch_order(dataset.len(), data_seed, epoch as u64);
        }
    }
}

/// What a stage's loop reads and never changes: the config, the data, where records go.
pub(crate) struct StageRun<'a> {
    pub(crate) config: &'a ExperimentConfig,
    pub(crate) kind: StageKind,
    pub(crate) stage: &'a StageConfig,
    schedule: &'a StepLrConfig,
    backend: Backend,
    batcher: Cfi2pBatcher,
    val_set: SampleSource,
    /// The evaluation split, when the stage runs the test protocol as it trains.
    eval_set: Option<Dataset>,
    run_dir: &'a Path,
    pub(crate) stage_dir: PathBuf,
    metrics: PathBuf,
    pub(crate) steps_per_epoch: usize,
    total: usize,
    quiet: bool,
}

impl<'a> StageRun<'a> {
    /// The stage's settings and data for a train split of `train_len` samples.
    pub(crate) fn open(
        config: &'a ExperimentConfig,
        kind: StageKind,
        backend: Backend,
        run_dir: &'a Path,
        train_len: usize,
        options: &TrainOptions,
    ) -> Result<Self> {
        let (stage, schedule) = stage_config(config, kind);
        let steps_per_epoch = train_len / stage.batch_size;
        if steps_per_epoch == 0 {
            return Err(TrainError::Other(format!(
                "the train split has {train_len} samples, fewer than the {} batch size {}",
                kind.name(),
                stage.batch_size
            )));
        }
        let eval_set = match stage.eval_every_steps {
            Some(_) => Some(open_split(config, config.evaluation.split.into())?),
            None => None,
        };
        Ok(StageRun {
            config,
            kind,
            stage,
            schedule,
            backend,
            batcher: batcher(config)?,
            val_set: open_source(config, Split::Val)?,
            eval_set,
            run_dir,
            stage_dir: run_dir.join(kind.name()),
            metrics: run_dir.join(METRICS),
            steps_per_epoch,
            total: (stage.epochs * steps_per_epoch).min(stage.max_steps.unwrap_or(usize::MAX)),
            quiet: options.quiet,
        })
    }

    /// The loop state of the stage's last checkpoint and its folder, or a fresh state (`None`).
    pub(crate) fn start_state(&self, start_elapsed_s: f64) -> Result<(LoopState, Option<PathBuf>)> {
        let last = self.stage_dir.join(LAST);
        let seed = self.config.train.seed;
        if !last.is_file() {
            let state = LoopState {
                stage: self.kind.name().into(),
                step: 0,
                epoch: 0,
                batch_in_epoch: 0,
                seed,
                best_val: None,
                val_loss: None,
                elapsed_s: start_elapsed_s,
                nonfinite_in_a_row: 0,
            };
            return Ok((state, None));
        }
        let dir = self.stage_dir.join(checkpoint::read_pointer(&last)?.dir);
        let state = checkpoint::load_state(&dir)?;
        if state.seed != seed || state.stage != self.kind.name() {
            return Err(TrainError::checkpoint(&last, "loop state of another stage or seed"));
        }
        Ok((state, Some(dir)))
    }

    /// A replica on `device`: the model and optimizer of checkpoint `from`, or fresh ones.
    pub(crate) fn load_replica<M: Trainable>(
        &self,
        model_cfg: &M::Cfg,
        init: &impl Fn(&M::Cfg, &Device) -> Result<M>,
        from: Option<&Path>,
        device: &Device,
    ) -> Result<(M, ModuleOptimizer)> {
        let Some(dir) = from else {
            return Ok((init(model_cfg, device)?, optimizer(&self.config.optimizer)));
        };
        // only the structure: every weight, the frozen coarse network's too, is the
        // checkpoint's (whose architecture `load_model` checks is `model_cfg`)
        let structure = init(model_cfg, device)?;
        let (model, _) = checkpoint::load_model(dir, Some(model_cfg), |_: &M::Cfg| structure)?;
        let (optim, _) = checkpoint::load_training_state(dir, optimizer(&self.config.optimizer))?;
        Ok((model, optim))
    }

    /// Logs and records a validation (`(mean loss, batches without candidates)`) and returns
    /// whether this model is the new best (always, with `best = "last"`).
    fn validation_point(
        &self,
        (val, empty): (Option<f32>, usize),
        state: &mut LoopState,
        outcome: &mut StageOutcome,
        epoch: usize,
        progress: &Progress,
    ) -> Result<bool> {
        if !self.quiet {
            progress.println(&format!(
                "{} step {} validation loss {}",
                self.kind.name(),
                state.step,
                format_loss(val)
            ));
        }
        self.record(state, epoch, Line::Val { loss: val, empty })?;
        outcome.val_losses.push((state.step, val));
        state.val_loss = val;
        let better = match (self.stage.best, val, state.best_val) {
            (BestCheckpoint::Last, _, _) => true,
            (_, Some(v), Some((_, b))) => v < b,
            (_, Some(_), None) => true,
            (_, None, _) => false,
        };
        if better {
            state.best_val = val.map(|v| (state.step, v));
        }
        if state.step > 0 {
            // one point is not a curve
            plot_losses(&self.metrics, &self.run_dir.join(LOSS_PNG))?;
        }
        Ok(better)
    }

    /// The forward half of a training step on `device`: the batch's loss (a graph to
    /// backpropagate) and what a skipped step reports. `rank` picks the replica's seed
    /// ([`crate::parallel::rank_seed`]; rank 0's is the plain loop's).
    pub(crate) fn forward_loss<M: Trainable>(
        &self,
        model: &M,
        samples: Vec<Sample>,
        state: &LoopState,
        (device, rank): (&Device, usize),
    ) -> Result<StepLoss> {
        let names: Vec<String> = samples.iter().map(sample_name).collect();
        let inputs = non_finite_input(&samples);
        let batch = self.batcher.try_batch(samples, device)?;
        let seed = rank_seed(step_seed(self.config.train.seed, self.kind, state.step), rank);
        device.seed(seed);
        let (loss, candidates) = model.loss(&batch, self.config, true, seed)?;
        let value = readback::scalar(loss.clone());
        Ok(StepLoss { loss, value, candidates, names, inputs })
    }

    /// The run's backend.
    pub(crate) fn backend(&self) -> Backend {
        self.backend
    }

    /// The learning rate of a step.
    pub(crate) fn lr(&self, state: &LoopState) -> f64 {
        self.schedule.lr_at(state.epoch)
    }

    /// One optimizer step on a batch. A step whose loss or gradients are not finite changes
    /// nothing: the model comes back as it was, BatchNorm statistics included, and the
    /// optimiser is not stepped.
    fn train_step<M: Trainable>(
        &self,
        model: M,
        optim: &mut ModuleOptimizer,
        state: &LoopState,
        samples: Vec<Sample>,
        device: &Device,
    ) -> Result<(M, Step)> {
        // the forward updates the BatchNorm running statistics in place (shared by clones);
        // `valid()` copies them, and is otherwise only new handles on the same tensors
        let before = model.valid();
        let step = self.forward_loss(&model, samples, state, (device, 0))?;
        if !step.value.is_finite() {
            let what = step.skipped(format!("loss {}", step.value));
            return Ok((before.train(), what));
        }
        let grads = GradientsParams::from_grads(step.loss.backward(), &model);
        let bad = non_finite_gradients(&model, &grads);
        if !bad.is_empty() {
            let what = format!("gradient of {} (loss {})", list_head(&bad, 3), step.value);
            return Ok((before.train(), step.skipped(what)));
        }
        let (loss, candidates, lr) = (step.value, step.candidates, self.lr(state));
        Ok((optim.step(lr, model, grads), Step::Done { loss, candidates, lr }))
    }

    /// `shard`'s part of the validation: its batches' loss sum and count, and for the fine
    /// stage how many had no candidates. [`ValPart::mean`] of the parts' sum is the mean over
    /// all batches.
    pub(crate) fn validate<M: Trainable>(
        &self,
        model: &M,
        device: &Device,
        shard: Shard,
    ) -> Result<ValPart> {
        let eval = model.valid();
        let inner = device.clone().inner();
        let bs = self.stage.val_batch_size;
        let n = self.val_set.len();
        let mut batches = match self.kind {
            StageKind::Coarse => n.div_ceil(bs),
            // the reference's fine validation drops the last batch
            StageKind::Fine => n / bs,
        };
        batches = batches.min(self.stage.val_max_batches.unwrap_or(usize::MAX));
        let (mut sum, mut used, mut empty) = (0f64, 0usize, 0usize);
        for v in (0..batches).filter(|&v| shard.owns_val_batch(v)) {
            let indices: Vec<usize> = (v * bs..((v + 1) * bs).min(n)).collect();
            let samples = self.val_set.get_many(&indices, 0)?;
            let batch = self.batcher.try_batch(samples, &inner)?;
            let seed = step_seed(self.config.train.seed, self.kind, v);
            let (loss, l) = eval.loss(&batch, self.config, false, seed)?;
            if l == Some(0) {
                empty += 1;
                continue;
            }
            sum += readback::scalar(loss) as f64;
            used += 1;
        }
        Ok(ValPart { sum, used, empty })
    }

    /// Appends one line to `metrics.jsonl`.
    fn record(&self, state: &LoopState, epoch: usize, line: Line) -> Result<()> {
        let (kind, loss, lr, samples_per_s, candidates, note, host_reads) = match line {
            Line::Train { loss, lr, samples_per_s, candidates, host_reads } => {
                let speed = Some(samples_per_s);
                ("train", Some(loss), Some(lr), speed, candidates, None, Some(host_reads))
            }
            Line::Val { loss, empty } => {
                let empty = (self.kind == StageKind::Fine).then_some(empty);
                ("val", loss, None, None, empty, None, None)
            }
            Line::NonFinite { what } => ("nonfinite", None, None, None, None, Some(what), None),
        };
        append_jsonl(
            &self.metrics,
            &MetricRecord {
                stage: self.kind.name().into(),
                step: state.step,
                epoch,
                kind: kind.into(),
                loss,
                lr,
                samples_per_s,
                candidates,
                note,
                host_reads,
            },
        )
    }

    /// Saves the model, optimizer and loop state, moving `last` (and `best` when asked).
    pub(crate) fn checkpoint<M: Trainable>(
        &self,
        model: &M,
        model_cfg: &M::Cfg,
        optim: &ModuleOptimizer,
        state: &LoopState,
        best: bool,
    ) -> Result<()> {
        let pointers: &[&str] = if best { &[LAST, BEST] } else { &[LAST] };
        checkpoint::save(&self.stage_dir, &model.valid(), model_cfg, optim, state, pointers)
            .map(|_| ())
    }

    /// Runs the test protocol on the model (when this stage evaluates as it trains) and appends
    /// it to `registration.jsonl` and `registration.png`.
    pub(crate) fn evaluate_registration<M: Trainable>(
        &self,
        model: &M,
        state: &LoopState,
        device: &Device,
    ) -> Result<()> {
        let (Some(dataset), Some(fine)) = (&self.eval_set, model.as_fine()) else {
            return Ok(());
        };
        let evaluation = &self.config.evaluation;
        let run = EvalRun {
            dataset,
            n: dataset.len().min(evaluation.max_pairs.unwrap_or(usize::MAX)),
            ransac: evaluation.ransac(),
            backend: self.backend,
            quiet: true,
            keep_matches: false,
        };
        let inner = device.clone().inner();
        let (summary, _) = evaluate_model(&fine.valid(), self.config, &run, &inner)?;
        let (m, b) = (&summary.metrics, &summary.baselines);
        let record = RegistrationRecord {
            stage: self.kind.name().into(),
            step: state.step,
            elapsed_s: state.elapsed_s,
            n_pairs: m.pose.n_pairs,
            registration_recall: m.pose.registration_recall,
            inlier_ratios: m.inliers.iter().map(|i| (i.tau_d_px, i.mean_inlier_ratio)).collect(),
            median_rte_m: m.pose.median_rte_m,
            median_rre_deg: m.pose.median_rre_deg,
            no_motion_rr: b.no_motion.registration_recall,
            no_motion_median_rte_m: b.no_motion.median_rte_m,
            no_motion_median_rre_deg: b.no_motion.median_rre_deg,
            oracle_rr: b.oracle.registration_recall,
        };
        let path = self.run_dir.join(REGISTRATION);
        append_registration(&path, &record)?;
        plot_registration(&path, &self.run_dir.join(REGISTRATION_PNG))
    }
}

/// The forward half of a training step.
pub(crate) struct StepLoss {
    /// The loss, with its graph.
    pub(crate) loss: Tensor<1>,
    /// Its value.
    pub(crate) value: f32,
    /// The fine stage's candidates.
    pub(crate) candidates: Option<usize>,
    /// The batch's samples, named.
    pub(crate) names: Vec<String>,
    /// Its first non-finite input, if any.
    inputs: Option<String>,
}

impl StepLoss {
    /// What a skipped step reports: `what` went non-finite, in these samples.
    pub(crate) fn skip_message(&self, what: String) -> String {
        let inputs = self.inputs.as_ref().map(|i| format!("; non-finite input: {i}"));
        format!("{what} in samples {}{}", self.names.join(", "), inputs.unwrap_or_default())
    }

    /// The skipped step: `what` went non-finite, in these samples.
    pub(crate) fn skipped(&self, what: String) -> Step {
        Step::Skipped { what: self.skip_message(what) }
    }
}

/// What a training step did.
pub(crate) enum Step {
    /// The optimiser stepped.
    Done { loss: f32, candidates: Option<usize>, lr: f64 },
    /// Nothing changed: `what` went non-finite.
    Skipped { what: String },
}

/// A line of `metrics.jsonl`.
enum Line {
    Train { loss: f32, lr: f64, samples_per_s: f64, candidates: Option<usize>, host_reads: u64 },
    Val { loss: Option<f32>, empty: usize },
    NonFinite { what: String },
}

/// The first `n` names and how many more.
pub(crate) fn list_head(names: &[String], n: usize) -> String {
    let head = names[..names.len().min(n)].join(", ");
    match names.len().saturating_sub(n) {
        0 => head,
        more => format!("{head} and {more} more"),
    }
}

/// What runs the model for the stage loop: one device ([`Single`]) or a replica per device
/// ([`crate::parallel::Parallel`]). The loop itself (records, progress, schedule of
/// validation, evaluation and checkpoints) is the same for both.
pub(crate) trait Executor {
    /// One training step on the next batch (drawn by the executor's own loaders), with the
    /// device → host reads it made; `inject_nan` is the fault injection of [`TrainOptions`].
    fn step(&mut self, state: &LoopState, inject_nan: bool) -> Result<(Step, u64)>;
    /// The validation of the model at `step`: mean loss and batches without candidates.
    fn validate(&mut self, step: usize) -> Result<(Option<f32>, usize)>;
    /// The test protocol, when the stage runs it as it trains.
    fn evaluate(&mut self, state: &LoopState) -> Result<()>;
    /// Writes a checkpoint (once, whatever the number of replicas).
    fn checkpoint(&mut self, state: &LoopState, best: bool) -> Result<()>;
}

/// The plain loop's executor: one model on one device, the whole batch.
struct Single<'a, M: Trainable> {
    run: &'a StageRun<'a>,
    model_cfg: &'a M::Cfg,
    device: Device,
    /// `None` only while a step holds it.
    model: Option<M>,
    optim: ModuleOptimizer,
    batches: mpsc::Receiver<Result<Vec<Sample>>>,
}

impl<M: Trainable> Single<'_, M> {
    fn model(&self) -> &M {
        self.model.as_ref().expect("the model is back after each step")
    }
}

impl<M: Trainable> Executor for Single<'_, M> {
    fn step(&mut self, state: &LoopState, inject_nan: bool) -> Result<(Step, u64)> {
        let mut samples = receive(&self.batches)?;
        if inject_nan {
            samples[0].img[0] = f32::NAN;
        }
        let model = self.model.take().expect("the model is back after each step");
        let (result, reads) = readback::counted(|| {
            self.run.train_step(model, &mut self.optim, state, samples, &self.device)
        });
        let (model, step) = result?;
        self.model = Some(model);
        Ok((step, reads.reads))
    }

    fn validate(&mut self, _step: usize) -> Result<(Option<f32>, usize)> {
        Ok(self.run.validate(self.model(), &self.device, Shard::ALL)?.mean())
    }

    fn evaluate(&mut self, state: &LoopState) -> Result<()> {
        self.run.evaluate_registration(self.model(), state, &self.device)
    }

    fn checkpoint(&mut self, state: &LoopState, best: bool) -> Result<()> {
        self.run.checkpoint(self.model(), self.model_cfg, &self.optim, state, best)
    }
}

/// The next batch of a loader thread.
pub(crate) fn receive(rx: &mpsc::Receiver<Result<Vec<Sample>>>) -> Result<Vec<Sample>> {
    rx.recv().map_err(|_| TrainError::Other("the data loader stopped".into()))?
}

/// Trains a stage, or resumes it from its last checkpoint: train → validate → evaluate →
/// checkpoint, with the test protocol at each evaluation step when `eval_every_steps` is set.
fn run_stage<M: Trainable>(
    run_dir: &Path,
    config: &ExperimentConfig,
    model_cfg: &M::Cfg,
    target: &Target,
    init: impl Fn(&M::Cfg, &Device) -> Result<M> + Sync,
    start_elapsed_s: f64,
    options: &TrainOptions,
) -> Result<StageOutcome> {
    let kind = M::KIND;
    let backend = match target {
        Target::Single(_, b) | Target::Parallel(_, b) => *b,
    };
    let train_set = open_source(config, Split::Train)?;
    let run = StageRun::open(config, kind, backend, run_dir, train_set.len(), options)?;
    let (state, from) = run.start_state(start_elapsed_s)?;
    let remaining = run.total.saturating_sub(state.step);
    let plan = ((state.epoch, state.batch_in_epoch), remaining);
    std::thread::scope(|scope| -> Result<StageOutcome> {
        let (run, train_set, init) = (&run, &train_set, &init);
        match target {
            Target::Single(device, _) => {
                let (model, optim) = run.load_replica(model_cfg, init, from.as_deref(), device)?;
                // the receiver lives in this closure, so an early return unblocks the loader
                let (tx, batches) = mpsc::sync_channel(1);
                let (seed, batch_size) = (config.data.seed, run.stage.batch_size);
                let steps = run.steps_per_epoch;
                scope.spawn(move || {
                    prefetch(train_set, seed, batch_size, steps, plan, Shard::ALL, tx)
                });
                let device = device.clone();
                let model = Some(model);
                let exec = Single { run, model_cfg, device, model, optim, batches };
                drive(run, exec, state, from.is_none(), options)
            }
            Target::Parallel(devices, _) => {
                let from = from.as_deref();
                let replica =
                    move |device: &Device| run.load_replica(model_cfg, init, from, device);
                let exec =
                    Parallel::start(scope, run, train_set, devices, replica, model_cfg, plan)?;
                drive(run, exec, state, from.is_none(), options)
            }
        }
    })
}

/// The stage loop on an executor, from `state` (`fresh`: step 0, validated and checkpointed
/// before the first step).
fn drive(
    run: &StageRun<'_>,
    mut exec: impl Executor,
    mut state: LoopState,
    fresh: bool,
    options: &TrainOptions,
) -> Result<StageOutcome> {
    let (kind, stage, config) = (run.kind, run.stage, run.config);
    let mut outcome = StageOutcome {
        train_losses: Vec::new(),
        val_losses: Vec::new(),
        skipped_steps: Vec::new(),
        best: state.best_val,
        steps_done: state.step,
        total_steps: run.total,
        best_checkpoint: None,
    };
    let progress =
        Progress::new(kind.name(), state.step, run.total, state.epoch, stage.epochs, run.quiet);
    // the wall-time count continues from the checkpoint: the time since it is lost with a kill
    let (segment, base_elapsed) = (Instant::now(), state.elapsed_s);
    let clock =
        |state: &mut LoopState| state.elapsed_s = base_elapsed + segment.elapsed().as_secs_f64();

    if fresh {
        let val = exec.validate(state.step)?;
        run.validation_point(val, &mut state, &mut outcome, 0, &progress)?;
        clock(&mut state);
        exec.evaluate(&state)?;
        clock(&mut state);
        exec.checkpoint(&state, true)?;
    }

    let mut tick = Instant::now();
    while state.step < run.total {
        if options.stop_after_step.is_some_and(|s| state.step >= s) {
            break;
        }
        // 1. train
        let (step, host_reads) = exec.step(&state, options.nan_at_steps.contains(&state.step))?;
        let step_index = state.step;
        let epoch = advance(&mut state, run.steps_per_epoch);
        match step {
            Step::Done { loss, candidates, lr } => {
                state.nonfinite_in_a_row = 0;
                let elapsed = tick.elapsed().as_secs_f64().max(1e-9);
                let samples_per_s = stage.batch_size as f64 / elapsed;
                outcome.train_losses.push((state.step, loss));
                progress.step(state.step, epoch, loss, lr, samples_per_s);
                let line = Line::Train { loss, lr, samples_per_s, candidates, host_reads };
                run.record(&state, epoch, line)?;
            }
            Step::Skipped { what } => {
                state.nonfinite_in_a_row += 1;
                let message =
                    format!("{} step {step_index} skipped: non-finite {what}", kind.name());
                if !run.quiet {
                    progress.println(&message);
                }
                run.record(&state, epoch, Line::NonFinite { what: what.clone() })?;
                outcome.skipped_steps.push((step_index, what.clone()));
                if state.nonfinite_in_a_row >= config.train.max_nonfinite_in_a_row {
                    return Err(TrainError::NonFinite {
                        stage: kind.name(),
                        count: state.nonfinite_in_a_row,
                        step: step_index,
                        what,
                        checkpoint: run.stage_dir.join(LAST),
                    });
                }
            }
        }
        tick = Instant::now();

        // 2. validate
        let at_end = state.step == run.total;
        let step = state.step;
        let every = |k: Option<usize>| k.is_some_and(|k| step.is_multiple_of(k));
        let validate_now = every(Some(stage.val_every_steps)) || at_end;
        let better = if validate_now {
            let val = exec.validate(step)?;
            run.validation_point(val, &mut state, &mut outcome, epoch, &progress)?
        } else {
            false
        };
        // 3. evaluate registration
        if every(stage.eval_every_steps) || at_end {
            clock(&mut state);
            exec.evaluate(&state)?;
        }
        // 4. checkpoint
        if validate_now || every(stage.checkpoint_every_steps) {
            if !validate_now {
                state.val_loss = None;
            }
            clock(&mut state);
            exec.checkpoint(&state, better)?;
        }
    }
    progress.finish();
    outcome.best = state.best_val;
    outcome.steps_done = state.step;
    outcome.best_checkpoint = checkpoint::resolve(&run.stage_dir).ok();
    Ok(outcome)
}

/// Counts a finished step in `state` and returns the epoch it belonged to.
fn advance(state: &mut LoopState, steps_per_epoch: usize) -> usize {
    let epoch = state.epoch;
    state.step += 1;
    state.batch_in_epoch += 1;
    if state.batch_in_epoch == steps_per_epoch {
        state.epoch += 1;
        state.batch_in_epoch = 0;
    }
    epoch
}

/// A validation loss for the log: `none` when no batch had candidates to score.
fn format_loss(loss: Option<f32>) -> String {
    loss.map_or_else(|| "none (no scored batch)".to_string(), |l| format!("{l:.4}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_started_together_get_distinct_complete_folders() {
        let file = cfi2p_testkit::workspace_root().join("configs/test-tiny.toml");
        let mut config = ExperimentConfig::from_file(&file).unwrap();
        config.output.dir = std::env::temp_dir().join(format!("cfi2p-runs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&config.output.dir);
        // four at once: they mostly share the second, so the rename race is met
        let dirs: Vec<PathBuf> = std::thread::scope(|s| {
            let handles: Vec<_> =
                (0..4).map(|_| s.spawn(|| create_run(&config, &file).unwrap())).collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let mut unique = dirs.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), 4, "{dirs:?}");
        for dir in &dirs {
            assert_eq!(open_run(dir).unwrap(), config);
            assert!(dir.join(RUN_INFO).is_file());
        }
        // nothing half-made is left beside them
        let entries = std::fs::read_dir(&config.output.dir).unwrap().count();
        assert_eq!(entries, 4);
        std::fs::remove_dir_all(&config.output.dir).ok();
        // a run that takes the name first (here: made before, for this second and the next)
        // is never overwritten
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap();
        for s in [now.as_secs(), now.as_secs() + 1] {
            let taken = config.output.dir.join(format!("test-tiny-{s}"));
            std::fs::create_dir_all(&taken).unwrap();
            std::fs::write(taken.join("mine"), b"keep").unwrap();
        }
        let dir = create_run(&config, &file).unwrap();
        assert!(dir.file_name().unwrap().to_string_lossy().ends_with("-1"), "{}", dir.display());
        assert!(open_run(&dir).is_ok());
        std::fs::remove_dir_all(&config.output.dir).ok();
    }
}
