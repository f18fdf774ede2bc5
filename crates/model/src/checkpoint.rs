//! Native checkpoints: the module in burnpack beside its resolved config as JSON, so a model is
//! re-created with exactly the sizes it was trained with (Burn guide `inference.rs` pattern).

use std::path::{Path, PathBuf};

use burn::config::Config;
use burn::prelude::*;

/// The config file inside a checkpoint folder.
pub const CONFIG_FILE: &str = "config.json";
/// The weights file inside a checkpoint folder.
pub const WEIGHTS_FILE: &str = "model.bpk";

/// Checkpoint errors, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The folder could not be created.
    #[error("could not create checkpoint folder {path}: {source}")]
    Folder {
        /// The folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The config could not be written or read.
    #[error("checkpoint config {path}: {message}")]
    Config {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The weights could not be written or read.
    #[error("checkpoint weights {path}: {message}")]
    Weights {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// Writes `dir/config.json` and `dir/model.bpk` (the module in evaluation form, BatchNorm
/// running statistics included).
pub fn save_checkpoint<M: Module, C: Config>(
    model: &M,
    config: &C,
    dir: impl AsRef<Path>,
) -> Result<(), CheckpointError> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir)
        .map_err(|source| CheckpointError::Folder { path: dir.to_path_buf(), source })?;
    let cfg = dir.join(CONFIG_FILE);
    config
        .save(&cfg)
        .map_err(|e| CheckpointError::Config { path: cfg.clone(), message: e.to_string() })?;
    let weights = dir.join(WEIGHTS_FILE);
    model
        .clone()
        .save_file(&weights)
        .map_err(|e| CheckpointError::Weights { path: weights.clone(), message: e.to_string() })
}

/// Reads a checkpoint written by [`save_checkpoint`]: the config, then `init(&config)`, then
/// the weights.
pub fn load_checkpoint<M: Module, C: Config>(
    dir: impl AsRef<Path>,
    init: impl FnOnce(&C) -> M,
) -> Result<(M, C), CheckpointError> {
    let dir = dir.as_ref();
    let cfg = dir.join(CONFIG_FILE);
    let config = C::load(&cfg)
        .map_err(|e| CheckpointError::Config { path: cfg.clone(), message: e.to_string() })?;
    let weights = dir.join(WEIGHTS_FILE);
    let model = init(&config)
        .try_load_file(&weights)
        .map_err(|e| CheckpointError::Weights { path: weights.clone(), message: e.to_string() })?;
    Ok((model, config))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CoarseI2PConfig;
    use crate::coarse::CoarseInput;
    use burn::tensor::Distribution;

    #[test]
    fn round_trip_gives_identical_outputs() {
        let device = Device::flex();
        device.seed(3);
        let cfg = CoarseI2PConfig::tiny().with_bin_score_init(0.4);
        let model = cfg.init(&device);
        let dir = std::env::temp_dir().join(format!("cfi2p-ckpt-{}", std::process::id()));
        save_checkpoint(&model, &cfg, &dir).unwrap();
        let (loaded, cfg2) = load_checkpoint(&dir, |c: &CoarseI2PConfig| c.init(&device)).unwrap();
        assert_eq!(cfg2.point.num_proxy, cfg.point.num_proxy);
        assert_eq!(cfg2.bin_score_init, 0.4);
        let [b, n, m] = [1, 40, 20];
        let (h, w) = (cfg.image.image_h, cfg.image.image_w);
        let pc = Tensor::<3>::random([b, 3, n], Distribution::Default, &device);
        let idx: Vec<i32> = (0..n).map(|k| (k % m) as i32).collect();
        let node = pc.clone().narrow(2, 0, m);
        let input = CoarseInput {
            img: Tensor::<4>::random([b, 3, 4 * h, 4 * w], Distribution::Default, &device),
            pc,
            node2proxy: crate::ops::nearest_indices(
                node.clone(),
                node.clone().narrow(2, 0, cfg.point.num_proxy),
            ),
            node,
            pt2node: Tensor::from_data(TensorData::new(idx, [b, n]), &device),
        };
        let a = model.forward(input.clone()).log_assign.into_data();
        let c = loaded.forward(input).log_assign.into_data();
        assert_eq!(a, c, "bit-identical after the round trip");
        // a missing folder is an error naming the file
        let err =
            load_checkpoint(dir.join("nope"), |c: &CoarseI2PConfig| c.init(&device)).unwrap_err();
        assert!(err.to_string().contains("config.json"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
