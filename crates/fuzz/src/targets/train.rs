//! Targets of the train crate: experiment TOML, and the inputs of `cfi2p-register` (a pose
//! file, a cloud file of any of its formats, the intrinsics argument).

use std::path::Path;

use cfi2p_data::{SampleDraws, SeededDraws};
use cfi2p_train::ExperimentConfig;
use cfi2p_train::register::{parse_intrinsics, read_cloud, read_pose};

use super::{RECORDS, Seed, TEXT, Target, Verdict, rejected};
use crate::mutate::Format;
use crate::seeds::{
    SCAN_SEED_RECORDS, files_with, npy_file, read, reduce_npy, reduce_scan, workspace_root,
};

pub(super) fn targets(shared: Option<&Path>) -> Vec<Target> {
    let data = shared.map(|s| s.join("data"));
    vec![experiment(), pose(data.as_deref()), cloud(data.as_deref()), intrinsics()]
}

fn experiment() -> Target {
    let mut seeds: Vec<Seed> = files_with(&workspace_root().join("configs"), ".toml", 16)
        .into_iter()
        .filter_map(|p| {
            Some(Seed::one(p.display().to_string(), "experiment.toml", Format::Text, read(&p)?))
        })
        .collect();
    let minimal = "[data]\nkind = \"synthetic\"\n[model]\npreset = \"tiny\"\n";
    seeds.push(Seed::one(
        "built-in minimal config",
        "experiment.toml",
        Format::Text,
        minimal.into(),
    ));
    Target {
        name: "experiment-toml",
        feeds: "ExperimentConfig::from_file, model_config, patch_grid, to_toml and back",
        seeds,
        alloc: TEXT,
        run: run_experiment,
    }
}

fn run_experiment(dir: &Path) -> Result<(), Verdict> {
    let config = ExperimentConfig::from_file(dir.join("experiment.toml")).map_err(rejected)?;
    config.model_config().map_err(rejected)?;
    config.patch_grid().map_err(rejected)?;
    // a valid config must be usable: the first sample's draws come from its ranges
    let processing = config.data.processing();
    let mut draws = SeededDraws::new(config.data.seed);
    draws.perturbation(&processing.perturbation).map_err(|e| {
        Verdict::Broken(format!("validated, then the perturbation draw fails: {e}"))
    })?;
    draws.color_jitter(&processing.color_jitter).map_err(|e| {
        Verdict::Broken(format!("validated, then the colour jitter draw fails: {e}"))
    })?;
    // a run saves its resolved config and a resume reads it back: the same text again (text,
    // not `==`, so that a NaN field is not reported as a difference)
    let saved = config.to_toml();
    match ExperimentConfig::from_toml(&saved) {
        Ok(again) if again.to_toml() == saved => Ok(()),
        Ok(_) => Err(Verdict::Broken("the saved config reads back different".into())),
        Err(e) => Err(Verdict::Broken(format!("the saved config does not parse back: {e}"))),
    }
}

fn pose(data: Option<&Path>) -> Target {
    let mut seeds = Vec::new();
    if let Some(text) = data.and_then(|d| read(&d.join("kitti-odometry/poses/04.txt"))) {
        let line = String::from_utf8_lossy(&text).lines().nth(3).unwrap_or_default().to_string();
        seeds.push(Seed::one(
            "shared/data/kitti-odometry/poses/04.txt line 4",
            "pose.txt",
            Format::Text,
            line.into_bytes(),
        ));
    }
    let four = "1, 0, 0, 0.5\n0, 1, 0, 0\n0, 0, 1, 2\n0, 0, 0, 1\n";
    seeds.push(Seed::one("built-in 4×4 pose", "pose.txt", Format::Text, four.into()));
    Target {
        name: "register-pose",
        feeds: "register::read_pose (12 or 16 numbers)",
        seeds,
        alloc: TEXT,
        run: |dir| read_pose(&dir.join("pose.txt")).map(drop).map_err(rejected),
    }
}

fn cloud(data: Option<&Path>) -> Target {
    let mut seeds = Vec::new();
    if let Some(data) = data {
        let real = [
            ("kitti-odometry/sequences/04/velodyne", ".bin", 16, "cloud.bin"),
            ("nuscenes-mini/samples/LIDAR_TOP", ".pcd.bin", 20, "cloud.pcd.bin"),
        ];
        for (folder, suffix, record, name) in real {
            if let Some(path) = files_with(&data.join(folder), suffix, 1).first()
                && let Some(bytes) = read(path)
            {
                let bytes = reduce_scan(&bytes, record, SCAN_SEED_RECORDS);
                seeds.push(Seed::one(path.display().to_string(), name, Format::Binary, bytes));
            }
        }
        let clouds =
            data.join("kitti-odometry-npy/data_odometry_velodyne_npy/sequences/09/voxel0.1-SNr0.6");
        if let Some(path) = files_with(&clouds, ".npy", 1).first()
            && let Some(bytes) = read(path).and_then(|b| reduce_npy(&b))
        {
            seeds.push(Seed::one(path.display().to_string(), "cloud.npy", Format::Npy, bytes));
        }
    }
    let rows: Vec<u8> = (0..6 * 4).flat_map(|v| (v as f32 * 0.5).to_le_bytes()).collect();
    seeds.push(Seed::one(
        "built-in [6, 4] npy",
        "cloud.npy",
        Format::Npy,
        npy_file("<f4", false, &[6, 4], &rows),
    ));
    seeds.push(Seed::one(
        "built-in [3, 8] npy",
        "cloud.npy",
        Format::Npy,
        npy_file("<f4", false, &[3, 8], &rows),
    ));
    seeds.push(Seed::one("built-in velodyne", "cloud.bin", Format::Binary, rows.clone()));
    seeds.push(Seed::one("built-in pcd", "cloud.pcd.bin", Format::Binary, rows[..80].to_vec()));
    Target {
        name: "register-cloud",
        feeds: "register::read_cloud (.bin, .pcd.bin, .npy [N, ≥3] or [≥3, N])",
        seeds,
        alloc: RECORDS,
        run: |dir| {
            let name = ["cloud.npy", "cloud.pcd.bin", "cloud.bin"]
                .into_iter()
                .find(|n| dir.join(n).is_file())
                .ok_or_else(|| Verdict::Rejected("no cloud file in the case".into()))?;
            read_cloud(&dir.join(name)).map(drop).map_err(rejected)
        },
    }
}

fn intrinsics() -> Target {
    let seeds = vec![
        Seed::one(
            "KITTI seq 04 P2",
            "intrinsics.txt",
            Format::Text,
            b"707.0912,707.0912,601.8873,183.1104".to_vec(),
        ),
        Seed::one(
            "nuScenes CAM_FRONT",
            "intrinsics.txt",
            Format::Text,
            b"1266.4172, 1266.4172, 816.2670, 491.5070".to_vec(),
        ),
    ];
    Target {
        name: "register-intrinsics",
        feeds: "register::parse_intrinsics (`fx,fy,cx,cy`)",
        seeds,
        alloc: TEXT,
        run: |dir| {
            let text = std::fs::read(dir.join("intrinsics.txt")).map_err(rejected)?;
            parse_intrinsics(&String::from_utf8_lossy(&text)).map(drop).map_err(Verdict::Rejected)
        },
    }
}
