//! End-to-end runs of the training library on `configs/test-tiny.toml` (tiny synthetic scenes,
//! a few steps per stage): train, resume, fine stage on the frozen coarse network, export,
//! register, evaluate, and the errors users meet first. One run is trained once and shared.

use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, OnceLock};

use burn::module::Module;
use cfi2p_geometry::Rigid3;
use cfi2p_geometry::frames::{Camera, Lidar};
use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::checkpoint;
use cfi2p_train::config::RefineSelect;
use cfi2p_train::eval::{EvalOptions, evaluate};
use cfi2p_train::trainer::{StageOutcome, TrainOptions, create_run, train_coarse, train_fine};

fn workspace() -> PathBuf {
    cfi2p_testkit::workspace_root()
}

fn tiny_config(tag: &str) -> (ExperimentConfig, PathBuf, PathBuf) {
    let file = workspace().join("configs/test-tiny.toml");
    let mut config = ExperimentConfig::from_file(&file).unwrap();
    let out = std::env::temp_dir().join(format!("cfi2p-e2e-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    config.output.dir = out.clone();
    (config, file, out)
}

const QUIET: TrainOptions =
    TrainOptions { stop_after_step: None, quiet: true, nan_at_steps: Vec::new() };

#[test]
fn every_config_parses() {
    let dir = workspace().join("configs");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            ExperimentConfig::from_file(&path).unwrap_or_else(|e| panic!("{e}"));
            seen += 1;
        }
    }
    assert!(seen >= 4, "only {seen} configs in {}", dir.display());
}

#[test]
fn a_misspelled_key_names_the_key_and_the_file() {
    let text = std::fs::read_to_string(workspace().join("configs/test-tiny.toml")).unwrap();
    let bad = text.replace("val_every_steps = 3", "val_evry_steps = 3");
    assert_ne!(bad, text);
    let path = std::env::temp_dir().join(format!("cfi2p-typo-{}.toml", std::process::id()));
    std::fs::write(&path, bad).unwrap();
    let err = ExperimentConfig::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("val_evry_steps") && err.contains("cfi2p-typo-"), "{err}");
    std::fs::remove_file(&path).ok();
}

/// One coarse + fine run of `configs/test-tiny.toml`, trained once and shared by the tests
/// below (each checks one part, so a failure names it).
struct TrainedRun {
    config: ExperimentConfig,
    file: PathBuf,
    out: PathBuf,
    run: PathBuf,
    coarse: StageOutcome,
    fine: StageOutcome,
}

/// The shared run; the first test to ask trains it.
fn trained_run() -> &'static TrainedRun {
    static RUN: OnceLock<TrainedRun> = OnceLock::new();
    RUN.get_or_init(|| {
        let (config, file, out) = tiny_config("train");
        let run = create_run(&config, &file).unwrap();
        let coarse = train_coarse(&run, Backend::Flex, &QUIET).unwrap();
        let fine = train_fine(&run, Backend::Flex, &QUIET).unwrap();
        TrainedRun { config, file, out, run, coarse, fine }
    })
}

/// The tests share the device's seeded generator, and the resume test needs its draws
/// undisturbed: they take turns.
fn one_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[test]
fn coarse_training_validates_at_step_0_and_writes_the_run_files() {
    let _turn = one_at_a_time();
    let TrainedRun { run, coarse: a, .. } = trained_run();
    assert_eq!(a.steps_done, a.total_steps);
    assert_eq!(a.train_losses.len(), a.total_steps);
    assert!(a.train_losses.iter().all(|(_, l)| l.is_finite()));
    assert_eq!(a.val_losses.first().map(|v| v.0), Some(0), "validation at step 0");
    for file in ["config.toml", "run.json", "metrics.jsonl", "loss.png"] {
        assert!(run.join(file).is_file(), "{file} missing");
    }
}

#[test]
fn every_train_line_counts_the_steps_device_to_host_reads() {
    let _turn = one_at_a_time();
    let TrainedRun { run, .. } = trained_run();
    let lines = cfi2p_train::report::read_jsonl(&run.join("metrics.jsonl")).unwrap();
    let reads = |stage: &str| -> Vec<Option<u64>> {
        lines
            .iter()
            .filter(|l| l.kind == "train" && l.stage == stage)
            .map(|l| l.host_reads)
            .collect()
    };
    let (coarse, fine) = (reads("coarse"), reads("fine"));
    assert!(!coarse.is_empty() && !fine.is_empty());
    // a coarse step reads its loss and the stacked gradient sums, nothing else
    assert!(coarse.iter().all(|r| *r == Some(2)), "{coarse:?}");
    // a fine step also reads what its host-side sampling and targets need: the same every step
    assert!(fine.iter().all(|r| *r == fine[0] && r.is_some_and(|r| r > 2)), "{fine:?}");
    assert!(lines.iter().filter(|l| l.kind != "train").all(|l| l.host_reads.is_none()));
}

#[test]
fn a_resumed_run_gives_the_uninterrupted_losses() {
    let _turn = one_at_a_time();
    let TrainedRun { config, file, coarse: a, .. } = trained_run();
    // the same run killed after step 3, then resumed: the next losses are the same
    let run_b = create_run(config, file).unwrap();
    let stop = TrainOptions { stop_after_step: Some(3), ..QUIET };
    let b1 = train_coarse(&run_b, Backend::Flex, &stop).unwrap();
    assert_eq!(b1.steps_done, 3);
    let b2 = train_coarse(&run_b, Backend::Flex, &QUIET).unwrap();
    assert_eq!(b2.train_losses.first().map(|x| x.0), Some(4));
    let resumed: Vec<f32> = b1.train_losses.iter().chain(&b2.train_losses).map(|x| x.1).collect();
    let straight: Vec<f32> = a.train_losses.iter().map(|x| x.1).collect();
    assert_eq!(resumed, straight, "resumed losses differ from the uninterrupted run");
}

#[test]
fn the_fine_stage_keeps_the_coarse_network_and_records_registration() {
    let _turn = one_at_a_time();
    let TrainedRun { config, run: run_a, fine: f, .. } = trained_run();
    assert_eq!(f.steps_done, f.total_steps);
    assert!(f.train_losses.iter().all(|(_, l)| l.is_finite() && *l > 0.0));
    let device = Backend::Flex.device().unwrap();
    let coarse_dir = checkpoint::resolve(&run_a.join("coarse")).unwrap();
    let (coarse, _) = checkpoint::load_model(
        &coarse_dir,
        None::<&cfi2p_model::CoarseI2PConfig>,
        |c: &cfi2p_model::CoarseI2PConfig| c.init(&device),
    )
    .unwrap();
    let fine = cfi2p_train::eval::load_fine(config, Some(run_a), &device).unwrap();
    // the test protocol ran at fine step 0, every step and at the end, on the run's clock
    let registration =
        cfi2p_train::report::read_registration(&run_a.join("registration.jsonl")).unwrap();
    let steps: Vec<usize> = registration.iter().map(|r| r.step).collect();
    assert_eq!(steps, (0..=f.total_steps).collect::<Vec<_>>());
    assert!(registration.windows(2).all(|w| w[0].elapsed_s < w[1].elapsed_s));
    let coarse_state = checkpoint::load_state(&coarse_dir).unwrap();
    assert!(registration[0].elapsed_s > coarse_state.elapsed_s, "the fine clock continues");
    assert!(registration.iter().all(|r| r.n_pairs == 2 && r.oracle_rr >= r.no_motion_rr));
    assert!(run_a.join("registration.png").is_file());
    // `best = "last"`: the fine stage's best pointer follows its last validated checkpoint
    let pointer = |name: &str| checkpoint::read_pointer(&run_a.join("fine").join(name)).unwrap();
    assert_eq!(
        (pointer("best.json").step, pointer("last.json").step),
        (f.total_steps, f.total_steps)
    );
    let a_bin = coarse.bin_score.val().into_data();
    let b_bin = fine.coarse_model.bin_score.val().into_data();
    assert_eq!(a_bin, b_bin, "the coarse model changed during the fine stage");
}

#[test]
fn export_then_import_gives_identical_correspondences() {
    let _turn = one_at_a_time();
    let TrainedRun { config, out, run, .. } = trained_run();
    let device = Backend::Flex.device().unwrap();
    let fine = cfi2p_train::eval::load_fine(config, Some(run), &device).unwrap();
    // export under the PyTorch names, import back: identical outputs
    let st = out.join("fine.safetensors");
    let tensors = cfi2p_train::export::to_pytorch(&fine).unwrap();
    cfi2p_train::export::write_safetensors(&tensors, &st).unwrap();
    let model_cfg = config.model_config().unwrap();
    let (back, report) =
        cfi2p_train::export::import_state_dict(&st, &model_cfg, &device, None, true).unwrap();
    assert!(report.is_complete(), "{report:?}");
    let batcher = cfi2p_train::trainer::batcher(config).unwrap();
    let test = cfi2p_train::trainer::open_split(config, cfi2p_data::kitti::Split::Test).unwrap();
    let batch = batcher.try_batch(vec![test.get(0, 0).unwrap()], &device).unwrap();
    let rule = config.evaluation.count_rule;
    let (_, ex_a) = fine.valid().correspondences(batch.input.clone(), rule, 1);
    let (_, ex_b) = back.valid().correspondences(batch.input, rule, 1);
    assert_eq!(ex_a, ex_b, "imported weights give other correspondences");
}

#[test]
fn register_reads_an_image_and_a_cloud_from_files() {
    let _turn = one_at_a_time();
    let TrainedRun { config, out, run, .. } = trained_run();
    let device = Backend::Flex.device().unwrap();
    let fine = cfi2p_train::eval::load_fine(config, Some(run), &device).unwrap();
    let test = cfi2p_train::trainer::open_split(config, cfi2p_data::kitti::Split::Test).unwrap();
    // register one synthetic frame from files: image PNG, KITTI .bin cloud, intrinsics, GT
    let cfi2p_data::dataset::Dataset::Synthetic(synthetic) = &test else { panic!("synthetic") };
    let frame = synthetic.camera_frame(1).unwrap();
    let img_path = out.join("frame.png");
    let rgb = &frame.image;
    image::RgbImage::from_raw(rgb.width as u32, rgb.height as u32, rgb.data.clone())
        .unwrap()
        .save(&img_path)
        .unwrap();
    let bin_path = out.join("frame.bin");
    let bytes: Vec<u8> = frame
        .points
        .iter()
        .flat_map(|p| [p[0], p[1], p[2], 0.5])
        .flat_map(f32::to_le_bytes)
        .collect();
    std::fs::write(&bin_path, bytes).unwrap();
    let k = frame.intrinsics_f32;
    let intrinsics = [k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]].map(f64::from);
    let reg_dir = out.join("register");
    let result = cfi2p_train::register::register(
        config,
        &fine.valid(),
        &img_path,
        &bin_path,
        intrinsics,
        // the LiDAR frame is z-up: without the mounting as a prior no point is in front of
        // the camera, which `register` refuses
        Some(frame.sensor_to_camera),
        Some(frame.sensor_to_camera),
        &reg_dir,
    )
    .unwrap();
    assert!(result.correspondences >= 4 && result.errors.is_some());
    let r = result.rotation;
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    assert!((det - 1.0).abs() < 1e-6, "not a rotation: det {det}");
    let overlay = image::open(reg_dir.join("overlay.png")).unwrap().to_rgb8();
    assert_eq!((overlay.width(), overlay.height()), (2 * 256, 64));
    // the points-only overlay is the same drawing on black: where it is not black it equals
    // the overlay (a drawn dot), and none of the image's pixels are in it
    let points = image::open(reg_dir.join("overlay-points.png")).unwrap().to_rgb8();
    assert_eq!(points.dimensions(), overlay.dimensions());
    let black = image::Rgb([0u8, 0, 0]);
    let drawn = points.pixels().filter(|&&p| p != black).count();
    let area = (points.width() * points.height()) as usize;
    assert!(drawn > 0 && drawn < area / 2, "{drawn} drawn pixels of {area}");
    for (p, o) in points.pixels().zip(overlay.pixels()) {
        assert!(*p == black || p == o, "{p:?} vs {o:?}");
    }
    // every pixel drawn there is a drawing's colour: on the left a depth colour (red 255·(1 − t),
    // blue 255·t, each truncated), on the right a correspondence's green, red or yellow
    let marks = [[0u8, 220, 0], [230, 0, 0], [255, 220, 0]];
    let mut per_half = [0usize; 2];
    for (x, _, p) in points.enumerate_pixels().filter(|&(_, _, &p)| p != black) {
        let right = x >= points.width() / 2;
        per_half[right as usize] += 1;
        let ok = if right {
            marks.contains(&p.0)
        } else {
            (254..=255).contains(&(p.0[0] as u16 + p.0[2] as u16))
        };
        assert!(ok, "({x}) {p:?} is not a drawn colour");
    }
    assert!(per_half.iter().all(|&n| n > 0), "{per_half:?}");
    assert!(reg_dir.join("pose.json").is_file());
    // the same cloud in other axes with the mounting ∘ axis swap as the prior: the network
    // sees the same numbers (a signed permutation is exact), so the pose is the first one
    // composed with the swap
    let swap = nalgebra::Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
    let swap: Rigid3<Lidar, Lidar> =
        Rigid3::new(nalgebra::Rotation3::from_matrix_unchecked(swap), nalgebra::Vector3::zeros());
    let swapped_path = out.join("frame-swapped.bin");
    let bytes: Vec<u8> = frame
        .points
        .iter()
        .flat_map(|p| [p[2], -p[0], -p[1], 0.5])
        .flat_map(f32::to_le_bytes)
        .collect();
    std::fs::write(&swapped_path, bytes).unwrap();
    let prior: Rigid3<Lidar, Camera> = frame.sensor_to_camera * swap;
    let swapped = cfi2p_train::register::register(
        config,
        &fine.valid(),
        &img_path,
        &swapped_path,
        intrinsics,
        Some(prior),
        Some(frame.sensor_to_camera * swap),
        &out.join("register-swapped"),
    )
    .unwrap();
    assert_eq!(swapped.correspondences, result.correspondences);
    let expected =
        (Rigid3::<Lidar, Camera>::from_matrix4(&pose_matrix(&result)).unwrap() * swap).to_matrix4();
    let got = pose_matrix(&swapped);
    assert!((got - expected).abs().max() < 1e-9, "{got} vs {expected}");
    let (e0, e1) = (result.errors.unwrap(), swapped.errors.unwrap());
    // RTE and the geodesic angle do not depend on the cloud's axes (the paper's Euler-angle RRE
    // does: the relative rotation is conjugated by the swap)
    assert!((e0.rte_m - e1.rte_m).abs() < 1e-6, "{} vs {}", e0.rte_m, e1.rte_m);
    assert!((e0.rre_geodesic_deg - e1.rre_geodesic_deg).abs() < 1e-6);
    // a cloud in an unknown format is a clear error
    let err = cfi2p_train::register::read_cloud(&out.join("frame.png")).unwrap_err().to_string();
    assert!(err.contains("unknown cloud format"), "{err}");
}

#[test]
fn evaluation_writes_the_tables_and_the_baselines() {
    let _turn = one_at_a_time();
    let TrainedRun { config, out, run: run_a, .. } = trained_run();
    // evaluation writes the tables' data
    let eval_dir = out.join("eval");
    let options = EvalOptions {
        checkpoint: Some(run_a.clone()),
        out_dir: eval_dir.clone(),
        pnp: None,
        max_pairs: Some(2),
        backend: Backend::Flex,
        quiet: true,
        write_matches: true,
    };
    let (summary, pairs) = evaluate(config, &options).unwrap();
    assert_eq!(summary.metrics.pose.n_pairs, 2);
    assert_eq!(pairs.len(), 2);
    for file in [
        "summary.json",
        "pairs.csv",
        "ir_vs_tau_d.png",
        "fmr_vs_tau_m.png",
        "rr_vs_tau_t.png",
        "rte_hist.png",
    ] {
        assert!(eval_dir.join(file).is_file(), "{file} missing");
    }
    // the per-pair matches: their truth is the projection of their points under the GT pose
    for p in &pairs {
        let path = eval_dir.join(format!("matches/{:04}.json", p.index));
        let m: cfi2p_train::eval::PairMatches =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(m.pts3d.len(), p.num_correspondences);
        assert_eq!(m.inliers.len(), p.pnp_inliers);
        let [fx, fy, cx, cy] = m.intrinsics;
        for (x, uv) in m.pts3d.iter().zip(&m.gt_pts2d) {
            let r = &m.gt_pose;
            let c: Vec<f64> = (0..3)
                .map(|i| (0..3).map(|j| r[i][j] * x[j] as f64).sum::<f64>() + r[i][3])
                .collect();
            let (u, v) = (fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy);
            // float32 points and pose: a pixel to ~1e-3
            assert!(
                (u - uv[0] as f64).abs() < 1e-2 && (v - uv[1] as f64).abs() < 1e-2,
                "{u} {v} {uv:?}"
            );
        }
    }
    let csv = std::fs::read_to_string(eval_dir.join("pairs.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    // the baselines: summary rows, and per pair the perturbation and the no-motion errors
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(eval_dir.join("summary.json")).unwrap()).unwrap();
    for row in ["no_motion", "oracle"] {
        let b = &json["baselines"][row];
        assert!(b["registration_recall"].is_number() && b["n_pairs"] == 2, "{row}: {b}");
    }
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    for column in [
        "perturbation_yaw_deg",
        "perturbation_translation_m",
        "no_motion_rte_m",
        "refine_view_dropped",
    ] {
        assert!(header.contains(&column), "{column} missing from {header:?}");
    }
    for pair in &pairs {
        // the identity pose is off by exactly the drawn translation (RTE = ‖Rᵀt‖ = ‖t‖)
        let (t, rte) = (pair.perturbation.translation_m, pair.no_motion.rte_m);
        assert!((t - rte).abs() < 1e-5, "{t} vs {rte}");
        assert!(pair.oracle.is_some() || pair.num_correspondences < 4, "{pair:?}");
    }
}

#[test]
fn refinement_reports_the_composed_pose_and_keeps_the_first_matches() {
    let _turn = one_at_a_time();
    let TrainedRun { config, out, run, .. } = trained_run();
    let eval_filtered = |passes: usize, select: RefineSelect, margin: Option<f64>, dir: &str| {
        let mut config = config.clone();
        config.evaluation.refine_passes = passes;
        config.evaluation.refine_select = select;
        config.evaluation.refine_view_margin_px = margin;
        let options = EvalOptions {
            checkpoint: Some(run.clone()),
            out_dir: out.join(dir),
            pnp: None,
            max_pairs: Some(2),
            backend: Backend::Flex,
            quiet: true,
            write_matches: true,
        };
        evaluate(&config, &options).unwrap().1
    };
    let eval_with = |passes, select, dir: &str| eval_filtered(passes, select, None, dir);
    let once = eval_with(0, RefineSelect::Consensus, "eval-once");
    let refined = eval_with(2, RefineSelect::Consensus, "eval-refined");
    let last = eval_with(2, RefineSelect::Last, "eval-last");
    // the view filter acts in the refinement passes only: the first pass is untouched
    let filtered = eval_filtered(2, RefineSelect::Consensus, Some(0.0), "eval-filtered");
    let wide = eval_filtered(2, RefineSelect::Consensus, Some(1e6), "eval-filtered-wide");
    for (((a, f), w), r) in once.iter().zip(&filtered).zip(&wide).zip(&refined) {
        assert_eq!(a.inlier_ratios, f.inlier_ratios);
        let (ma, mf) = (a.matches.as_ref().unwrap(), f.matches.as_ref().unwrap());
        assert_eq!((&ma.pts2d, &ma.pose), (&mf.pts2d, &mf.pose));
        assert!(f.refine_pass <= 2, "{f:?}");
        // one count per pass when there is a first pose; none dropped without the filter
        let passes = if ma.pose.is_some() { 2 } else { 0 };
        assert_eq!((f.refine_view_dropped.len(), w.refine_view_dropped.len()), (passes, passes));
        assert_eq!(r.refine_view_dropped, vec![0; passes], "{r:?}");
        // the first refinement pass sees the same moved cloud and matches under any margin, so
        // a wider margin drops at most as many (only points behind the camera at 1e6 px)
        if passes > 0 {
            let (d0, dw) = (f.refine_view_dropped[0], w.refine_view_dropped[0]);
            assert!(dw <= d0, "{d0} dropped at 0 px, {dw} at 1e6 px");
        }
    }
    for ((a, b), c) in once.iter().zip(&refined).zip(&last) {
        assert_eq!(a.refine_pass, 0);
        // consensus may keep any of the three poses; the first is kept as it was
        assert!(b.refine_pass <= 2, "{b:?}");
        let (mb, mc) = (b.matches.as_ref().unwrap(), c.matches.as_ref().unwrap());
        if b.refine_pass == 0 {
            assert_eq!(mb.refined_pose, mb.pose);
        }
        // `last` returns the last pass's pose: the same passes, so the same pose as consensus
        // whenever consensus chose the last
        assert!(mc.pose.is_none() || c.refine_pass == 2, "{c:?}");
        if b.refine_pass == 2 {
            assert_eq!(mb.refined_pose, mc.refined_pose);
        }
        // the first pass is the same network on the same pair: same matches, same IR
        assert_eq!(a.inlier_ratios, b.inlier_ratios);
        let (ma, mb) = (a.matches.as_ref().unwrap(), b.matches.as_ref().unwrap());
        assert_eq!((&ma.pts2d, &ma.pose), (&mb.pts2d, &mb.pose));
        assert!(ma.refined_pose.is_none());
        // the pair's errors are those of the refined pose
        let Some(refined_pose) = mb.refined_pose else {
            assert!(mb.pose.is_none() && b.errors.is_none());
            continue;
        };
        let m = nalgebra::Matrix4::from_fn(|r, c| refined_pose[r][c]);
        let g = nalgebra::Matrix4::from_fn(|r, c| mb.gt_pose[r][c]);
        let rte = (m.fixed_view::<3, 1>(0, 3) - g.fixed_view::<3, 1>(0, 3)).norm();
        assert!((rte - b.errors.unwrap().rte_m).abs() < 1e-9, "{rte} vs {:?}", b.errors);
    }
}

#[test]
fn a_checkpoint_of_another_architecture_is_refused() {
    let _turn = one_at_a_time();
    let TrainedRun { config, run: run_a, .. } = trained_run();
    let device = Backend::Flex.device().unwrap();
    // a checkpoint of another architecture is refused with the differing key
    let mut other = config.clone();
    other.model.overrides.insert("num_ca_layer_fine".into(), 2.into());
    let err = cfi2p_train::eval::load_fine(&other, Some(run_a), &device).unwrap_err().to_string();
    assert!(err.contains("num_ca_layer_fine"), "{err}");
    // a coarse checkpoint where a fine one is needed is named as such
    let err = cfi2p_train::eval::load_fine(config, Some(&run_a.join("coarse")), &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("not a FineI2PConfig"), "{err}");
}

/// The 4×4 matrix of a `pose.json` result.
fn pose_matrix(r: &cfi2p_train::register::RegistrationResult) -> nalgebra::Matrix4<f64> {
    let (m, t) = (r.rotation, r.translation);
    nalgebra::Matrix4::new(
        m[0][0], m[0][1], m[0][2], t[0], //
        m[1][0], m[1][1], m[1][2], t[1], //
        m[2][0], m[2][1], m[2][2], t[2], //
        0.0, 0.0, 0.0, 1.0,
    )
}
