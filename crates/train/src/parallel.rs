//! Data-parallel training on Burn's collectives (`[train] devices = ["cuda:0", "cuda:1"]`).
//!
//! - **Replicas.** One thread per device holds its own replica and optimizer. Fresh replicas
//!   are drawn on the host from the seed (the same weights on every device); resumed ones all
//!   load the same checkpoint.
//! - **Shards.** Every replica has its own loader thread, which reads only its [`Shard`] of
//!   each batch: a contiguous block of `B / W` samples of the epoch order. Every rank computes
//!   that order from `(data.seed, epoch)` alone, so no sample is read twice or sent between
//!   threads.
//! - **Gradients.** They are averaged with Burn's `all_reduce` (`ReduceOperation::Mean`; `Sum`
//!   for a loss that sums over the batch, `[supervision.loss]`) before the optimiser step, in
//!   module order on every rank, so every replica applies the same step. The reduced gradients
//!   are identical on every rank, so the non-finite check after the reduction agrees
//!   everywhere. A parameter that one replica's shard gives no gradient is reduced with zeros
//!   there: the step is that of the mean of the shards' losses.
//!   Ranks agree on which parameters to reduce (their ids) through the host before reducing.
//! - **Lockstep.** The loop thread drives the replicas step by step. Only scalars (losses,
//!   counts, sample names) and parameter ids go through the host. A non-finite loss on any
//!   shard skips the step on all of them before any collective starts.
//! - **BatchNorm.** In training, each replica normalises with its own shard's batch
//!   statistics, as PyTorch DDP does by default, and updates its own running statistics. At
//!   every validation and checkpoint, the running statistics are averaged across replicas with
//!   `all_reduce`, so every replica validates the same network. The checkpoint therefore
//!   holds what each replica holds, and resume replays the run exactly.
//! - **Validation and metrics.** Rank `r` validates the batches `v` with `v mod W = r`. The
//!   loop adds the parts ([`ValPart`]). A step's loss is the mean of the shards' losses (equal
//!   shards; their sum for a summed loss), the fine candidates their sum, the host reads their
//!   sum. The coarse loss averages over samples, so its mean of shards is the batch's loss; the
//!   fine loss averages over the candidates pooled across the batch, so with shards of unequal
//!   candidate counts the mean of shards weighs each shard's candidates a little differently.
//! - **Checkpoints and evaluation.** Rank 0 alone writes checkpoints, and runs the test
//!   protocol when the stage has one.
//! - **Backends.** Collectives exist only for CubeCL's CUDA runtime (NCCL). With one device,
//!   every backend runs this path, which reduces nothing then, except on cuda, where the
//!   single-rank reduction still runs (the device check compares that with the plain loop).

use std::collections::HashSet;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, mpsc};
use std::thread::Scope;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::distributed::{ReduceOperation, all_reduce};
use cfi2p_kernels::readback;
use cfi2p_model::backend::panic_message;

use crate::checkpoint::LoopState;
use crate::error::{Result, TrainError};
use crate::finite::non_finite_gradients;
use crate::source::SampleSource;
use crate::trainer::{Executor, StageRun, Step, StepLoss, Trainable, list_head, prefetch, receive};
use cfi2p_data::Sample;
use cfi2p_supervision::Reduction;

/// Which part of every batch, and which validation batches, a replica owns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// This replica's index.
    pub rank: usize,
    /// How many replicas.
    pub world: usize,
}

impl Shard {
    /// The only replica: the whole batch.
    pub const ALL: Shard = Shard { rank: 0, world: 1 };

    /// This shard's contiguous block of a batch (the config makes every stage's batch size a
    /// multiple of the device count).
    pub fn of_batch<'a, T>(&self, batch: &'a [T]) -> &'a [T] {
        assert!(
            batch.len().is_multiple_of(self.world),
            "a batch of {} does not split into {} shards",
            batch.len(),
            self.world
        );
        let n = batch.len() / self.world;
        &batch[self.rank * n..(self.rank + 1) * n]
    }

    /// Whether validation batch `v` is this replica's.
    pub fn owns_val_batch(&self, v: usize) -> bool {
        v % self.world == self.rank
    }

    /// Whether this replica writes the checkpoints (one replica does).
    pub fn writes_checkpoints(&self) -> bool {
        self.rank == 0
    }
}

/// One replica's part of a validation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ValPart {
    /// Sum of its batches' mean losses.
    pub sum: f64,
    /// Batches scored.
    pub used: usize,
    /// Fine batches without candidates (not scored).
    pub empty: usize,
}

impl ValPart {
    /// The parts of all replicas as one.
    pub fn merge(parts: impl IntoIterator<Item = ValPart>) -> ValPart {
        parts.into_iter().fold(ValPart::default(), |a, p| ValPart {
            sum: a.sum + p.sum,
            used: a.used + p.used,
            empty: a.empty + p.empty,
        })
    }

    /// The mean loss over the scored batches (`None` when none was) and the empty batches.
    pub fn mean(self) -> (Option<f32>, usize) {
        ((self.used > 0).then(|| (self.sum / self.used as f64) as f32), self.empty)
    }
}

/// The loss of a batch from its equal shards' losses, as the loss reduces over a batch: their
/// mean, or their sum.
pub fn combine_shards(losses: &[f32], reduction: Reduction) -> f32 {
    let sum = losses.iter().map(|&l| l as f64).sum::<f64>();
    match reduction {
        Reduction::Mean => (sum / losses.len() as f64) as f32,
        Reduction::Sum => sum as f32,
    }
}

/// The collective that combines the shards' gradients like [`combine_shards`] their losses.
pub fn reduce_operation(reduction: Reduction) -> ReduceOperation {
    match reduction {
        Reduction::Mean => ReduceOperation::Mean,
        Reduction::Sum => ReduceOperation::Sum,
    }
}

/// Replica `rank`'s seed of a step (dropout, the fine sampling's fills): rank 0 keeps the
/// plain loop's, the others draw their own, as separate processes would.
pub fn rank_seed(seed: u64, rank: usize) -> u64 {
    match rank {
        0 => seed,
        r => cfi2p_data::dataset::sample_seed(seed, Some(r as u64), 1),
    }
}

/// `t` reduced over `devices` (non-autodiff devices) with Burn's `all_reduce`, back on the
/// autodiff side when it came from there.
fn reduce_over<const D: usize>(t: Tensor<D>, op: ReduceOperation, devices: &[Device]) -> Tensor<D> {
    let autodiff = t.is_autodiff();
    let reduced = all_reduce(t.inner(), op, devices.to_vec()).resolve();
    if autodiff { reduced.autodiff() } else { reduced }
}

/// Reduces the gradients of `ids` across the replicas (`op`: mean or sum), in module order. A
/// parameter of `ids` this replica has no gradient for takes part with zeros.
pub fn all_reduce_gradients<M: Module>(
    model: &M,
    grads: GradientsParams,
    ids: &HashSet<ParamId>,
    (op, devices): (ReduceOperation, &[Device]),
    device: &Device,
) -> GradientsParams {
    struct Reduce<'a> {
        grads: GradientsParams,
        out: GradientsParams,
        ids: &'a HashSet<ParamId>,
        op: ReduceOperation,
        devices: &'a [Device],
        device: Device,
    }
    impl ModuleVisitor for Reduce<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if !self.ids.contains(&param.id) {
                return;
            }
            let grad = self.grads.remove::<D>(param.id);
            let grad = grad.unwrap_or_else(|| Tensor::zeros(param.val().shape(), &self.device));
            self.out.register(param.id, reduce_over(grad, self.op, self.devices));
        }
    }
    let device = device.clone().inner();
    let out = GradientsParams::new();
    let mut reduce = Reduce { grads, out, ids, op, devices, device };
    model.visit(&mut reduce);
    reduce.out
}

/// The ids of the parameters that have a gradient, in module order.
pub fn gradient_ids<M: Module>(model: &M, grads: &GradientsParams) -> Vec<ParamId> {
    struct Ids<'a> {
        grads: &'a GradientsParams,
        ids: Vec<ParamId>,
    }
    impl ModuleVisitor for Ids<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.grads.get::<D>(param.id).is_some() {
                self.ids.push(param.id);
            }
        }
    }
    let mut visitor = Ids { grads, ids: Vec::new() };
    model.visit(&mut visitor);
    visitor.ids
}

/// `model` with every BatchNorm's running mean and variance averaged across the replicas.
pub fn sync_running_stats<M: Module>(model: M, devices: &[Device]) -> M {
    struct Sync<'a> {
        path: Vec<(String, String)>,
        devices: &'a [Device],
    }
    impl ModuleMapper for Sync<'_> {
        fn enter_module(&mut self, name: &str, container_type: &str) {
            self.path.push((name.to_string(), container_type.to_string()));
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let running = self.path.last().is_some_and(|(name, container)| {
                container == "Struct:BatchNorm" && (name == "running_mean" || name == "running_var")
            });
            if !running {
                return param;
            }
            let (id, value, mapper) = param.consume();
            let mean = reduce_over(value, ReduceOperation::Mean, self.devices);
            Param::from_mapped_value(id, mean, mapper)
        }
    }
    model.map(&mut Sync { path: Vec::new(), devices })
}

/// What the loop thread asks a replica.
enum Command {
    /// Draw the shard of the next batch and compute its loss.
    Step { state: LoopState, inject_nan: bool },
    /// Every shard's loss is finite (`true`: backpropagate) or one is not (roll back).
    Proceed(bool),
    /// Reduce the gradients of these parameters and step.
    Reduce(Arc<HashSet<ParamId>>),
    /// Validate this replica's batches at this step.
    Validate { step: usize },
    /// Run the test protocol (rank 0).
    Evaluate(LoopState),
    /// Checkpoint (rank 0 writes; every rank takes part in the statistics' reduction).
    Checkpoint { state: LoopState, best: bool },
}

/// A replica's answer.
enum Reply {
    /// Created or loaded; a command done.
    Done,
    /// The shard's loss, its samples, and the skip message when the loss is not finite.
    Loss { value: f32, candidates: Option<usize>, names: Vec<String>, skipped: Option<String> },
    /// The parameters the shard gave a gradient.
    Grads(Vec<ParamId>),
    /// The step ended: stepped, or rolled back (`bad`: the non-finite reduced gradients), with
    /// the replica's host reads of the step.
    Stepped { bad: Vec<String>, reads: u64 },
    /// The replica's part of a validation.
    Validated(ValPart),
}

/// The replicas, driven from the loop thread.
pub(crate) struct Parallel<'a> {
    run: &'a StageRun<'a>,
    reduction: Reduction,
    commands: Vec<mpsc::Sender<Command>>,
    replies: mpsc::Receiver<(usize, Result<Reply>)>,
}

impl<'a> Parallel<'a> {
    /// Starts one replica thread (and its loader) per device and waits until each has its
    /// model. `replica` creates or loads a replica on a device; `plan` is the loader's
    /// `((epoch, batch) to start at, steps)`.
    pub(crate) fn start<'scope, M: Trainable>(
        scope: &'scope Scope<'scope, 'a>,
        run: &'a StageRun<'a>,
        train_set: &'a SampleSource,
        devices: &'a [Device],
        replica: impl Fn(&Device) -> Result<(M, ModuleOptimizer)> + Send + Sync + 'a,
        model_cfg: &'a M::Cfg,
        plan: ((usize, usize), usize),
    ) -> Result<Parallel<'a>> {
        let world = devices.len();
        // one device of a backend without collectives: nothing to reduce
        let collective = world > 1 || run.backend().has_collectives();
        let inner: Arc<Vec<Device>> = Arc::new(devices.iter().map(|d| d.clone().inner()).collect());
        let replica = Arc::new(replica);
        let (reply_tx, replies) = mpsc::channel();
        let mut commands = Vec::with_capacity(world);
        for (rank, device) in devices.iter().enumerate() {
            let (tx, rx) = mpsc::channel();
            commands.push(tx);
            let (reply_tx, inner, replica) =
                (reply_tx.clone(), Arc::clone(&inner), Arc::clone(&replica));
            let shard = Shard { rank, world };
            scope.spawn(move || {
                // the loader of this shard only; its receiver lives in this thread, so the
                // loader stops when the replica does
                let (batch_tx, batches) = mpsc::sync_channel(1);
                let (seed, batch_size, steps) =
                    (run.config.data.seed, run.stage.batch_size, run.steps_per_epoch);
                std::thread::scope(|loader| {
                    // dropped when this closure returns, before the scope waits for the loader
                    let batches = batches;
                    loader.spawn(move || {
                        prefetch(train_set, seed, batch_size, steps, plan, shard, batch_tx)
                    });
                    // a panic (a runtime's, in a collective) is this rank's error, not a hang
                    // of the loop thread waiting for its reply
                    let outcome = catch_unwind(AssertUnwindSafe(|| {
                        let (model, optim) = match replica(device) {
                            Ok(r) => r,
                            Err(e) => return reply_tx.send((rank, Err(e))).map_err(|_| ()),
                        };
                        reply_tx.send((rank, Ok(Reply::Done))).map_err(|_| ())?;
                        let mut replica = Replica {
                            run,
                            model_cfg,
                            shard,
                            device: device.clone(),
                            devices: collective.then_some(&inner[..]),
                            model: Some(model),
                            optim,
                            pending: None,
                            synced_step: None,
                        };
                        while let Ok(command) = rx.recv() {
                            let reply = replica.serve(command, &batches);
                            reply_tx.send((rank, reply)).map_err(|_| ())?;
                        }
                        Ok(())
                    }));
                    if let Err(panic) = outcome {
                        let what = panic_message(panic.as_ref(), "a panic");
                        let error =
                            TrainError::Other(format!("replica {rank} ({device:?}): {what}"));
                        let _ = reply_tx.send((rank, Err(error)));
                    }
                });
            });
        }
        let reduction = M::reduction(run.config);
        let parallel = Parallel { run, reduction, commands, replies };
        parallel.collect()?;
        Ok(parallel)
    }

    /// Sends `command` to every replica.
    fn broadcast(&self, command: impl Fn() -> Command) -> Result<()> {
        for tx in &self.commands {
            tx.send(command()).map_err(|_| stopped())?;
        }
        Ok(())
    }

    /// One reply of every replica, in rank order, or the first error as soon as it comes (a
    /// rank that failed never joins the next collective, so waiting for the others is moot).
    fn collect(&self) -> Result<Vec<Reply>> {
        let mut replies: Vec<Option<Reply>> = (0..self.commands.len()).map(|_| None).collect();
        for _ in 0..self.commands.len() {
            let (rank, reply) = self.replies.recv().map_err(|_| stopped())?;
            replies[rank] = Some(reply?);
        }
        Ok(replies.into_iter().map(|r| r.expect("one reply per rank")).collect())
    }

    /// Sends `command` to all and collects the replies.
    fn all(&self, command: impl Fn() -> Command) -> Result<Vec<Reply>> {
        self.broadcast(command)?;
        self.collect()
    }
}

fn stopped() -> TrainError {
    TrainError::Other("a replica thread stopped".into())
}

fn unexpected() -> TrainError {
    TrainError::Other("a replica answered out of turn".into())
}

/// The sum of the host reads of `Stepped` replies.
fn reads_of(replies: &[Reply]) -> Result<(u64, &[String])> {
    let mut reads = 0;
    for r in replies {
        let Reply::Stepped { reads: n, .. } = r else { return Err(unexpected()) };
        reads += n;
    }
    let Some(Reply::Stepped { bad, .. }) = replies.first() else { return Err(unexpected()) };
    Ok((reads, bad))
}

impl Executor for Parallel<'_> {
    fn step(&mut self, state: &LoopState, inject_nan: bool) -> Result<(Step, u64)> {
        let losses = self.all(|| Command::Step { state: state.clone(), inject_nan })?;
        let mut values = Vec::with_capacity(losses.len());
        let (mut names, mut candidates, mut bad_loss) = (Vec::new(), None::<usize>, None);
        for reply in &losses {
            let Reply::Loss { value, candidates: c, names: n, skipped } = reply else {
                return Err(unexpected());
            };
            values.push(*value);
            names.extend(n.iter().cloned());
            if let Some(c) = c {
                candidates = Some(candidates.unwrap_or(0) + c);
            }
            bad_loss = bad_loss.or_else(|| skipped.clone());
        }
        if let Some(what) = bad_loss {
            let (reads, _) = reads_of(&self.all(|| Command::Proceed(false))?)?;
            return Ok((Step::Skipped { what }, reads));
        }
        let mut ids = HashSet::new();
        for reply in self.all(|| Command::Proceed(true))? {
            let Reply::Grads(g) = reply else { return Err(unexpected()) };
            ids.extend(g);
        }
        let ids = Arc::new(ids);
        let stepped = self.all(|| Command::Reduce(Arc::clone(&ids)))?;
        let (reads, bad) = reads_of(&stepped)?;
        let loss = combine_shards(&values, self.reduction);
        if !bad.is_empty() {
            let what = format!(
                "gradient of {} (loss {loss}) in samples {}",
                list_head(bad, 3),
                names.join(", ")
            );
            return Ok((Step::Skipped { what }, reads));
        }
        Ok((Step::Done { loss, candidates, lr: self.run.lr(state) }, reads))
    }

    fn validate(&mut self, step: usize) -> Result<(Option<f32>, usize)> {
        let mut parts = Vec::with_capacity(self.commands.len());
        for reply in self.all(|| Command::Validate { step })? {
            let Reply::Validated(part) = reply else { return Err(unexpected()) };
            parts.push(part);
        }
        Ok(ValPart::merge(parts).mean())
    }

    fn evaluate(&mut self, state: &LoopState) -> Result<()> {
        // the test protocol is rank 0's alone; the others wait for the next command
        self.commands[0].send(Command::Evaluate(state.clone())).map_err(|_| stopped())?;
        let (_, reply) = self.replies.recv().map_err(|_| stopped())?;
        reply.map(|_| ())
    }

    fn checkpoint(&mut self, state: &LoopState, best: bool) -> Result<()> {
        self.all(|| Command::Checkpoint { state: state.clone(), best }).map(|_| ())
    }
}

/// A step between the loop's commands.
struct Pending<M> {
    /// The model before the step (to roll back to).
    before: M,
    step: StepLoss,
    state: LoopState,
    /// The host reads when the step began.
    reads: readback::Readbacks,
    /// After `Proceed(true)`: the shard's gradients.
    grads: Option<GradientsParams>,
}

/// A replica's own state, on its thread.
struct Replica<'a, M: Trainable> {
    run: &'a StageRun<'a>,
    model_cfg: &'a M::Cfg,
    shard: Shard,
    device: Device,
    /// The inner devices of all replicas, when gradients are reduced.
    devices: Option<&'a [Device]>,
    /// `None` only while a step holds it.
    model: Option<M>,
    optim: ModuleOptimizer,
    /// The step under way, between its commands.
    pending: Option<Pending<M>>,
    /// The step whose BatchNorm statistics were last averaged.
    synced_step: Option<usize>,
}

impl<M: Trainable> Replica<'_, M> {
    fn model(&self) -> &M {
        self.model.as_ref().expect("the model is back after each step")
    }

    fn serve(
        &mut self,
        command: Command,
        batches: &mpsc::Receiver<Result<Vec<Sample>>>,
    ) -> Result<Reply> {
        match command {
            Command::Step { state, inject_nan } => {
                let reads = readback::on_this_thread();
                let mut samples = receive(batches)?;
                if inject_nan && self.shard.rank == 0 {
                    samples[0].img[0] = f32::NAN;
                }
                // as in the plain loop: `valid()` copies the BatchNorm running statistics
                let before = self.model().valid();
                let at = (&self.device, self.shard.rank);
                let step = self.run.forward_loss(self.model(), samples, &state, at)?;
                let skipped = (!step.value.is_finite())
                    .then(|| step.skip_message(format!("loss {}", step.value)));
                let reply = Reply::Loss {
                    value: step.value,
                    candidates: step.candidates,
                    names: step.names.clone(),
                    skipped,
                };
                self.pending = Some(Pending { before, step, state, reads, grads: None });
                Ok(reply)
            }
            Command::Proceed(false) => {
                let pending = self.pending.take().ok_or_else(unexpected)?;
                self.model = Some(pending.before.train());
                let reads = (readback::on_this_thread() - pending.reads).reads;
                Ok(Reply::Stepped { bad: Vec::new(), reads })
            }
            Command::Proceed(true) => {
                let loss = self.pending.as_ref().ok_or_else(unexpected)?.step.loss.clone();
                let grads = GradientsParams::from_grads(loss.backward(), self.model());
                let ids = gradient_ids(self.model(), &grads);
                self.pending.as_mut().ok_or_else(unexpected)?.grads = Some(grads);
                Ok(Reply::Grads(ids))
            }
            Command::Reduce(ids) => {
                let Pending { before, state, reads, grads, .. } =
                    self.pending.take().ok_or_else(unexpected)?;
                let grads = grads.ok_or_else(unexpected)?;
                let grads = match self.devices {
                    Some(devices) => {
                        let op = reduce_operation(M::reduction(self.run.config));
                        all_reduce_gradients(self.model(), grads, &ids, (op, devices), &self.device)
                    }
                    None => grads,
                };
                let bad = non_finite_gradients(self.model(), &grads);
                let model = self.model.take().expect("the model is back after each step");
                self.model = Some(if bad.is_empty() {
                    self.optim.step(self.run.lr(&state), model, grads)
                } else {
                    before.train()
                });
                let reads = (readback::on_this_thread() - reads).reads;
                Ok(Reply::Stepped { bad, reads })
            }
            Command::Validate { step } => {
                self.sync(step);
                let part = self.run.validate(self.model(), &self.device, self.shard)?;
                Ok(Reply::Validated(part))
            }
            Command::Evaluate(state) => {
                self.run.evaluate_registration(self.model(), &state, &self.device)?;
                Ok(Reply::Done)
            }
            Command::Checkpoint { state, best } => {
                self.sync(state.step);
                if self.shard.writes_checkpoints() {
                    self.run.checkpoint(self.model(), self.model_cfg, &self.optim, &state, best)?;
                }
                Ok(Reply::Done)
            }
        }
    }

    /// Averages the BatchNorm running statistics across replicas, once per step.
    fn sync(&mut self, step: usize) {
        let Some(devices) = self.devices else { return };
        if self.synced_step == Some(step) {
            return;
        }
        let model = self.model.take().expect("the model is back after each step");
        self.model = Some(sync_running_stats(model, devices));
        self.synced_step = Some(step);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ExperimentConfig;
    use crate::stage::{StageKind, coarse_loss};
    use crate::trainer::{TrainOptions, batcher, create_run, open_source};
    use cfi2p_data::kitti::Split;
    use cfi2p_model::{Backend, CoarseI2P, CoarseI2PConfig};

    /// f64 sums of the same f32 losses in another order.
    const SUM_ORDER_TOLERANCE: f64 = 1e-12;
    /// One forward over a batch against forwards over its halves: the image CNN's and the
    /// attention's reductions run over other extents, so the last bits differ.
    const SHARD_FORWARD_TOLERANCE: f32 = 1e-5;

    fn tiny() -> (ExperimentConfig, std::path::PathBuf) {
        let file = cfi2p_testkit::workspace_root().join("configs/test-tiny.toml");
        let mut config = ExperimentConfig::from_file(&file).unwrap();
        config.output.dir = std::env::temp_dir().join(format!(
            "cfi2p-parallel-unit-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        (config, file)
    }

    /// The coarse stage of a run of `config` on flex.
    fn coarse_stage<'a>(
        config: &'a ExperimentConfig,
        run_dir: &'a std::path::Path,
    ) -> StageRun<'a> {
        let train_len = open_source(config, Split::Train).unwrap().len();
        let options = TrainOptions { quiet: true, ..Default::default() };
        StageRun::open(config, StageKind::Coarse, Backend::Flex, run_dir, train_len, &options)
            .unwrap()
    }

    #[test]
    fn shards_are_disjoint_blocks_that_cover_the_batch() {
        let batch: Vec<usize> = (100..112).collect();
        for world in [1, 2, 3, 4, 6] {
            let joined: Vec<usize> = (0..world)
                .flat_map(|rank| Shard { rank, world }.of_batch(&batch).to_vec())
                .collect();
            assert_eq!(joined, batch, "world {world}");
        }
        let owners =
            |v: usize| (0..3).filter(|&rank| Shard { rank, world: 3 }.owns_val_batch(v)).count();
        assert!((0..10).all(|v| owners(v) == 1));
        assert!(Shard { rank: 0, world: 3 }.writes_checkpoints());
        assert!(!Shard { rank: 2, world: 3 }.writes_checkpoints());
        assert_eq!(Shard::ALL.of_batch(&batch), &batch[..]);
    }

    #[test]
    #[should_panic(expected = "does not split into 3 shards")]
    fn a_batch_that_does_not_split_evenly_is_refused() {
        Shard { rank: 0, world: 3 }.of_batch(&[1, 2, 3, 4]);
    }

    #[test]
    fn each_loader_reads_only_its_shard_of_every_batch() {
        let (config, _) = tiny();
        let set = open_source(&config, Split::Train).unwrap();
        let (batch, steps) = (2, set.len() / 2);
        // two epochs from the middle of the first, as a resumed run starts
        let plan = ((0, 1), 2 * steps - 1);
        let load = |shard: Shard| {
            let (tx, rx) = mpsc::sync_channel(1);
            std::thread::scope(|s| {
                s.spawn(|| prefetch(&set, config.data.seed, batch, steps, plan, shard, tx));
                rx.iter()
                    .map(|b| {
                        b.unwrap().iter().map(|x| (x.id.clone(), x.img.clone())).collect::<Vec<_>>()
                    })
                    .collect::<Vec<_>>()
            })
        };
        let all = load(Shard::ALL);
        let (first, second) =
            (load(Shard { rank: 0, world: 2 }), load(Shard { rank: 1, world: 2 }));
        assert_eq!(all.len(), plan.1);
        for (step, whole) in all.iter().enumerate() {
            assert_eq!(first[step].len(), 1);
            assert_eq!(second[step].len(), 1);
            // the same samples, drawn the same way (perturbation included), split in two
            assert!(first[step][0] == whole[0] && second[step][0] == whole[1], "step {step}");
        }
    }

    #[test]
    fn validation_parts_add_up_to_the_whole_validation() {
        let (mut config, file) = tiny();
        config.data.synthetic.val_scenes = 7; // 4 batches of 2, the last of 1
        let run_dir = create_run(&config, &file).unwrap();
        let run = coarse_stage(&config, &run_dir);
        let device = Backend::Flex.device().unwrap().autodiff();
        device.seed(3);
        let model_cfg = config.model_config().unwrap().coarse;
        let model: CoarseI2P = model_cfg.init(&device);
        let whole = run.validate(&model, &device, Shard::ALL).unwrap();
        assert_eq!(whole.used, 4);
        for world in [2, 3, 4] {
            let parts: Vec<ValPart> = (0..world)
                .map(|rank| run.validate(&model, &device, Shard { rank, world }).unwrap())
                .collect();
            assert!(parts.iter().all(|p| p.used > 0), "world {world}: every rank validates");
            let merged = ValPart::merge(parts);
            assert_eq!((merged.used, merged.empty), (whole.used, whole.empty));
            assert!((merged.sum - whole.sum).abs() <= SUM_ORDER_TOLERANCE * whole.sum.abs());
            let (mean, _) = merged.mean();
            assert_eq!(mean, whole.mean().0, "world {world}");
        }
        let _ = std::fs::remove_dir_all(&config.output.dir);
    }

    #[test]
    fn shard_losses_combine_into_the_batch_loss() {
        // the coarse loss of a batch of 4 real (synthetic) samples in evaluation mode (no
        // batch statistics): the mean of its halves' losses, or their sum for a summed loss
        let (mut config, _) = tiny();
        let set = open_source(&config, Split::Train).unwrap();
        let device = Backend::Flex.device().unwrap();
        device.seed(4);
        let model: CoarseI2P = config.model_config().unwrap().coarse.init(&device);
        for reduction in [Reduction::Mean, Reduction::Sum] {
            config.supervision.loss.coarse_reduction = reduction;
            let samples = set.get_many(&[0, 1, 2, 3], 0).unwrap();
            let loss_of = |samples: Vec<Sample>| {
                let batch = batcher(&config).unwrap().try_batch(samples, &device).unwrap();
                readback::scalar(coarse_loss(&model, &batch, &config.supervision).unwrap())
            };
            let whole = loss_of(samples.clone());
            let halves: Vec<f32> = (0..2)
                .map(|rank| loss_of(Shard { rank, world: 2 }.of_batch(&samples).to_vec()))
                .collect();
            let combined = combine_shards(&halves, reduction);
            assert!(
                (combined - whole).abs() <= SHARD_FORWARD_TOLERANCE * whole.abs(),
                "{reduction:?}: {combined} from {halves:?} against {whole}"
            );
        }
        assert_eq!(reduce_operation(Reduction::Sum), ReduceOperation::Sum);
    }

    #[test]
    fn only_rank_zero_writes_the_checkpoint() {
        let (config, file) = tiny();
        let run_dir = create_run(&config, &file).unwrap();
        let run = coarse_stage(&config, &run_dir);
        let device = Backend::Flex.device().unwrap().autodiff();
        let model_cfg = config.model_config().unwrap().coarse;
        let init = |c: &CoarseI2PConfig, d: &Device| Ok(c.init(d));
        let (batch_tx, batches) = mpsc::sync_channel(1);
        drop(batch_tx);
        let checkpoints = || {
            std::fs::read_dir(&run.stage_dir)
                .map(|d| {
                    d.filter(|e| {
                        e.as_ref().unwrap().file_name().to_string_lossy().starts_with("ckpt-")
                    })
                    .count()
                })
                .unwrap_or(0)
        };
        let (state, _) = run.start_state(0.0).unwrap();
        for rank in [1, 0] {
            let (model, optim) = run.load_replica(&model_cfg, &init, None, &device).unwrap();
            let mut replica = Replica::<CoarseI2P> {
                run: &run,
                model_cfg: &model_cfg,
                shard: Shard { rank, world: 2 },
                device: device.clone(),
                devices: None,
                model: Some(model),
                optim,
                pending: None,
                synced_step: None,
            };
            let reply =
                replica.serve(Command::Checkpoint { state: state.clone(), best: true }, &batches);
            assert!(matches!(reply, Ok(Reply::Done)));
            assert_eq!(checkpoints(), usize::from(rank == 0), "after rank {rank}");
        }
        assert!(run.stage_dir.join(crate::checkpoint::LAST).is_file());
        let _ = std::fs::remove_dir_all(&config.output.dir);
    }
}
