//! End-to-end runs of the training library on `configs/test-tiny.toml` (tiny synthetic scenes,
//! a few steps per stage): train, resume, fine stage on the frozen coarse network, evaluate,
//! and the errors users meet first.

use std::path::{Path, PathBuf};

use burn::module::Module;
use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::checkpoint;
use cfi2p_train::eval::{EvalOptions, evaluate};
use cfi2p_train::trainer::{TrainOptions, create_run, train_coarse, train_fine};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn tiny_config(tag: &str) -> (ExperimentConfig, PathBuf, PathBuf) {
    let file = workspace().join("configs/test-tiny.toml");
    let mut config = ExperimentConfig::from_file(&file).unwrap();
    let out = std::env::temp_dir().join(format!("cfi2p-e2e-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    config.output.dir = out.clone();
    (config, file, out)
}

const QUIET: TrainOptions = TrainOptions { stop_after_step: None, quiet: true };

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

#[test]
fn train_resume_fine_and_evaluate() {
    let (config, file, out) = tiny_config("train");
    // uninterrupted coarse run
    let run_a = create_run(&config, &file).unwrap();
    let a = train_coarse(&run_a, Backend::Flex, &QUIET).unwrap();
    assert_eq!(a.steps_done, a.total_steps);
    assert_eq!(a.train_losses.len(), a.total_steps);
    assert!(a.train_losses.iter().all(|(_, l)| l.is_finite()));
    assert_eq!(a.val_losses.first().map(|v| v.0), Some(0), "validation at step 0");
    for file in ["config.toml", "run.json", "metrics.jsonl", "loss.png"] {
        assert!(run_a.join(file).is_file(), "{file} missing");
    }
    // the same run killed after step 3, then resumed: the next losses are the same
    let run_b = create_run(&config, &file).unwrap();
    let stop = TrainOptions { stop_after_step: Some(3), quiet: true };
    let b1 = train_coarse(&run_b, Backend::Flex, &stop).unwrap();
    assert_eq!(b1.steps_done, 3);
    let b2 = train_coarse(&run_b, Backend::Flex, &QUIET).unwrap();
    assert_eq!(b2.train_losses.first().map(|x| x.0), Some(4));
    let resumed: Vec<f32> = b1.train_losses.iter().chain(&b2.train_losses).map(|x| x.1).collect();
    let straight: Vec<f32> = a.train_losses.iter().map(|x| x.1).collect();
    assert_eq!(resumed, straight, "resumed losses differ from the uninterrupted run");

    // fine stage: the coarse network stays frozen
    let f = train_fine(&run_a, Backend::Flex, &QUIET).unwrap();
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
    let fine = cfi2p_train::eval::load_fine(&config, Some(&run_a), &device).unwrap();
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
    let a_bin = coarse.bin_score.val().into_data();
    let b_bin = fine.coarse_model.bin_score.val().into_data();
    assert_eq!(a_bin, b_bin, "the coarse model changed during the fine stage");

    // export under the PyTorch names, import back: identical outputs
    let st = out.join("fine.safetensors");
    let tensors = cfi2p_train::export::to_pytorch(&fine).unwrap();
    cfi2p_train::export::write_safetensors(&tensors, &st).unwrap();
    let model_cfg = config.model_config().unwrap();
    let (back, report) =
        cfi2p_train::export::import_state_dict(&st, &model_cfg, &device, None, true).unwrap();
    assert!(report.is_complete(), "{report:?}");
    let batcher = cfi2p_train::trainer::batcher(&config).unwrap();
    let test = cfi2p_train::trainer::open_split(&config, cfi2p_data::kitti::Split::Test).unwrap();
    let batch = batcher.try_batch(vec![test.get(0, 0).unwrap()], &device).unwrap();
    let rule = config.evaluation.count_rule;
    let (_, ex_a) = fine.valid().correspondences(batch.input.clone(), rule, 1);
    let (_, ex_b) = back.valid().correspondences(batch.input, rule, 1);
    assert_eq!(ex_a, ex_b, "imported weights give other correspondences");

    // register one synthetic frame from files: image PNG, KITTI .bin cloud, intrinsics, GT
    let cfi2p_data::dataset::Dataset::Synthetic(synthetic) = &test else { panic!("synthetic") };
    let frame = synthetic.frame(1).unwrap().camera_frame(1);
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
        &config,
        &fine.valid(),
        &img_path,
        &bin_path,
        intrinsics,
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
    let overlay = image::open(reg_dir.join("overlay.png")).unwrap();
    assert_eq!((overlay.width(), overlay.height()), (2 * 256, 64));
    assert!(reg_dir.join("pose.json").is_file());
    // a cloud in an unknown format is a clear error
    let err = cfi2p_train::register::read_cloud(&out.join("frame.png")).unwrap_err().to_string();
    assert!(err.contains("unknown cloud format"), "{err}");

    // evaluation writes the tables' data
    let eval_dir = out.join("eval");
    let options = EvalOptions {
        checkpoint: Some(run_a.clone()),
        out_dir: eval_dir.clone(),
        pnp: None,
        max_pairs: Some(2),
        backend: Backend::Flex,
        quiet: true,
    };
    let (summary, pairs) = evaluate(&config, &options).unwrap();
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
    for column in ["perturbation_yaw_deg", "perturbation_translation_m", "no_motion_rte_m"] {
        assert!(header.contains(&column), "{column} missing from {header:?}");
    }
    for pair in &pairs {
        // the identity pose is off by exactly the drawn translation (RTE = ‖Rᵀt‖ = ‖t‖)
        let (t, rte) = (pair.perturbation.translation_m, pair.no_motion.rte_m);
        assert!((t - rte).abs() < 1e-5, "{t} vs {rte}");
        assert!(pair.oracle.is_some() || pair.num_correspondences < 4, "{pair:?}");
    }

    // a checkpoint of another architecture is refused with the differing key
    let mut other = config.clone();
    other.model.overrides.insert("num_ca_layer_fine".into(), 2.into());
    let err = cfi2p_train::eval::load_fine(&other, Some(&run_a), &device).unwrap_err().to_string();
    assert!(err.contains("num_ca_layer_fine"), "{err}");
    // a coarse checkpoint where a fine one is needed is named as such
    let err = cfi2p_train::eval::load_fine(&config, Some(&run_a.join("coarse")), &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("not a FineI2PConfig"), "{err}");
    std::fs::remove_dir_all(&out).ok();
}
