//! The test protocol (spec §5): per pair, the test-time correspondences, the pose from the
//! geometry crate's solver, IR at each τ_d, RTE / RRE and success; then the paper's tables
//! (Table 1 IR/FMR, Table 2 RR and RTE/RRE over successes, with the no-motion and oracle
//! baselines of [`crate::baselines`] on the same pairs, Table 3 time and memory),
//! `summary.json`, `pairs.csv` and curve PNGs.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::prelude::*;
use cfi2p_data::kitti::Split;
use cfi2p_geometry::frames::{Camera, Perturbed};
use cfi2p_geometry::metrics::{
    MetricThresholds, PairRecord, PoseErrors, PoseSummary, RegistrationSummary, inlier_ratio,
    is_success, pose_errors,
};
use cfi2p_geometry::pnp::RansacParams;
use cfi2p_geometry::pnp::ransac::{count_inliers, solve_pnp_ransac_f32};
use cfi2p_geometry::{PinholeCamera, Rigid3};
use cfi2p_model::Backend;
use cfi2p_model::fine::{FineI2P, FineI2PConfig};
use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::baselines::{self, PerturbationSize};
use crate::checkpoint;
use crate::config::{ExperimentConfig, RefineSelect};
use crate::error::{Result, TrainError};
use crate::report::{Series, line_plot};
use crate::trainer::{batcher, open_split};

/// One evaluated pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairResult {
    /// Dataset index.
    pub index: usize,
    /// Sample id (sequence / frame / camera).
    pub id: String,
    /// Correspondences handed to PnP.
    pub num_correspondences: usize,
    /// IR at each τ_d.
    pub inlier_ratios: Vec<f64>,
    /// Pose errors, `None` when PnP failed.
    pub errors: Option<PoseErrors>,
    /// Why PnP failed.
    pub pnp_error: Option<String>,
    /// RANSAC inliers (of the first pass).
    pub pnp_inliers: usize,
    /// The refinement pass whose pose the errors are of (0: the first; `refine_select`).
    pub refine_pass: usize,
    /// Per refinement pass, the matches `[evaluation] refine_view_margin_px` dropped (0 without
    /// the filter; empty when the first pass found no pose).
    pub refine_view_dropped: Vec<usize>,
    /// RTE < τ_t and RRE < τ_r.
    pub success: bool,
    /// The pair's perturbation.
    pub perturbation: PerturbationSize,
    /// Errors of the no-motion pose.
    pub no_motion: PoseErrors,
    /// Errors of the oracle (GT correspondences, as many as the model's), `None` when it has no
    /// pose.
    pub oracle: Option<PoseErrors>,
    /// Loading and preprocessing, ms.
    pub data_ms: f64,
    /// Network forward and extraction, ms.
    pub network_ms: f64,
    /// PnP, ms.
    pub pnp_ms: f64,
    /// What PnP was given and found, kept with `EvalRun::keep_matches` (`--write-matches`).
    #[serde(skip)]
    pub matches: Option<PairMatches>,
}

/// One pair's correspondences with their truth, for inspecting a failure
/// (`matches/<index>.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairMatches {
    /// Sample id.
    pub id: String,
    /// `[fx, fy, cx, cy]` of the 1/4-scale grid the pixels are on.
    pub intrinsics: [f64; 4],
    /// Ground-truth pose, perturbed → camera, row-major 4×4.
    pub gt_pose: [[f64; 4]; 4],
    /// The pose PnP found from these matches, `None` when it failed.
    pub pose: Option<[[f64; 4]; 4]>,
    /// The pose `[evaluation] refine_passes` and `refine_select` give (`None` without
    /// refinement), the one the pair's errors are of.
    pub refined_pose: Option<[[f64; 4]; 4]>,
    /// 3-D points in the perturbed frame.
    pub pts3d: Vec<[f32; 3]>,
    /// Predicted pixels (1/4 scale).
    pub pts2d: Vec<[f32; 2]>,
    /// Ground-truth pixels of the same points.
    pub gt_pts2d: Vec<[f32; 2]>,
    /// Confidence of each match.
    pub scores: Vec<f32>,
    /// The coarse candidate (proxy–patch pair) each match came from.
    pub candidates: Vec<usize>,
    /// Indices of PnP's inliers.
    pub inliers: Vec<usize>,
}

fn rows(m: &nalgebra::Matrix4<f64>) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// Mean time per pair of each stage, ms (Table 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Loading and preprocessing.
    pub data_ms: f64,
    /// Network forward (coarse + fine) and correspondence extraction.
    pub network_ms: f64,
    /// PnP RANSAC.
    pub pnp_ms: f64,
    /// Network + PnP.
    pub registration_ms: f64,
}

/// The baseline rows of Table 2 ([`crate::baselines`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Baselines {
    /// The identity pose.
    pub no_motion: PoseSummary,
    /// PnP on ground-truth correspondences.
    pub oracle: PoseSummary,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// The paper's metrics.
    pub metrics: RegistrationSummary,
    /// The no-motion and oracle rows on the same pairs.
    pub baselines: Baselines,
    /// Time per pair.
    pub timing: Timing,
    /// Peak resident memory of the process (VmHWM), MiB; `None` where `/proc` is absent.
    pub peak_rss_mib: Option<f64>,
    /// Mean correspondences per pair.
    pub mean_correspondences: f64,
    /// The checkpoint, or `None` for an untrained model.
    pub checkpoint: Option<PathBuf>,
    /// PnP method.
    pub pnp: String,
    /// Backend.
    pub backend: String,
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// The checkpoint (folder, stage folder or run folder); `None`: the untrained model
    /// initialised with `[train] seed`.
    pub checkpoint: Option<PathBuf>,
    /// Output folder (created).
    pub out_dir: PathBuf,
    /// Override of `[evaluation] pnp`.
    pub pnp: Option<cfi2p_geometry::pnp::PnpMethod>,
    /// Override of `[evaluation] max_pairs`.
    pub max_pairs: Option<usize>,
    /// Backend.
    pub backend: Backend,
    /// Print nothing.
    pub quiet: bool,
    /// Also write each pair's correspondences, truth and inliers to `matches/<index>.json`.
    pub write_matches: bool,
}

fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Loads the fine model of a checkpoint (checked against the config's sizes), or the untrained
/// one.
pub fn load_fine(
    config: &ExperimentConfig,
    checkpoint: Option<&Path>,
    device: &Device,
) -> Result<FineI2P> {
    let model_cfg = config.model_config().map_err(TrainError::Other)?;
    match checkpoint {
        Some(path) => {
            let dir = checkpoint::resolve(path)?;
            let (model, _) =
                checkpoint::load_model(&dir, Some(&model_cfg), |c: &FineI2PConfig| c.init(device))?;
            Ok(model)
        }
        None => {
            device.seed(config.train.seed);
            Ok(model_cfg.init(device))
        }
    }
}

/// Salt of the oracle's point draws (apart from the model's sampling seeds).
const ORACLE_SALT: u64 = 0x0ac1e;

/// The outcome of [`refine`].
pub(crate) struct Refined<A> {
    /// The selected pose (`[evaluation] refine_select`).
    pub(crate) pose: Rigid3<A, Camera>,
    /// Which pose that is: 0 the first, k the k-th pass's.
    pub(crate) pass: usize,
    /// Network and PnP time of the passes, ms.
    pub(crate) network_ms: f64,
    pub(crate) pnp_ms: f64,
    /// Per pass, the matches the view filter dropped.
    pub(crate) view_dropped: Vec<usize>,
}

/// `[evaluation] refine_passes` of test-time refinement, for `cfi2p-eval` and `cfi2p-register`:
/// the network again on `sample`'s cloud moved by the current pose (a nearly aligned pair;
/// whether that helps depends on the model, see the README), the new pose composed with it. A
/// pass that finds no pose keeps the previous one. `A` is the frame of `sample`'s cloud;
/// `first_pts3d`/`first_pts2d` are the matches `first` was solved from.
#[allow(clippy::too_many_arguments)]
pub(crate) fn refine<A>(
    model: &FineI2P,
    config: &ExperimentConfig,
    sample: &cfi2p_data::Sample,
    device: &Device,
    ransac: &RansacParams,
    seed: u64,
    first: Rigid3<A, Camera>,
    (first_pts3d, first_pts2d): (&[[f32; 3]], &[[f32; 2]]),
) -> Result<Refined<A>> {
    let passes = config.evaluation.refine_passes;
    let mut refined =
        Refined { pose: first, pass: 0, network_ms: 0.0, pnp_ms: 0.0, view_dropped: Vec::new() };
    if passes == 0 {
        return Ok(refined);
    }
    // every pass's matches, their points mapped back into `A`: the vote of the selection
    let mut pool: Vec<([f32; 3], [f32; 2])> =
        first_pts3d.iter().copied().zip(first_pts2d.iter().copied()).collect();
    let mut poses = vec![first];
    let mut current = first;
    for _ in 0..passes {
        let moved: Rigid3<Perturbed, Perturbed> = current.reframe();
        let t = Instant::now();
        let batch = batcher(config)?.try_batch(vec![sample.with_cloud_moved(&moved)], device)?;
        let (_, ex) = model.correspondences(batch.input, config.evaluation.count_rule, seed);
        let t_pnp = Instant::now();
        let found = ex.pts2d.len();
        let (pts3d, pts2d) = match config.evaluation.refine_view_margin_px {
            Some(margin) => {
                let grid = [sample.grid_width, sample.grid_height];
                in_view(&ex.pts3d, &ex.pts2d, &sample.intrinsics, grid, margin)
            }
            None => (ex.pts3d, ex.pts2d),
        };
        refined.view_dropped.push(found - pts2d.len());
        if let Ok(sol) = solve_pnp_ransac_f32(&pts3d, &pts2d, &sample.intrinsics, ransac) {
            current = Rigid3::<A, Camera>::from_isometry(sol.pose) * moved.reframe::<A, A>();
        }
        refined.pnp_ms += t_pnp.elapsed().as_secs_f64() * 1e3;
        refined.network_ms += (t_pnp - t).as_secs_f64() * 1e3;
        let back = moved.inverse().transform_points_f32(&pts3d);
        pool.extend(back.into_iter().zip(pts2d));
        poses.push(current);
    }
    refined.pass = match config.evaluation.refine_select {
        RefineSelect::Last => passes,
        RefineSelect::Consensus => {
            let t = Instant::now();
            let support: Vec<usize> = poses
                .iter()
                .map(|p| consensus(p, &pool, &sample.intrinsics, ransac.threshold_px))
                .collect();
            refined.pnp_ms += t.elapsed().as_secs_f64() * 1e3;
            best_supported(&support)
        }
    };
    refined.pose = poses[refined.pass];
    Ok(refined)
}

/// The matches whose point (in the frame of a pose that is nearly the camera's: a refinement
/// pass's moved cloud) is in front of the camera and projects at most `margin` pixels outside
/// the `[W, H]` grid (pixel centres `0..W`, so the grid spans `-0.5..W - 0.5`).
fn in_view(
    pts3d: &[[f32; 3]],
    pts2d: &[[f32; 2]],
    camera: &PinholeCamera,
    [w, h]: [usize; 2],
    margin: f64,
) -> (Vec<[f32; 3]>, Vec<[f32; 2]>) {
    let [w, h] = [w as f64, h as f64];
    let inside = |v: f64, size: f64| v >= -0.5 - margin && v <= size - 0.5 + margin;
    pts3d
        .iter()
        .zip(pts2d)
        .filter(|(p, _)| {
            let p = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            camera.project_in_front(&p).is_some_and(|uv| inside(uv.x, w) && inside(uv.y, h))
        })
        .map(|(p, uv)| (*p, *uv))
        .unzip()
}

/// The index of the largest support, the earliest among equals: a later pass must explain
/// strictly more to replace the pose before it.
fn best_supported(support: &[usize]) -> usize {
    (0..support.len()).fold(0, |best, k| if support[k] > support[best] { k } else { best })
}

/// How many of `pool`'s matches (a point in `A`, a pixel) `pose` explains, by PnP's own inlier
/// rule ([`count_inliers`]).
fn consensus<A>(
    pose: &Rigid3<A, Camera>,
    pool: &[([f32; 3], [f32; 2])],
    camera: &PinholeCamera,
    threshold_px: f64,
) -> usize {
    let world: Vec<_> =
        pool.iter().map(|(p, _)| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)).collect();
    let pixels: Vec<_> =
        pool.iter().map(|(_, uv)| Point2::new(uv[0] as f64, uv[1] as f64)).collect();
    count_inliers(&world, &pixels, camera, &pose.to_isometry(), threshold_px)
}

/// Evaluates one pair with an evaluation-mode model.
fn evaluate_pair(
    model: &FineI2P,
    config: &ExperimentConfig,
    dataset: &cfi2p_data::dataset::Dataset,
    index: usize,
    device: &Device,
    ransac: &RansacParams,
    keep_matches: bool,
) -> Result<PairResult> {
    let rule = config.evaluation.count_rule;
    let t0 = Instant::now();
    let sample = dataset.get(index, 0).map_err(TrainError::Data)?;
    let batch = batcher(config)?.try_batch(vec![sample.clone()], device)?;
    let data_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let seed = cfi2p_data::dataset::sample_seed(config.train.seed, None, index);
    let (out, ex) = model.correspondences(batch.input, rule, seed);
    let n = out.sampling.point_xy.dims()[2];
    let gt_xy: Vec<f32> = out
        .sampling
        .point_xy
        .clone()
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("floats");
    let mut network_ms = t1.elapsed().as_secs_f64() * 1e3;
    let pred: Vec<[f64; 2]> = ex.pts2d.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
    let gt: Vec<[f64; 2]> = ex
        .corr_cand
        .iter()
        .zip(&ex.corr_slot)
        .map(|(&c, &j)| [gt_xy[c * 2 * n + j] as f64, gt_xy[c * 2 * n + n + j] as f64])
        .collect();
    let thresholds = &config.evaluation.thresholds;
    let inlier_ratios = thresholds
        .tau_d_px
        .iter()
        .map(|&t| inlier_ratio(&pred, &gt, t))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let t2 = Instant::now();
    let solved = solve_pnp_ransac_f32(&ex.pts3d, &ex.pts2d, &sample.intrinsics, ransac);
    let mut pnp_ms = t2.elapsed().as_secs_f64() * 1e3;
    let (mut pose, pnp_error, inliers) = match solved {
        Ok(sol) => (Some(Rigid3::<Perturbed, Camera>::from_isometry(sol.pose)), None, sol.inliers),
        Err(e) => (None, Some(e.to_string()), Vec::new()),
    };
    let first_pose = pose;
    let (mut refine_pass, mut refine_view_dropped) = (0, Vec::new());
    if let Some(first) = first_pose {
        let first_matches = (&ex.pts3d[..], &ex.pts2d[..]);
        let refined = refine(model, config, &sample, device, ransac, seed, first, first_matches)?;
        pose = Some(refined.pose);
        refine_pass = refined.pass;
        refine_view_dropped = refined.view_dropped;
        network_ms += refined.network_ms;
        pnp_ms += refined.pnp_ms;
    }
    let errors = pose.as_ref().map(|p| pose_errors(p, &sample.gt_pose));
    let success = errors.as_ref().is_some_and(|e| is_success(e, thresholds));
    let oracle_seed =
        cfi2p_data::dataset::sample_seed(config.train.seed ^ ORACLE_SALT, None, index);
    let oracle = baselines::oracle(&sample, ex.pts3d.len(), ransac, oracle_seed).ok();
    let id = &sample.id;
    let id = format!("{}/{}/{}", id.sequence, id.frame, id.camera);
    let k = &sample.intrinsics;
    let matches = keep_matches.then(|| PairMatches {
        id: id.clone(),
        intrinsics: [k.fx, k.fy, k.cx, k.cy],
        gt_pose: rows(&sample.gt_pose.to_matrix4()),
        pose: first_pose.map(|p| rows(&p.to_matrix4())),
        refined_pose: pose
            .filter(|_| config.evaluation.refine_passes > 0)
            .map(|p| rows(&p.to_matrix4())),
        pts3d: ex.pts3d.clone(),
        pts2d: ex.pts2d.clone(),
        gt_pts2d: gt.iter().map(|p| [p[0] as f32, p[1] as f32]).collect(),
        scores: ex.scores.clone(),
        candidates: ex.corr_cand.clone(),
        inliers: inliers.clone(),
    });
    Ok(PairResult {
        index,
        id,
        num_correspondences: ex.pts3d.len(),
        inlier_ratios,
        errors,
        pnp_error,
        pnp_inliers: inliers.len(),
        refine_pass,
        refine_view_dropped,
        success,
        perturbation: PerturbationSize::of(&sample),
        no_motion: baselines::no_motion(&sample.gt_pose),
        oracle,
        data_ms,
        network_ms,
        pnp_ms,
        matches,
    })
}

/// Runs the evaluation and writes `summary.json`, `pairs.csv` and the curves into
/// `options.out_dir`.
pub fn evaluate(
    config: &ExperimentConfig,
    options: &EvalOptions,
) -> Result<(EvalSummary, Vec<PairResult>)> {
    let device = options.backend.device()?;
    let model = load_fine(config, options.checkpoint.as_deref(), &device)?.valid();
    // an output that cannot be written fails now, not after the whole evaluation (and after
    // the checkpoint: the default output is inside it)
    let out = &options.out_dir;
    std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
    let split: Split = config.evaluation.split.into();
    let dataset = open_split(config, split)?;
    let n =
        dataset.len().min(options.max_pairs.or(config.evaluation.max_pairs).unwrap_or(usize::MAX));
    let mut ransac = config.evaluation.ransac();
    if let Some(method) = options.pnp {
        ransac.method = method;
    }
    let run = EvalRun {
        dataset: &dataset,
        n,
        ransac,
        backend: options.backend,
        quiet: options.quiet,
        keep_matches: options.write_matches,
    };
    let (mut summary, pairs) = evaluate_model(&model, config, &run, &device)?;
    summary.checkpoint = options.checkpoint.clone();
    write_outputs(&options.out_dir, &summary, &pairs, &config.evaluation.thresholds)?;
    if options.write_matches {
        write_matches(&options.out_dir.join("matches"), &pairs)?;
    }
    if !options.quiet {
        println!("{}", tables(&summary));
    }
    Ok((summary, pairs))
}

/// What [`evaluate_model`] runs on.
#[derive(Debug)]
pub struct EvalRun<'a> {
    /// The split.
    pub dataset: &'a cfi2p_data::dataset::Dataset,
    /// Its first `n` pairs.
    pub n: usize,
    /// The solver's settings.
    pub ransac: RansacParams,
    /// The backend `device` belongs to (for the summary).
    pub backend: Backend,
    /// Print nothing.
    pub quiet: bool,
    /// Keep each pair's [`PairMatches`] in its result.
    pub keep_matches: bool,
}

/// The test protocol on the first `run.n` pairs of `run.dataset` with an evaluation-mode model:
/// the summary (its `checkpoint` unset) and the pairs, no files written.
pub fn evaluate_model(
    model: &FineI2P,
    config: &ExperimentConfig,
    run: &EvalRun<'_>,
    device: &Device,
) -> Result<(EvalSummary, Vec<PairResult>)> {
    let n = run.n;
    if n == 0 {
        return Err(TrainError::Other(
            "no pairs to evaluate (empty split or max_pairs = 0)".into(),
        ));
    }
    let mut pairs = Vec::with_capacity(n);
    for index in 0..n {
        let pair = evaluate_pair(
            model,
            config,
            run.dataset,
            index,
            device,
            &run.ransac,
            run.keep_matches,
        )?;
        if !run.quiet {
            println!(
                "pair {index}/{n} {}: {} corr, IR@{} {:.3}, {}",
                pair.id,
                pair.num_correspondences,
                config.evaluation.thresholds.tau_d_px.last().copied().unwrap_or(0.0),
                pair.inlier_ratios.last().copied().unwrap_or(0.0),
                match (&pair.errors, &pair.pnp_error) {
                    (Some(e), _) => format!("RTE {:.3} m RRE {:.3}°", e.rte_m, e.rre_deg),
                    (None, Some(e)) => format!("no pose ({e})"),
                    _ => "no pose".into(),
                }
            );
        }
        pairs.push(pair);
    }
    let thresholds = &config.evaluation.thresholds;
    let records: Vec<PairRecord> = pairs
        .iter()
        .map(|p| PairRecord { inlier_ratios: p.inlier_ratios.clone(), errors: p.errors })
        .collect();
    let metrics = RegistrationSummary::from_pairs(&records, thresholds)?;
    let mean = |f: fn(&PairResult) -> f64| pairs.iter().map(f).sum::<f64>() / n as f64;
    let timing = Timing {
        data_ms: mean(|p| p.data_ms),
        network_ms: mean(|p| p.network_ms),
        pnp_ms: mean(|p| p.pnp_ms),
        registration_ms: mean(|p| p.network_ms + p.pnp_ms),
    };
    let pose_summary = |f: fn(&PairResult) -> Option<PoseErrors>| {
        PoseSummary::from_errors(&pairs.iter().map(f).collect::<Vec<_>>(), thresholds)
            .map_err(TrainError::from)
    };
    let baselines = Baselines {
        no_motion: pose_summary(|p| Some(p.no_motion))?,
        oracle: pose_summary(|p| p.oracle)?,
    };
    let summary = EvalSummary {
        metrics,
        baselines,
        timing,
        peak_rss_mib: peak_rss_mib(),
        mean_correspondences: mean(|p| p.num_correspondences as f64),
        checkpoint: None,
        pnp: run.ransac.method.to_string(),
        backend: run.backend.to_string(),
    };
    Ok((summary, pairs))
}

/// The paper's tables as text.
pub fn tables(s: &EvalSummary) -> String {
    let m = &s.metrics;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "Table 1 — inlier ratio / feature-match recall (τ_m = {}), {} pairs",
        m.thresholds.tau_m, m.pose.n_pairs
    );
    let _ = writeln!(t, "| τ_d (px, 1/4 scale) | IR (%) | FMR (%) |\n|---|---|---|");
    for i in &m.inliers {
        let _ = writeln!(
            t,
            "| {} | {:.2} | {:.2} |",
            i.tau_d_px,
            100.0 * i.mean_inlier_ratio,
            100.0 * i.feature_match_recall
        );
    }
    let ms = |v: &Option<cfi2p_geometry::metrics::MeanStd>| {
        v.map_or("—".to_string(), |v| format!("{:.3} ± {:.3}", v.mean, v.std))
    };
    let _ = writeln!(
        t,
        "\nTable 2 — registration (RTE < {} m, RRE < {}°), PnP {}; RTE / RRE over the \
         successes, medians over all pairs",
        m.thresholds.tau_t_m, m.thresholds.tau_r_deg, s.pnp
    );
    let _ = writeln!(
        t,
        "| | RR (%) | RTE (m) | RRE (°) | median RTE (m) | median RRE (°) | no pose |\n\
         |---|---|---|---|---|---|---|"
    );
    let median = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.3}"));
    for (name, p) in
        [("model", &m.pose), ("no_motion", &s.baselines.no_motion), ("oracle", &s.baselines.oracle)]
    {
        let _ = writeln!(
            t,
            "| {name} | {:.2} | {} | {} | {} | {} | {} |",
            100.0 * p.registration_recall,
            ms(&p.rte_m),
            ms(&p.rre_deg),
            median(p.median_rte_m),
            median(p.median_rre_deg),
            p.n_no_pose
        );
    }
    let _ = writeln!(t, "\nTable 3 — time per pair ({}), peak memory", s.backend);
    let _ = writeln!(
        t,
        "| data (ms) | network (ms) | PnP (ms) | total (ms) | peak RSS (MiB) |\n|---|---|---|---|---|"
    );
    let _ = writeln!(
        t,
        "| {:.1} | {:.1} | {:.1} | {:.1} | {} |",
        s.timing.data_ms,
        s.timing.network_ms,
        s.timing.pnp_ms,
        s.timing.registration_ms,
        s.peak_rss_mib.map_or("—".into(), |v| format!("{v:.0}"))
    );
    t
}

fn write_matches(dir: &Path, pairs: &[PairResult]) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
    for p in pairs {
        if let Some(m) = &p.matches {
            let json = serde_json::to_vec(m).expect("matches serialise");
            checkpoint::write_atomic(&dir.join(format!("{:04}.json", p.index)), &json)?;
        }
    }
    Ok(())
}

fn write_outputs(
    dir: &Path,
    summary: &EvalSummary,
    pairs: &[PairResult],
    th: &MetricThresholds,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
    let json = serde_json::to_vec_pretty(summary).expect("summary serialises");
    checkpoint::write_atomic(&dir.join("summary.json"), &json)?;
    let mut csv = String::from("index,id,num_correspondences");
    for t in &th.tau_d_px {
        let _ = write!(csv, ",ir_{t}");
    }
    csv.push_str(
        ",rte_m,rre_deg,rre_geodesic_deg,success,pnp_inliers,data_ms,network_ms,pnp_ms,pnp_error,\
         perturbation_yaw_deg,perturbation_translation_m,no_motion_rte_m,no_motion_rre_deg,\
         oracle_rte_m,oracle_rre_deg,refine_pass,refine_view_dropped\n",
    );
    for p in pairs {
        let _ = write!(csv, "{},{},{}", p.index, p.id, p.num_correspondences);
        for ir in &p.inlier_ratios {
            let _ = write!(csv, ",{ir:.6}");
        }
        let e = |f: fn(&PoseErrors) -> f64| {
            p.errors.as_ref().map_or(String::new(), |e| format!("{:.6}", f(e)))
        };
        let oracle =
            |f: fn(&PoseErrors) -> f64| p.oracle.map_or(String::new(), |e| format!("{:.6}", f(&e)));
        let _ = writeln!(
            csv,
            ",{},{},{},{},{},{:.3},{:.3},{:.3},{},{:.4},{:.4},{:.6},{:.6},{},{},{},{}",
            e(|e| e.rte_m),
            e(|e| e.rre_deg),
            e(|e| e.rre_geodesic_deg),
            p.success,
            p.pnp_inliers,
            p.data_ms,
            p.network_ms,
            p.pnp_ms,
            p.pnp_error.as_deref().unwrap_or("").replace(',', ";"),
            p.perturbation.yaw_deg,
            p.perturbation.translation_m,
            p.no_motion.rte_m,
            p.no_motion.rre_deg,
            oracle(|e| e.rte_m),
            oracle(|e| e.rre_deg),
            p.refine_pass,
            p.refine_view_dropped.iter().sum::<usize>(),
        );
    }
    checkpoint::write_atomic(&dir.join("pairs.csv"), csv.as_bytes())?;
    curves(dir, pairs, th)
}

/// Fig. 5–6-style curves: IR vs τ_d (the IR of each pair re-measured at τ_d needs the
/// correspondences, so it is drawn at the configured τ_d), FMR vs τ_m, RR vs τ_t and τ_r, and
/// RTE / RRE histograms.
fn curves(dir: &Path, pairs: &[PairResult], th: &MetricThresholds) -> Result<()> {
    let n = pairs.len() as f64;
    let ir_pts: Vec<(f64, f64)> = th
        .tau_d_px
        .iter()
        .enumerate()
        .map(|(k, &t)| (t, pairs.iter().map(|p| p.inlier_ratios[k]).sum::<f64>() / n))
        .collect();
    line_plot(
        &dir.join("ir_vs_tau_d.png"),
        "IR vs τ_d",
        "τ_d (px at 1/4 scale)",
        "mean IR",
        &[Series { label: "IR".into(), points: ir_pts, color: 0 }],
    )?;
    let fmr: Vec<Series> = th
        .tau_d_px
        .iter()
        .enumerate()
        .map(|(k, &t)| Series {
            label: format!("τ_d = {t}"),
            points: (0..=20)
                .map(|i| {
                    let tm = i as f64 / 20.0;
                    (tm, pairs.iter().filter(|p| p.inlier_ratios[k] > tm).count() as f64 / n)
                })
                .collect(),
            color: k,
        })
        .collect();
    line_plot(&dir.join("fmr_vs_tau_m.png"), "FMR vs τ_m", "τ_m", "FMR", &fmr)?;
    let rr = |f: &dyn Fn(&PoseErrors, f64) -> bool, max: f64| -> Vec<(f64, f64)> {
        (0..=40)
            .map(|i| {
                let t = max * i as f64 / 40.0;
                (
                    t,
                    pairs.iter().filter(|p| p.errors.as_ref().is_some_and(|e| f(e, t))).count()
                        as f64
                        / n,
                )
            })
            .collect()
    };
    let tr = th.tau_r_deg;
    let tt = th.tau_t_m;
    line_plot(
        &dir.join("rr_vs_tau_t.png"),
        "RR vs τ_t",
        "τ_t (m)",
        "RR",
        &[Series {
            label: format!("τ_r = {tr}°"),
            points: rr(&|e, t| e.rte_m < t && e.rre_deg < tr, 2.0 * tt),
            color: 0,
        }],
    )?;
    line_plot(
        &dir.join("rr_vs_tau_r.png"),
        "RR vs τ_r",
        "τ_r (°)",
        "RR",
        &[Series {
            label: format!("τ_t = {tt} m"),
            points: rr(&|e, t| e.rre_deg < t && e.rte_m < tt, 2.0 * tr),
            color: 0,
        }],
    )?;
    let hist = |values: Vec<f64>, max: f64| -> Vec<(f64, f64)> {
        const BINS: usize = 20;
        let mut counts = [0usize; BINS];
        for v in values {
            counts[((v / max * BINS as f64) as usize).min(BINS - 1)] += 1;
        }
        counts
            .iter()
            .enumerate()
            .flat_map(|(i, &c)| {
                let (a, b) = (max * i as f64 / BINS as f64, max * (i + 1) as f64 / BINS as f64);
                [(a, c as f64), (b, c as f64)]
            })
            .collect()
    };
    let successes: Vec<&PoseErrors> =
        pairs.iter().filter(|p| p.success).filter_map(|p| p.errors.as_ref()).collect();
    line_plot(
        &dir.join("rte_hist.png"),
        "RTE of successful pairs",
        "RTE (m)",
        "pairs",
        &[Series {
            label: "RTE".into(),
            points: hist(successes.iter().map(|e| e.rte_m).collect(), tt),
            color: 0,
        }],
    )?;
    line_plot(
        &dir.join("rre_hist.png"),
        "RRE of successful pairs",
        "RRE (°)",
        "pairs",
        &[Series {
            label: "RRE".into(),
            points: hist(successes.iter().map(|e| e.rre_deg).collect(), tr),
            color: 1,
        }],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consensus_counts_matches_in_front_and_within_the_threshold() {
        let camera = PinholeCamera::new(40.0, 41.0, 32.0, 8.0);
        let pose: Rigid3<Perturbed, Camera> = Rigid3::new(
            nalgebra::Rotation3::from_euler_angles(0.02, -0.3, 0.01),
            nalgebra::Vector3::new(0.4, -0.2, 1.5),
        );
        let threshold_px = 1.5;
        let mut pool = Vec::new();
        // point k sits at reprojection error 0.3·k + 0.1 px: 0..=4 within 1.5 px, 5..=8 beyond
        for k in 0..9 {
            let p = Point3::new(k as f64 - 4.0, 0.5 * k as f64 - 1.0, 9.0 + k as f64);
            let uv = camera.project(&pose.transform_point(&p));
            let off = 0.3 * k as f64 + 0.1;
            pool.push(([p.x as f32, p.y as f32, p.z as f32], [(uv.x + off) as f32, uv.y as f32]));
        }
        assert_eq!(consensus(&pose, &pool, &camera, threshold_px), 5);
        // a point behind the camera whose projection lands on its pixel does not count
        let q = pose.inverse().transform_point(&Point3::new(1.0, 2.0, -6.0));
        let uv = camera.project(&Point3::new(1.0, 2.0, -6.0));
        pool.push(([q.x as f32, q.y as f32, q.z as f32], [uv.x as f32, uv.y as f32]));
        assert_eq!(consensus(&pose, &pool, &camera, threshold_px), 5);
        // a pose shifted against the offsets (−0.5 m in x: 1–2 px further off) explains fewer
        let moved: Rigid3<Perturbed, Camera> =
            Rigid3::new(pose.rotation, pose.translation - nalgebra::Vector3::new(0.5, 0.0, 0.0));
        assert!(consensus(&moved, &pool, &camera, threshold_px) < 5);
    }

    #[test]
    fn in_view_keeps_points_in_front_within_the_margin() {
        // fx = fy = 10, principal point (4, 2) on an 8 × 5 grid (spans -0.5..7.5, -0.5..4.5)
        let camera = PinholeCamera::new(10.0, 10.0, 4.0, 2.0);
        let at = |u: f32, v: f32, z: f32| [(u - 4.0) * z / 10.0, (v - 2.0) * z / 10.0, z];
        let pts3d = [
            at(3.0, 2.0, 5.0),  // centre
            at(7.4, 4.4, 2.0),  // inside, by the far corner
            at(8.2, 2.0, 3.0),  // 0.7 px right of the grid
            at(3.0, -1.8, 4.0), // 1.3 px above
            at(-2.0, 2.0, 1.0), // 1.5 px left
            [0.0, 0.0, -3.0],   // behind the camera
        ];
        let pts2d: Vec<[f32; 2]> = (0..pts3d.len()).map(|i| [i as f32, 0.5]).collect();
        let kept = |margin| {
            let (p, uv) = in_view(&pts3d, &pts2d, &camera, [8, 5], margin);
            assert_eq!(p.len(), uv.len());
            // each kept point keeps its own pixel
            assert!(p.iter().zip(&uv).all(|(p, uv)| pts3d[uv[0] as usize] == *p));
            uv.iter().map(|uv| uv[0] as usize).collect::<Vec<_>>()
        };
        assert_eq!(kept(0.0), vec![0, 1]);
        assert_eq!(kept(1.0), vec![0, 1, 2]);
        assert_eq!(kept(1.4), vec![0, 1, 2, 3]);
        assert_eq!(kept(100.0), vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn a_later_pass_must_explain_strictly_more() {
        assert_eq!(best_supported(&[7]), 0);
        assert_eq!(best_supported(&[7, 7, 6]), 0);
        assert_eq!(best_supported(&[7, 9, 9, 8]), 1);
        assert_eq!(best_supported(&[3, 4, 5]), 2);
    }

    #[test]
    fn an_unwritable_output_fails_before_the_evaluation() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/test-tiny.toml");
        let config = ExperimentConfig::from_file(&file).unwrap();
        // a folder under a regular file cannot be created, even by root; with no pairs to
        // evaluate, an evaluation that ran first would fail on those instead
        let options = EvalOptions {
            checkpoint: None,
            out_dir: file.join("eval"),
            pnp: None,
            max_pairs: Some(0),
            backend: Backend::Flex,
            quiet: true,
            write_matches: false,
        };
        let err = evaluate(&config, &options).unwrap_err().to_string();
        assert!(err.contains("test-tiny.toml/eval") && err.contains("Not a directory"), "{err}");
    }
}
