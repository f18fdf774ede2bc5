//! Every binary's bad arguments (issue 13 §4), each run through the real binary: a missing,
//! truncated or foreign checkpoint, a config typo, bad intrinsics and pose files, images and
//! clouds that cannot be used, an unwritable output. Each run must exit non-zero with one line
//! on stderr that names the file or argument and the problem (clap's usage errors: the first
//! line). The checkpoints are untrained `configs/test-tiny.toml` models, saved once.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use cfi2p_model::Backend;
use cfi2p_model::checkpoint::{WEIGHTS_FILE, save_checkpoint};
use cfi2p_train::ExperimentConfig;

/// The files the cases are made of, written once.
struct Fixture {
    dir: PathBuf,
    /// A run folder: `config.toml`, `fine/ckpt`, `coarse/ckpt`, `truncated/ckpt`,
    /// `mixed/ckpt` (a fine `config.json` with the coarse weights).
    run: PathBuf,
    /// `configs/test-tiny.toml` with another `num_ca_layer_fine`.
    other_architecture: PathBuf,
    /// `configs/test-tiny.toml` with `val_every_steps` misspelt.
    typo: PathBuf,
}

impl Fixture {
    fn fine(&self) -> PathBuf {
        self.run.join("fine/ckpt")
    }
    fn coarse(&self) -> PathBuf {
        self.run.join("coarse/ckpt")
    }
    fn truncated(&self) -> PathBuf {
        self.run.join("truncated/ckpt")
    }
    fn config(&self) -> PathBuf {
        self.run.join("config.toml")
    }
    /// A fresh path inside the fixture's folder.
    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("cfi2p-bad-args-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let run = dir.join("run");
        std::fs::create_dir_all(&run).unwrap();
        let text =
            std::fs::read_to_string(cfi2p_testkit::workspace_root().join("configs/test-tiny.toml"))
                .unwrap();
        std::fs::write(run.join("config.toml"), &text).unwrap();
        let config = ExperimentConfig::from_file(run.join("config.toml")).unwrap();
        let model_cfg = config.model_config().unwrap();
        let device = Backend::Flex.device().unwrap();
        device.seed(7);
        save_checkpoint(&model_cfg.init(&device), &model_cfg, run.join("fine/ckpt")).unwrap();
        let coarse_cfg = model_cfg.coarse.clone();
        save_checkpoint(&coarse_cfg.init(&device), &coarse_cfg, run.join("coarse/ckpt")).unwrap();
        // the fine checkpoint with its weights file cut in half
        std::fs::create_dir_all(run.join("truncated/ckpt")).unwrap();
        for file in ["config.json", WEIGHTS_FILE] {
            std::fs::copy(run.join("fine/ckpt").join(file), run.join("truncated/ckpt").join(file))
                .unwrap();
        }
        let weights = run.join("truncated/ckpt").join(WEIGHTS_FILE);
        let len = std::fs::metadata(&weights).unwrap().len();
        std::fs::OpenOptions::new().write(true).open(&weights).unwrap().set_len(len / 2).unwrap();
        // the fine config beside the coarse model's weights
        std::fs::create_dir_all(run.join("mixed/ckpt")).unwrap();
        std::fs::copy(run.join("fine/ckpt/config.json"), run.join("mixed/ckpt/config.json"))
            .unwrap();
        std::fs::copy(
            run.join("coarse/ckpt").join(WEIGHTS_FILE),
            run.join("mixed/ckpt").join(WEIGHTS_FILE),
        )
        .unwrap();
        let other =
            text.replace("[model.overrides]\n", "[model.overrides]\nnum_ca_layer_fine = 2\n");
        assert_ne!(other, text);
        let other_architecture = dir.join("other-architecture.toml");
        std::fs::write(&other_architecture, other).unwrap();
        let typo = text.replace("val_every_steps = 3", "val_evry_steps = 3");
        assert_ne!(typo, text);
        std::fs::write(dir.join("typo.toml"), typo).unwrap();
        Fixture { typo: dir.join("typo.toml"), other_architecture, dir, run }
    })
}

/// A valid image, cloud, intrinsics and prior pose: KITTI 04 frame 12, camera P2 (the
/// README's registration example), or `None` without the shared data.
struct Kitti {
    image: PathBuf,
    cloud: PathBuf,
    prior: PathBuf,
}

const KITTI_P2: &str = "707.0912,707.0912,601.8873,183.1104";

fn kitti() -> Option<Kitti> {
    let seq = cfi2p_testkit::shared_path("data/kitti-odometry/sequences/04")?;
    Some(Kitti {
        image: seq.join("image_2/000012.png"),
        cloud: seq.join("velodyne/000012.bin"),
        prior: cfi2p_testkit::workspace_root()
            .join("models/kitti-seq04/04-000012-P2.prior-pose.txt"),
    })
}

fn run(bin: &str, args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    Command::new(bin)
        .args(args.iter().map(|a| a.as_ref()))
        // relative outputs (a run folder, should a case not fail) land in the fixture
        .current_dir(&fixture().dir)
        // a panic would print a backtrace under its message
        .env("RUST_BACKTRACE", "1")
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap()
}

/// The one stderr line of a failed run (an empty trailing line aside).
fn one_error_line(output: &Output) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "exit 0; stderr:\n{stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line expected:\n{stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    lines[0].to_string()
}

/// The first stderr line of a clap usage error (exit code 2).
fn usage_error_line(output: &Output) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    stderr.lines().next().unwrap_or_default().to_string()
}

fn assert_names(line: &str, parts: &[&str]) {
    for part in parts {
        assert!(line.contains(part), "{part:?} missing from {line:?}");
    }
}

const EVAL: &str = env!("CARGO_BIN_EXE_cfi2p-eval");
const REGISTER: &str = env!("CARGO_BIN_EXE_cfi2p-register");
const EXPORT: &str = env!("CARGO_BIN_EXE_cfi2p-export");
const TRAIN: &str = env!("CARGO_BIN_EXE_cfi2p-train");

fn eval(config: &Path, checkpoint: &Path) -> String {
    let f = fixture();
    let out = f.path("eval-out");
    one_error_line(&run(
        EVAL,
        &[&"--config", &config, &"--checkpoint", &checkpoint, &"--out", &out],
    ))
}

#[test]
fn eval_refuses_a_missing_checkpoint_folder() {
    let f = fixture();
    let line = eval(&f.config(), &f.path("no-such-run"));
    assert_names(&line, &["no-such-run", "no such folder"]);
}

#[test]
fn eval_refuses_a_truncated_weights_file() {
    let f = fixture();
    let line = eval(&f.config(), &f.truncated());
    assert_names(&line, &["truncated/ckpt/model.bpk"]);
}

#[test]
fn eval_refuses_a_checkpoint_of_another_architecture() {
    let f = fixture();
    let line = eval(&f.other_architecture, &f.fine());
    assert_names(&line, &["fine/ckpt", "architecture differs", "num_ca_layer_fine"]);
    let line = eval(&f.config(), &f.coarse());
    assert_names(&line, &["coarse/ckpt/config.json", "not a FineI2PConfig"]);
}

#[test]
fn eval_refuses_a_config_typo() {
    let f = fixture();
    let line = eval(&f.typo, &f.fine());
    assert_names(&line, &["typo.toml", "val_evry_steps"]);
}

/// `cfi2p-register` on the KITTI frame with `changes` applied to the valid arguments.
fn register(kitti: &Kitti, changes: &[(&str, &dyn AsRef<std::ffi::OsStr>)]) -> Output {
    let f = fixture();
    let mut args: Vec<(&str, std::ffi::OsString)> = vec![
        ("--checkpoint", f.fine().into()),
        ("--image", kitti.image.clone().into()),
        ("--cloud", kitti.cloud.clone().into()),
        ("--intrinsics", KITTI_P2.into()),
        ("--prior-pose", kitti.prior.clone().into()),
        ("--out", f.path("register-out").into()),
    ];
    for (flag, value) in changes {
        let value = value.as_ref().to_os_string();
        match args.iter_mut().find(|(f, _)| f == flag) {
            Some(slot) => slot.1 = value,
            None => args.push((flag, value)),
        }
    }
    // an empty value drops the flag
    args.retain(|(_, v)| !v.is_empty());
    let flat: Vec<std::ffi::OsString> = args.into_iter().flat_map(|(f, v)| [f.into(), v]).collect();
    let refs: Vec<&dyn AsRef<std::ffi::OsStr>> =
        flat.iter().map(|a| a as &dyn AsRef<std::ffi::OsStr>).collect();
    run(REGISTER, &refs)
}

#[test]
fn register_runs_on_the_valid_arguments() {
    let Some(k) = kitti() else { return };
    let out = fixture().path("register-ok");
    let output = register(&k, &[("--out", &out)]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(out.join("pose.json").is_file());
}

#[test]
fn register_refuses_bad_checkpoints() {
    let Some(k) = kitti() else { return };
    let f = fixture();
    let line = one_error_line(&register(&k, &[("--checkpoint", &f.path("no-such-run"))]));
    assert_names(&line, &["no-such-run", "no such folder"]);
    let line = one_error_line(&register(&k, &[("--checkpoint", &f.truncated())]));
    assert_names(&line, &["truncated/ckpt/model.bpk"]);
    let line = one_error_line(&register(&k, &[("--config", &f.other_architecture)]));
    assert_names(&line, &["fine/ckpt", "architecture differs", "num_ca_layer_fine"]);
    let line = one_error_line(&register(&k, &[("--checkpoint", &f.coarse())]));
    assert_names(&line, &["coarse/ckpt/config.json", "not a FineI2PConfig"]);
    let line = one_error_line(&register(&k, &[("--config", &f.typo)]));
    assert_names(&line, &["typo.toml", "val_evry_steps"]);
}

#[test]
fn register_refuses_bad_intrinsics() {
    let Some(k) = kitti() else { return };
    let line = usage_error_line(&register(&k, &[("--intrinsics", &"1,2,3")]));
    assert_names(&line, &["invalid value '1,2,3'", "--intrinsics", "expected 4 numbers", "got 3"]);
    let line = usage_error_line(&register(&k, &[("--intrinsics", &"nan,1,2,3")]));
    assert_names(&line, &["--intrinsics", "fx = nan is not finite"]);
    let line = usage_error_line(&register(&k, &[("--intrinsics", &"707,0,601,183")]));
    assert_names(&line, &["--intrinsics", "fy = 0 must be positive"]);
}

#[test]
fn register_refuses_a_pose_file_of_11_numbers() {
    let Some(k) = kitti() else { return };
    let pose = fixture().path("eleven.txt");
    std::fs::write(&pose, "1 0 0 0\n0 1 0 0\n0 0 1\n").unwrap();
    let line = one_error_line(&register(&k, &[("--gt-pose", &pose)]));
    assert_names(&line, &["--gt-pose", "eleven.txt", "11 numbers, expected 12 (3×4) or 16 (4×4)"]);
    let scaled = fixture().path("scaled.txt");
    std::fs::write(&scaled, "2 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap();
    let line = one_error_line(&register(&k, &[("--prior-pose", &scaled)]));
    assert_names(&line, &["--prior-pose", "scaled.txt", "not orthonormal"]);
}

#[test]
fn register_refuses_an_image_it_cannot_read() {
    let Some(k) = kitti() else { return };
    let f = fixture();
    let noise = f.path("noise.png");
    let bytes: Vec<u8> =
        (0..4096u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    std::fs::write(&noise, bytes).unwrap();
    let line = one_error_line(&register(&k, &[("--image", &noise)]));
    assert_names(&line, &["cannot decode image", "noise.png"]);
    let line = one_error_line(&register(&k, &[("--image", &f.path("missing.png"))]));
    assert_names(&line, &["missing image", "missing.png"]);
}

/// Writes `points` as a KITTI `.bin` (reflectance 0.5).
fn write_bin(path: &Path, points: impl IntoIterator<Item = [f32; 3]>) {
    let bytes: Vec<u8> = points
        .into_iter()
        .flat_map(|p| [p[0], p[1], p[2], 0.5])
        .flat_map(f32::to_le_bytes)
        .collect();
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn register_refuses_clouds_with_too_few_points_in_the_picture() {
    let Some(k) = kitti() else { return };
    let f = fixture();
    let three = f.path("three.bin");
    write_bin(&three, [[1.0, 0.0, 10.0], [0.0, 1.0, 10.0], [0.0, 0.0, 12.0]]);
    let line = one_error_line(&register(&k, &[("--cloud", &three), ("--prior-pose", &"")]));
    assert_names(&line, &["three.bin", "3 distinct points"]);
    // in camera axes, all behind the camera (no prior: the cloud is taken as it is)
    let behind = f.path("behind.bin");
    write_bin(
        &behind,
        (0..3000).map(|i| {
            let t = i as f32;
            [(t * 0.37).sin() * 20.0, (t * 0.11).cos() * 2.0, -5.0 - (t * 0.7) % 30.0]
        }),
    );
    let line = one_error_line(&register(&k, &[("--cloud", &behind), ("--prior-pose", &"")]));
    assert_names(&line, &["behind.bin", "0 of its", "registration needs at least 4"]);
}

#[test]
fn register_refuses_a_truncated_or_missing_cloud() {
    let Some(k) = kitti() else { return };
    let f = fixture();
    let truncated = f.path("truncated.bin");
    let mut bytes = std::fs::read(&k.cloud).unwrap();
    bytes.truncate(bytes.len() - 5);
    std::fs::write(&truncated, bytes).unwrap();
    let line = one_error_line(&register(&k, &[("--cloud", &truncated)]));
    assert_names(&line, &["truncated.bin", "not a multiple of 16"]);
    let line = one_error_line(&register(&k, &[("--cloud", &f.path("missing.bin"))]));
    assert_names(&line, &["missing.bin", "missing velodyne scan"]);
}

fn export(checkpoint: &Path, out: &Path) -> Output {
    run(EXPORT, &[&"--checkpoint", &checkpoint, &"--out", &out])
}

#[test]
fn export_writes_a_valid_checkpoint() {
    let f = fixture();
    let out = f.path("exported.safetensors");
    let output = export(&f.fine(), &out);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(out.is_file());
}

#[test]
fn export_refuses_bad_checkpoints_and_outputs() {
    let f = fixture();
    let out = f.path("x.safetensors");
    let line = one_error_line(&export(&f.path("no-such-run"), &out));
    assert_names(&line, &["no-such-run", "no such folder"]);
    let line = one_error_line(&export(&f.truncated(), &out));
    assert_names(&line, &["truncated/ckpt/model.bpk"]);
    let line = one_error_line(&export(&f.coarse(), &out));
    assert_names(&line, &["coarse/ckpt", "not a FineI2PConfig"]);
    // Burn names every missing tensor: the line keeps a few and the count
    let line = one_error_line(&export(&f.run.join("mixed/ckpt"), &out));
    assert_names(&line, &["mixed/ckpt/model.bpk", "Missing tensors", "more]"]);
    assert!(line.len() < 600, "{line}");
    // a path under a regular file cannot be created, even by root
    let under_a_file = f.config().join("x.safetensors");
    let line = one_error_line(&export(&f.fine(), &under_a_file));
    assert_names(&line, &["config.toml/x.safetensors", "not a folder"]);
    assert!(!out.exists());
}

#[test]
fn train_refuses_a_config_typo() {
    let f = fixture();
    let line = one_error_line(&run(TRAIN, &[&"--config", &f.typo]));
    assert_names(&line, &["typo.toml", "val_evry_steps"]);
}
