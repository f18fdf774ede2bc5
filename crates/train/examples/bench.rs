//! Benchmark at the official sizes, B = 1 on the CPU (issue 5's table):
//! coarse forward, fine forward, test-time extraction, total, peak memory, parameter count,
//! a coarse training step (forward + backward + Adam) at the batch sizes given and a fine
//! training step at batch 3 (`--fine-batch`, 0 to skip), each with the
//! device → host reads it made (`cfi2p_kernels::readback`: on a GPU, transfers); then the fine
//! step's breakdown (each stage's forward, the masked blocks' backward against the whole) and
//! its OT alone under autodiff at the step's size; then the training loader alone on the KITTI
//! frames of `shared/data` (samples a second, `--only loader`; `--only fine`: the fine step
//! alone; `--only blocks`: its masked blocks + OT alone on random tokens, for short A/B runs).
//! Each training step is timed `--runs` times after one warm-up step and reported as medians,
//! with its cost per sample.
//!
//! ```sh
//! RAYON_NUM_THREADS=2 cargo run --release -p cfi2p-train --example bench -- [--backend flex] [--train-batches 1,8] [--fine-batch 3] [--runs 3] [--only eval|train|fine|blocks|loader]
//! ```
//!
//! Uses the parity fixtures (official random weights and the KITTI sample, ~100 candidates)
//! when they are found (`CFI2P_PARITY_DIR` or `<shared>/fixtures/parity`), random weights and
//! inputs otherwise.

use std::time::Instant;

use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::Distribution;
use cfi2p_kernels::optimal_transport::log_domain_items;
use cfi2p_kernels::readback::{self, Readbacks};
use cfi2p_model::coarse::{CoarseInput, CoarseOutput};
use cfi2p_model::fine::{
    CandidateTokens, Candidates, CountRule, ExtractionInput, FineI2P, FineI2PConfig, FineInput,
    FineSampling, SamplingReplay, extract_correspondences,
};
use cfi2p_model::point::PointInput;
use cfi2p_model::weights::{load_state_dict, num_parameters};
use cfi2p_model::{Backend, StateDict, Tape};
use cfi2p_testkit::model::node2proxy;

fn peak_rss_mib() -> f64 {
    status_mib("VmHWM:")
}

fn status_mib(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with(key)).map(|l| l.to_string()))
        .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn rss_mib() -> f64 {
    status_mib("VmRSS:")
}

/// Starts a new peak (`VmHWM`) at the current resident size.
fn reset_peak_rss() {
    // 5: reset the peak resident set size (proc(5), /proc/pid/clear_refs)
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn describe(r: Readbacks) -> String {
    format!("{} ({:.1} KiB)", r.reads, r.bytes as f64 / 1024.0)
}

/// The timed steps after a warm-up: each part's median.
#[derive(Default)]
struct StepTimes {
    forward: Vec<f64>,
    backward: Vec<f64>,
    total: Vec<f64>,
    reads: Option<Readbacks>,
}

impl StepTimes {
    fn push(&mut self, forward: f64, backward: f64, total: f64, reads: Readbacks) {
        self.forward.push(forward);
        self.backward.push(backward);
        self.total.push(total);
        self.reads = Some(reads);
    }

    /// Prints the medians (the total's median, not the parts' sum) and the per-sample cost.
    fn report(self, what: &str, b: usize) {
        let n = self.total.len();
        let (f, bw, t) = (median(self.forward), median(self.backward), median(self.total));
        println!("{what}, median of {n}: forward {f:.3} s, backward {bw:.3} s, total {t:.3} s");
        println!("| {what} fwd+bwd+Adam (median of {n}) | {t:.3} s |");
        println!("| {what} per sample | {:.3} s |", t / b as f64);
        if let Some(reads) = self.reads {
            println!("device → host reads of the step: {}", describe(reads));
        }
    }
}

/// A training step as the trainer runs it, once untimed (so the allocator is warm) and then
/// `runs` times: `loss_of(model, step)` (the forward and its loss), the loss read to the host
/// (the trainer logs and checks every step's), backward, Adam at `lr`.
fn timed_steps<M: Module>(
    mut model: M,
    lr: f64,
    runs: usize,
    what: &str,
    mut loss_of: impl FnMut(&M, usize) -> Tensor<1>,
) -> (M, StepTimes) {
    let mut optim = adam();
    let mut times = StepTimes::default();
    for step in 0..=runs {
        let t = Instant::now();
        let before = readback::on_this_thread();
        let loss = loss_of(&model, step);
        let _ = readback::scalar(loss.clone());
        let t_fwd = t.elapsed().as_secs_f64();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let t_bwd = t.elapsed().as_secs_f64() - t_fwd;
        model = optim.step(lr, model, grads);
        let total = t.elapsed().as_secs_f64();
        let reads = readback::on_this_thread() - before;
        if step == 0 {
            println!(
                "warm-up {what}: forward {t_fwd:.3} s, backward {t_bwd:.3} s, Adam {:.3} s",
                total - t_fwd - t_bwd
            );
        } else {
            times.push(t_fwd, t_bwd, total, reads);
        }
    }
    (model, times)
}

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

fn main() {
    // the binaries' allocator and thread pool (cfi2p-runtime): the numbers are theirs
    cfi2p_runtime::start().expect("rayon pool");
    let backend: Backend = arg("--backend").map_or(Backend::Flex, |b| b.parse().expect("backend"));
    let runs: usize = arg("--runs").map_or(3, |r| r.parse().expect("runs"));
    let train_batches: Vec<usize> = arg("--train-batches")
        .map_or(vec![1], |s| s.split(',').map(|v| v.parse().expect("batch")).collect());
    let device = backend.device().expect("device");
    device.seed(0);
    let fixtures = cfi2p_testkit::parity_dir().filter(|d| d.join("weights.safetensors").is_file());

    let config = FineI2PConfig::new();
    let mut model = config.init(&device);
    // the fixture's weights are read where a model is loaded and dropped after: a second copy
    // of them (34 MB) held through the eval would count in its peak RSS, where a process that
    // evaluates a checkpoint holds one
    let weights_path = fixtures.as_ref().map(|dir| dir.join("weights.safetensors"));
    let read_weights =
        || weights_path.as_ref().map(|p| StateDict::from_safetensors(p).expect("weights"));
    let (input, source) = match &fixtures {
        Some(dir) => {
            load_state_dict(&mut model, &read_weights().unwrap(), true).expect("load");
            let s = StateDict::from_safetensors(dir.join("sample.safetensors")).expect("sample");
            let node = s.float::<2>("node", &device).unwrap().unsqueeze_dim(0);
            let input = FineInput {
                coarse: CoarseInput {
                    img: s.float::<3>("img", &device).unwrap().unsqueeze_dim(0),
                    pc: s.float::<2>("pc", &device).unwrap().unsqueeze_dim(0),
                    node2proxy: node2proxy(&node, config.coarse.point.num_proxy),
                    node,
                    pt2node: s.int::<1>("pt2node", &device).unwrap().unsqueeze_dim(0),
                },
                point_xy_float: s.float::<2>("point_xy_float", &device).unwrap().unsqueeze_dim(0),
            };
            (input, "fixture weights + KITTI sample")
        }
        None => {
            let n: usize = 40960;
            let pc = Tensor::<3>::random([1, 3, n], Distribution::Uniform(-40.0, 40.0), &device);
            let idx: Vec<i32> = (0..n).map(|k| (k % 1280) as i32).collect();
            let node = pc.clone().narrow(2, 0, 1280);
            let input = FineInput {
                coarse: CoarseInput {
                    img: Tensor::<4>::random([1, 3, 160, 512], Distribution::Default, &device),
                    pc,
                    node2proxy: node2proxy(&node, config.coarse.point.num_proxy),
                    node,
                    pt2node: Tensor::from_data(TensorData::new(idx, [1, n]), &device),
                },
                point_xy_float: Tensor::<3>::random(
                    [1, 2, n],
                    Distribution::Uniform(0.0, 128.0),
                    &device,
                ),
            };
            (input, "random weights and inputs")
        }
    };
    println!(
        "backend {backend}, {source}, threads {}",
        std::env::var("RAYON_NUM_THREADS").unwrap_or("default".into())
    );
    println!("parameters: {}", num_parameters(&model));

    let only = arg("--only");
    if only.is_none() || only.as_deref() == Some("eval") {
        // as cfi2p-eval and cfi2p-register run: freed pages returned after a short delay
        cfi2p_runtime::alloc::return_freed_pages();
        bench_eval(&model, &config, &input, runs);
        cfi2p_runtime::alloc::keep_freed_pages();
    }
    if only.is_none() || only.as_deref() == Some("train") {
        bench_train(&config, &input, &device, &train_batches, runs);
    }
    if only.as_deref() == Some("blocks") {
        bench_fine_blocks(&config, read_weights().as_ref(), &device, runs);
    }
    if only.is_none() || matches!(only.as_deref(), Some("train" | "fine")) {
        let fine_batch: usize = arg("--fine-batch").map_or(3, |b| b.parse().expect("fine batch"));
        if fine_batch > 0 {
            bench_fine_train(&config, &input, read_weights().as_ref(), &device, fine_batch, runs);
        }
    }
    if only.as_deref() == Some("loader") || only.is_none() {
        bench_loader(&device, &train_batches, runs);
    }
}

/// The training loader alone, as the trainer runs it on its background thread (the frames read
/// and processed on the rayon pool, then the batcher's targets and tensors): samples a second
/// on the KITTI frames of `shared/data` (sequence 04, both cameras) with the reference
/// processing (40960 points, 1280 nodes), to hold against a training step's samples a second.
fn bench_loader(device: &Device, batches: &[usize], runs: usize) {
    let Some(root) = cfi2p_testkit::shared_path("data/kitti-odometry").filter(|r| r.is_dir())
    else {
        println!("loader: skipped, no shared/data/kitti-odometry");
        return;
    };
    let file = cfi2p_testkit::workspace_root().join("configs/kitti-seq04.toml");
    let mut config = cfi2p_train::ExperimentConfig::from_file(&file).expect("kitti-seq04 config");
    config.data.root = Some(root);
    config.data.processing = Some(cfi2p_data::ProcessingConfig::kitti());
    let source = cfi2p_train::trainer::open_source(&config, cfi2p_data::kitti::Split::Train)
        .expect("train split");
    let batcher = cfi2p_train::trainer::batcher(&config).expect("batcher");
    for &b in batches {
        let b = b.min(source.len());
        let mut times = Vec::new();
        for run in 0..=runs {
            let indices: Vec<usize> = (0..b).map(|i| (run * b + i) % source.len()).collect();
            let t = Instant::now();
            let samples = source.get_many(&indices, run as u64).expect("samples");
            let batch = batcher.try_batch(samples, device).expect("batch");
            let _ = batch.gt_scores_c.into_data();
            if run > 0 {
                times.push(t.elapsed().as_secs_f64());
            }
        }
        let t = median(times);
        println!(
            "| loader alone, B = {b} (median of {runs}) | {t:.3} s, {:.1} samples/s |",
            b as f64 / t
        );
    }
}

/// The trainer's optimiser with the official settings (Adam, L2 1e-6, clipping 1.0, ε 1e-8).
fn adam() -> burn::optim::ModuleOptimizer {
    cfi2p_train::trainer::optimizer(&cfi2p_train::config::OptimizerConfig::default())
}

/// `b` copies of a one-sample input, on `device`.
fn replicate(input: &FineInput, b: usize, device: &Device) -> FineInput {
    let rep3 = |t: &Tensor<3>| Tensor::cat(vec![t.clone(); b], 0).to_device(device);
    let rep2 = |t: &Tensor<2, Int>| Tensor::cat(vec![t.clone(); b], 0).to_device(device);
    let x = &input.coarse;
    FineInput {
        coarse: CoarseInput {
            img: Tensor::cat(vec![x.img.clone(); b], 0).to_device(device),
            pc: rep3(&x.pc),
            node: rep3(&x.node),
            pt2node: rep2(&x.pt2node),
            node2proxy: rep2(&x.node2proxy),
        },
        point_xy_float: rep3(&input.point_xy_float),
    }
}

/// A fine training step as the official KITTI schedule runs it (batch 3, the coarse network
/// frozen): the fine forward with its coarse pass, backward, Adam. The candidates are the
/// predicted ones (the fixture's weights give ~100 a sample), where training takes those of
/// W^c; the loss is the mean of the fine log-assignment, whose backward costs what the NLL's
/// does (both reach every entry).
fn bench_fine_train(
    config: &FineI2PConfig,
    input: &FineInput,
    weights: Option<&StateDict>,
    device: &Device,
    b: usize,
    runs: usize,
) {
    let ad = device.clone().autodiff();
    let mut model = config.init(&ad);
    if let Some(w) = weights {
        load_state_dict(&mut model, w, true).expect("load");
    }
    let batch = replicate(input, b, &ad);
    let mut ot_shape = [0; 3];
    let (mut ot_items, log_items_before) = (0, log_domain_items());
    let (model, times) =
        timed_steps(model, 5e-4, runs, &format!("fine step B = {b}"), |m, step| {
            let replay = SamplingReplay { seed: step as u64, ..Default::default() };
            let out = m.forward(batch.clone(), &Candidates::Predicted, &replay);
            let [_, m1, n1] = out.fine_log_assign.dims();
            ot_shape = [out.sampling.b_idx.len(), m1 - 1, n1 - 1];
            ot_items += ot_shape[0];
            out.fine_log_assign.mean()
        });
    let candidates = ot_shape[0];
    times.report(&format!("fine training step B = {b} (L = {candidates})"), b);
    println!(
        "fine OT items in the log domain (the slow path), all steps: {} of {ot_items}",
        log_domain_items() - log_items_before
    );
    println!("peak RSS after the fine step: {:.0} MiB", peak_rss_mib());
    fine_train_breakdown(&model, &batch);
    fine_ot_alone(&ad, ot_shape, config.sinkhorn_iters);
}

/// The fine step's masked blocks + OT alone (`--only blocks`), forward and backward, on
/// random candidate tokens at the bench step's sizes (L = 303 candidates of 192 pixels, 91 %
/// valid, and 65 points, 29 % valid): seconds a run, so that A/B comparisons of the kernels
/// they run (attention, MLP, OT) can interleave many short runs.
fn bench_fine_blocks(
    config: &FineI2PConfig,
    weights: Option<&StateDict>,
    device: &Device,
    runs: usize,
) {
    let ad = device.clone().autodiff();
    let mut model = config.init(&ad);
    if let Some(w) = weights {
        load_state_dict(&mut model, w, true).expect("load");
    }
    let [l, m, n, d] = [303, 192, 65, config.block.embed_dim];
    let pix = Tensor::<3>::random([l, m, d], Distribution::Normal(0.0, 1.0), &ad);
    let pts = Tensor::<3>::random([l, n, d], Distribution::Normal(0.0, 1.0), &ad);
    let pixel_mask = Tensor::<2>::random([l, m], Distribution::Default, &ad).lower_elem(0.911);
    let pt_mask = Tensor::<2>::random([l, n], Distribution::Default, &ad).lower_elem(0.289);
    let (mut t_fwd, mut t_bwd) = (Vec::new(), Vec::new());
    for _ in 0..runs + 1 {
        let tokens = CandidateTokens {
            pix: pix.clone().detach().require_grad(),
            pts: pts.clone().detach().require_grad(),
        };
        let t = Instant::now();
        let (matched, _) =
            model.match_candidates(tokens, pixel_mask.clone(), pt_mask.clone(), Tape::Off);
        let loss = matched.fine_log_assign.mean();
        let _ = readback::scalar(loss.clone());
        t_fwd.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let _ = loss.backward();
        t_bwd.push(t.elapsed().as_secs_f64());
    }
    // the first run is the warm-up
    let (f, b) = (median(t_fwd[1..].to_vec()), median(t_bwd[1..].to_vec()));
    println!(
        "fine masked blocks + OT alone (L = {l}, {m} pixels, {n} points), median of {runs}: forward {f:.3} s, backward {b:.3} s, total {:.3} s",
        f + b
    );
}

/// The fine stage from the coarse outputs up to its candidate tokens, the features and the
/// sampling with its gathers each timed (their results forced to the host).
struct Staged {
    sampling: FineSampling,
    tokens: CandidateTokens,
    t_feat: f64,
    t_sample: f64,
}

fn stage_tokens(model: &FineI2P, coarse: &CoarseOutput, input: &FineInput) -> Staged {
    let t = Instant::now();
    let (feats, _) = model.features(
        coarse,
        input.coarse.pt2node.clone(),
        input.coarse.node2proxy.clone(),
        Tape::Off,
    );
    let _ = feats.pt_feat_fine.clone().into_data();
    let t_feat = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let scores = model.coarse_scores(&coarse.log_assign, &Candidates::Predicted);
    let sampling = model.sample(
        scores,
        &Candidates::Predicted,
        input,
        &SamplingReplay::default(),
        coarse.img_feat.dims()[3],
    );
    let tokens = model.gather_tokens(&feats, &sampling);
    let _ = tokens.pts.clone().into_data();
    Staged { sampling, tokens, t_feat, t_sample: t.elapsed().as_secs_f64() }
}

/// Where a fine training step's time goes: each stage's forward, and the backward of the
/// masked blocks + OT on their own (from detached candidate tokens) and of the whole fine
/// stage, each after its own forward (separate runs: the two need not add up).
fn fine_train_breakdown(model: &FineI2P, batch: &FineInput) {
    let t = Instant::now();
    let coarse = model.run_coarse(batch.coarse.clone());
    let _ = coarse.pt_feat.clone().into_data();
    let t_coarse = t.elapsed().as_secs_f64();
    let Staged { sampling, tokens, t_feat, t_sample } = stage_tokens(model, &coarse, batch);
    let valid = |m: &Tensor<2, Bool>| {
        let n = m.dims().iter().product::<usize>();
        (m.clone().int().sum().into_scalar::<i64>(), n)
    };
    let ((pix, pix_n), (pts, pts_n)) = (valid(&sampling.pixel_mask), valid(&sampling.pt_mask));
    println!(
        "fine step tokens: valid pixels {pix} of {pix_n} ({:.1} %), valid points {pts} of {pts_n} ({:.1} %)",
        100.0 * pix as f64 / pix_n as f64,
        100.0 * pts as f64 / pts_n as f64
    );
    // the blocks from detached tokens, so their backward can be timed alone
    let detached = CandidateTokens {
        pix: tokens.pix.clone().detach().require_grad(),
        pts: tokens.pts.clone().detach().require_grad(),
    };
    let log_items_before = log_domain_items();
    let t = Instant::now();
    let (matched, _) = model.match_candidates(
        detached,
        sampling.pixel_mask.clone(),
        sampling.pt_mask.clone(),
        Tape::Off,
    );
    let loss = matched.fine_log_assign.mean();
    let _ = readback::scalar(loss.clone());
    let t_match = t.elapsed().as_secs_f64();
    let log_items = log_domain_items() - log_items_before;
    let t = Instant::now();
    let _ = loss.backward();
    let t_match_bwd = t.elapsed().as_secs_f64();
    // the whole backward, features included
    let (matched, _) =
        model.match_candidates(tokens, sampling.pixel_mask, sampling.pt_mask, Tape::Off);
    let loss = matched.fine_log_assign.mean();
    let _ = readback::scalar(loss.clone());
    let t = Instant::now();
    let _ = loss.backward();
    let t_bwd = t.elapsed().as_secs_f64();
    println!(
        "fine step breakdown (forward): frozen coarse {t_coarse:.3} s, features {t_feat:.3} s, sampling+gather {t_sample:.3} s, masked blocks + OT {t_match:.3} s ({log_items} of {} OT items in the log domain)",
        sampling.b_idx.len()
    );
    println!(
        "fine step breakdown (backward, each after its own forward): masked blocks + OT alone {t_match_bwd:.3} s, the whole fine stage {t_bwd:.3} s"
    );
}

/// The fine OT of a training step on its own (forward and backward at the step's
/// `[L, k·p², n]`, masked rows and columns as the stage writes them): the part of the fine
/// step that the masked blocks do not account for.
fn fine_ot_alone(ad: &Device, [l, m, n]: [usize; 3], iters: usize) {
    // spread 3: fresh weights; 150: scores spanning ~1000, as sharp trained fine scores do
    // (beyond one exp-domain frame: the scalings are absorbed, or the item runs the log domain)
    for spread in [3.0, 150.0] {
        let scores = Tensor::<3>::random([l, m, n], Distribution::Normal(0.0, spread), ad);
        // a quarter of the pixels and points invalid, as random patch fills and short sets give
        let rows = Tensor::<3>::random([l, m, 1], Distribution::Default, ad).lower_elem(0.25);
        let cols = Tensor::<3>::random([l, 1, n], Distribution::Default, ad).lower_elem(0.25);
        let scores = scores
            .mask_fill(rows.expand([l, m, n]), -1e6)
            .mask_fill(cols.expand([l, m, n]), -1e6)
            .detach()
            .require_grad();
        let alpha = Tensor::<1>::from_floats([1.0], ad).require_grad();
        for step in 0..2 {
            let log_items_before = log_domain_items();
            let t = Instant::now();
            let z = cfi2p_kernels::log_optimal_transport(scores.clone(), alpha.clone(), iters);
            let loss = z.mean();
            let _ = readback::scalar(loss.clone());
            let t_fwd = t.elapsed().as_secs_f64();
            let log_items = log_domain_items() - log_items_before;
            let grads = loss.backward();
            let _ = scores.grad(&grads).map(|g| g.into_data());
            let t_bwd = t.elapsed().as_secs_f64() - t_fwd;
            if step == 1 {
                println!(
                    "fine OT alone under autodiff (L = {l}, {m} × {n}, {iters} iterations, scores N(0, {spread})): forward {t_fwd:.3} s, backward {t_bwd:.3} s, {log_items} items in the log domain"
                );
            }
        }
    }
}

fn bench_eval(model: &FineI2P, config: &FineI2PConfig, input: &FineInput, runs: usize) {
    let (mut t_coarse, mut t_fine, mut t_extract) = (Vec::new(), Vec::new(), Vec::new());
    let mut candidates = 0;
    let mut kept = 0;
    let (mut reads_fine, mut reads_extract) = (Readbacks::default(), Readbacks::default());
    for _ in 0..runs {
        let t = Instant::now();
        let out = model.coarse_model.forward(input.coarse.clone());
        let _ = out.log_assign.into_data();
        t_coarse.push(t.elapsed().as_secs_f64());

        let t = Instant::now();
        let before = readback::on_this_thread();
        let out = model.forward(input.clone(), &Candidates::Predicted, &SamplingReplay::default());
        reads_fine = readback::on_this_thread() - before;
        // the timing's own synchronisation, not the model's
        let _ = out.fine_log_assign.clone().into_data();
        t_fine.push(t.elapsed().as_secs_f64());
        candidates = out.sampling.b_idx.len();

        let t = Instant::now();
        let before = readback::on_this_thread();
        let set_sizes = out.sampling.n_idx.iter().map(|&j| out.sampling.set_sizes[0][j]).collect();
        let ex = extract_correspondences(
            ExtractionInput {
                fine_log_assign: out.fine_log_assign,
                coarse_scores: out.sampling.coarse_scores,
                pt_mask: out.sampling.pt_mask,
                pixel_mask: out.sampling.pixel_mask,
                pixel_xy: out.sampling.pixel_xy,
                point_3d: out.sampling.point_3d,
                set_sizes,
                topk: config.topk_proxy,
            },
            CountRule::Code,
        );
        t_extract.push(t.elapsed().as_secs_f64());
        reads_extract = readback::on_this_thread() - before;
        kept = ex.corr_cand.len();
    }
    let (c, f, e) = (median(t_coarse), median(t_fine), median(t_extract));
    println!("candidates L = {candidates}, kept correspondences = {kept}");
    println!("| stage | median of {runs} (s) |\n|---|---|");
    println!("| coarse forward (eval) | {c:.3} |");
    println!("| fine forward incl. its coarse pass | {f:.3} |");
    println!("| fine stage alone (difference) | {:.3} |", f - c);
    println!("| test-time extraction | {e:.4} |");
    println!("| total eval (fine forward + extraction) | {:.3} |", f + e);
    println!("peak RSS after eval: {:.0} MiB", peak_rss_mib());
    println!(
        "device → host reads: fine forward {}, extraction {}",
        describe(reads_fine),
        describe(reads_extract)
    );

    // breakdown of the fine stage (one run)
    let coarse_out = model.coarse_model.forward(input.coarse.clone());
    let Staged { sampling, tokens, t_feat, t_sample } = stage_tokens(model, &coarse_out, input);
    let t = Instant::now();
    let (matched, _) = model.match_candidates(
        tokens,
        sampling.pixel_mask.clone(),
        sampling.pt_mask.clone(),
        Tape::Off,
    );
    let masked = matched.fine_scores_masked;
    let _ = masked.clone().into_data();
    let t_match = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let z =
        cfi2p_kernels::log_optimal_transport(masked, model.bin_score.val(), model.sinkhorn_iters);
    let _ = z.into_data();
    let t_ot = t.elapsed().as_secs_f64();
    println!(
        "fine breakdown: features {t_feat:.3} s, sampling+gather {t_sample:.3} s, masked blocks + OT {t_match:.3} s (of which OT alone {t_ot:.3} s)"
    );
}

/// Forward and backward time of each coarse part on its own (the backward of its output's sum).
fn train_breakdown(config: &FineI2PConfig, input: &FineInput, device: &Device, b: usize) {
    let ad = device.clone().autodiff();
    let coarse = config.coarse.clone().init(&ad);
    let x = &input.coarse;
    let img = Tensor::cat(vec![x.img.clone(); b], 0).autodiff();
    let rep = |t: Tensor<3>| Tensor::cat(vec![t; b], 0).autodiff();
    // memory: freed pages returned at once, so the resident size is what is live: the
    // forward's output and what autodiff keeps for the backward, then the backward's peak
    let memory = std::env::args().any(|a| a == "--memory");
    if memory {
        cfi2p_runtime::alloc::return_freed_pages_at_once();
    }
    let time = |name: &str, f: &dyn Fn() -> Tensor<3>| {
        let _ = f().sum().backward(); // warm-up: first-touch page faults are not the op's cost
        let rss = rss_mib();
        reset_peak_rss();
        let t = Instant::now();
        let y = f();
        let _ = y.clone().into_data();
        let t_fwd = t.elapsed().as_secs_f64();
        let held = rss_mib() - rss;
        let _ = y.sum().backward();
        let t_bwd = t.elapsed().as_secs_f64() - t_fwd;
        if memory {
            let peak = peak_rss_mib() - rss;
            println!(
                "{name}: forward {t_fwd:.3} s, backward {t_bwd:.3} s; held after the forward {held:.0} MiB, peak {peak:.0} MiB"
            );
        } else {
            println!("{name}: forward {t_fwd:.3} s, backward {t_bwd:.3} s");
        }
    };
    let emb = &coarse.img_transformer.embeddings;
    time("image CNN", &|| emb.mini_resnet.forward(img.clone()).flatten(2, 3));
    let feat = emb.mini_resnet.forward(img.clone()).detach().require_grad();
    time("patch conv + embed", &|| emb.embed(emb.patch_conv(feat.clone())));
    let tokens = emb.embed(emb.patch_conv(feat.clone())).detach().require_grad();
    time("image SA", &|| {
        let mut t = tokens.clone();
        for block in &coarse.img_transformer.sa_encoder_layers {
            t = block.forward(t.clone(), t);
        }
        t
    });
    if memory {
        let e = &coarse.pt_transformer.embeddings;
        let pc = rep(x.pc.clone());
        let node = rep(x.node.clone());
        let pt2node = Tensor::cat(vec![x.pt2node.clone(); b], 0).autodiff();
        let raw = e.raw_point_mlp.forward(pc.clone()).detach().require_grad();
        let node_raw = e.raw_point_mlp.forward(node.clone()).detach().require_grad();
        time("  raw MiniPointNet on the points", &|| e.raw_point_mlp.forward(pc.clone()));
        time("  AA 0", &|| {
            e.group_transformer_0.forward(
                pc.clone(),
                raw.clone(),
                node.clone(),
                node_raw.clone(),
                pt2node.clone(),
            )
        });
        time("  feedback MiniPointNet", &|| {
            let back = cfi2p_kernels::index::gather_columns(node_raw.clone(), pt2node.clone());
            e.point_mlp_0.forward(Tensor::cat(vec![raw.clone(), back], 1))
        });
    }
    time("point side", &|| {
        coarse
            .pt_transformer
            .forward(PointInput {
                pc: rep(x.pc.clone()),
                node: rep(x.node.clone()),
                pt2node: Tensor::cat(vec![x.pt2node.clone(); b], 0).autodiff(),
                node2proxy: Tensor::cat(vec![x.node2proxy.clone(); b], 0).autodiff(),
            })
            .proxy
    });
    // the full forward's graph goes at the end of the block: only the detached proxies stay
    let (img_proxy, pt_proxy) = {
        let full = coarse.forward(CoarseInput {
            img: img.clone(),
            pc: rep(x.pc.clone()),
            node: rep(x.node.clone()),
            pt2node: Tensor::cat(vec![x.pt2node.clone(); b], 0).autodiff(),
            node2proxy: Tensor::cat(vec![x.node2proxy.clone(); b], 0).autodiff(),
        });
        (full.img_proxy.detach().require_grad(), full.pt_proxy.detach().require_grad())
    };
    time("6 rounds + OT (from the proxies of a full forward)", &|| {
        let (mut ip, mut pp) = (img_proxy.clone(), pt_proxy.clone());
        for r in 0..coarse.p2i_ca_layers.len() {
            ip = coarse.p2i_ca_layers[r].forward(ip, pp.clone());
            pp = coarse.i2p_ca_layers[r].forward(pp, ip.clone());
            ip = coarse.img_sa_layers[r].forward(ip.clone(), ip);
            pp = coarse.pt_sa_layers[r].forward(pp.clone(), pp);
        }
        let s = ip.matmul(pp.swap_dims(1, 2));
        cfi2p_kernels::log_optimal_transport(s, coarse.bin_score.val(), coarse.sinkhorn_iters)
    });
    time("whole coarse forward", &|| {
        coarse
            .forward(CoarseInput {
                img: img.clone(),
                pc: rep(x.pc.clone()),
                node: rep(x.node.clone()),
                pt2node: Tensor::cat(vec![x.pt2node.clone(); b], 0).autodiff(),
                node2proxy: Tensor::cat(vec![x.node2proxy.clone(); b], 0).autodiff(),
            })
            .log_assign
    });
}

fn bench_train(
    config: &FineI2PConfig,
    input: &FineInput,
    device: &Device,
    train_batches: &[usize],
    runs: usize,
) {
    if std::env::args().any(|a| a == "--breakdown") {
        train_breakdown(config, input, device, train_batches[0]);
    }
    // coarse training step as the trainer runs it (spec §4.1): forward, backward, Adam with
    // L2 decay 1e-6 and value clipping 1.0
    let ad = device.clone().autodiff();
    for &b in train_batches {
        let rep = |t: Tensor<3>| Tensor::cat(vec![t; b], 0);
        let x = &input.coarse;
        let batch = CoarseInput {
            img: Tensor::cat(vec![x.img.clone(); b], 0).autodiff(),
            pc: rep(x.pc.clone()).autodiff(),
            node: rep(x.node.clone()).autodiff(),
            pt2node: Tensor::cat(vec![x.pt2node.clone(); b], 0).autodiff(),
            node2proxy: Tensor::cat(vec![x.node2proxy.clone(); b], 0).autodiff(),
        };
        let coarse = config.coarse.clone().init(&ad);
        let what = format!("step B = {b}");
        let (_, times) = timed_steps(coarse, 1e-3, runs, &what, |m, _| {
            m.forward(batch.clone()).log_assign.mean()
        });
        times.report(&format!("coarse training step B = {b}"), b);
        println!("peak RSS after B = {b}: {:.0} MiB", peak_rss_mib());
    }
}
