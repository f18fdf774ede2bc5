//! `cfi2p-register --checkpoint CKPT --image IMG --cloud CLOUD --intrinsics fx,fy,cx,cy
//! [--prior-pose FILE] [--gt-pose FILE] [--out DIR]`: the pose of one image against one point cloud (JSON) and an
//! overlay PNG (cloud projected with the estimate | correspondences, green/red against the GT).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use burn::module::Module;
use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::checkpoint;
use cfi2p_train::eval::load_fine;
use cfi2p_train::register::{parse_intrinsics, read_pose, register};
use cfi2p_train::trainer::RUN_CONFIG;
use clap::Parser;

/// Register one camera image to one LiDAR cloud.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// A fine checkpoint inside a run folder (the run's `config.toml` gives the processing).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The image (PNG / JPEG), full resolution.
    #[arg(long)]
    image: PathBuf,
    /// The cloud: KITTI `.bin`, nuScenes `.pcd.bin` or `.npy` `[N, 3+]`.
    #[arg(long)]
    cloud: PathBuf,
    /// Intrinsics of the image: `fx,fy,cx,cy` (pixels).
    #[arg(long, value_name = "FX,FY,CX,CY", value_parser = parse_intrinsics)]
    intrinsics: [f64; 4],
    /// Ground-truth cloud → camera pose: 12 (3×4) or 16 (4×4) numbers.
    #[arg(long)]
    gt_pose: Option<PathBuf>,
    /// A rough cloud → camera pose (same format), applied before the network: the models are
    /// trained on clouds in camera axes up to a yaw and a ground-plane shift, so a LiDAR cloud
    /// needs at least the nominal mounting rotation.
    #[arg(long)]
    prior_pose: Option<PathBuf>,
    /// Experiment config (default: the `config.toml` of the checkpoint's run).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "register-out")]
    out: PathBuf,
    /// Compute backend.
    #[arg(long, default_value = "flex")]
    backend: Backend,
}

fn main() -> ExitCode {
    cfi2p_runtime::main_inference(run)
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    // the cheap checks first, and the checkpoint before the config found next to it
    let checkpoint = checkpoint::resolve(&args.checkpoint)?;
    let gt = args.gt_pose.as_deref().map(read_pose).transpose().context("--gt-pose")?;
    let prior = args.prior_pose.as_deref().map(read_pose).transpose().context("--prior-pose")?;
    let config_path = match &args.config {
        Some(p) => p.clone(),
        None => args
            .checkpoint
            .ancestors()
            .map(|d| d.join(RUN_CONFIG))
            .find(|p| p.is_file())
            .with_context(|| {
                format!("no {RUN_CONFIG} above {}; pass --config", args.checkpoint.display())
            })?,
    };
    let config = ExperimentConfig::from_file(&config_path)?;
    let device = args.backend.device()?;
    let model = load_fine(&config, Some(&checkpoint), &device)?.valid();
    let (image, cloud) = (&args.image, &args.cloud);
    let r = register(&config, &model, image, cloud, args.intrinsics, prior, gt, &args.out)?;
    println!("{}", serde_json::to_string_pretty(&r)?);
    println!("wrote {}/pose.json, overlay.png and overlay-points.png", args.out.display());
    Ok(())
}
