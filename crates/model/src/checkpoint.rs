//! Native checkpoints: the module in burnpack beside its resolved config as JSON, so a model is
//! re-created with exactly the sizes it was trained with (Burn guide `inference.rs` pattern).

use std::path::{Path, PathBuf};

use burn::config::Config;
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::store::burn_pack::{HEADER_SIZE, Header};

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

/// The fields of this crate's configs that count layers or blocks: each such unit holds at
/// least one tensor of the weights, so a count above the tensors of the weights file belongs
/// to another (or a corrupt) config. `init` builds that many modules before any weight is read.
const LAYER_COUNTS: [&str; 9] = [
    "num_sa_layer",
    "num_ca_layer_coarse",
    "num_ca_layer_fine",
    "num_knn_layer",
    "node_fuse_res_num",
    "img_fuse_res_num",
    "linear_attention_num",
    "pixel_pos_embed_convs_res_num",
    "pt_head_res_num",
];

/// Checks the sizes of a config against the weights file before `init` allocates by them:
/// a layer count ([`LAYER_COUNTS`]) at most the file's `tensors`, and any other count (widths,
/// heads, image sizes) at most the file's `bytes` (a model cannot be wider than its weights).
fn check_sizes(
    value: &serde_json::Value,
    at: &str,
    tensors: usize,
    bytes: u64,
) -> Result<(), String> {
    match value {
        serde_json::Value::Object(map) => {
            for (key, v) in map {
                let path = if at.is_empty() { key.clone() } else { format!("{at}.{key}") };
                if let Some(n) = v.as_u64() {
                    if LAYER_COUNTS.contains(&key.as_str()) && n > tensors as u64 {
                        return Err(format!(
                            "`{path}` = {n} layers, but the weights file holds {tensors} tensors \
                             (config and weights of different models?)"
                        ));
                    }
                    if n > bytes {
                        return Err(format!(
                            "`{path}` = {n} is larger than the {bytes}-byte weights file"
                        ));
                    }
                }
                check_sizes(v, &path, tensors, bytes)?;
            }
            Ok(())
        }
        serde_json::Value::Array(items) => {
            items.iter().try_for_each(|v| check_sizes(v, at, tensors, bytes))
        }
        _ => Ok(()),
    }
}

/// Checks the burnpack header against the file: Burn's reader allocates the metadata size the
/// header claims (up to its own 100 MiB cap) before it reads any, so a corrupt size field in a
/// 300 KB file would cost 100 MiB. A file too short for a header is left to Burn's reader.
fn check_weights_header(path: &Path, bytes: u64) -> Result<(), String> {
    use std::io::Read;
    let mut head = [0u8; HEADER_SIZE];
    let mut file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    if file.read_exact(&mut head).is_err() {
        return Ok(());
    }
    match Header::from_bytes(&head) {
        Ok(header) if HEADER_SIZE as u64 + header.metadata_size as u64 > bytes => Err(format!(
            "the header claims {} bytes of metadata, the file has {bytes} (truncated or corrupt?)",
            header.metadata_size
        )),
        _ => Ok(()),
    }
}

/// The message of a caught panic.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "a panic without a message".into())
}

/// Reads a checkpoint written by [`save_checkpoint`]: the config, the weights, then
/// `init(&config)` loaded with them.
///
/// The config's sizes are checked against the weights file first (`check_sizes`): `init`
/// trusts them, and a corrupt count (`num_ca_layer_coarse = 4294967296`) would otherwise ask
/// for terabytes and abort the process.
pub fn load_checkpoint<M: Module, C: Config>(
    dir: impl AsRef<Path>,
    init: impl FnOnce(&C) -> M,
) -> Result<(M, C), CheckpointError> {
    let dir = dir.as_ref();
    let cfg = dir.join(CONFIG_FILE);
    let config = C::load(&cfg)
        .map_err(|e| CheckpointError::Config { path: cfg.clone(), message: e.to_string() })?;
    let weights = dir.join(WEIGHTS_FILE);
    let weights_error =
        |message: String| CheckpointError::Weights { path: weights.clone(), message };
    let bytes = std::fs::metadata(&weights).map_err(|e| weights_error(e.to_string()))?.len();
    check_weights_header(&weights, bytes).map_err(weights_error)?;
    let record = ModuleRecord::load(&weights).map_err(|e| weights_error(e.to_string()))?;
    let sizes = serde_json::to_value(&config)
        .map_err(|e| e.to_string())
        .and_then(|v| check_sizes(&v, "", record.len(), bytes));
    sizes.map_err(|message| CheckpointError::Config { path: cfg.clone(), message })?;
    // `init` asserts that its config is consistent (ours: equal widths, heads dividing the
    // width; Burn's `Dropout`: a probability in [0, 1)), which is right for a config built in
    // code; read from a file, a failed assertion is bad input and becomes an error naming the
    // file. Nothing outlives the unwind but the config, which `init` only reads.
    let model = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| init(&config))).map_err(
        |panic| CheckpointError::Config {
            path: cfg.clone(),
            message: format!("not a consistent model config: {}", panic_message(&*panic)),
        },
    )?;
    let model = model.try_load_record(record).map_err(|e| weights_error(e.to_string()))?;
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

    /// Fuzz finding (`cfi2p-fuzz --target checkpoint --replay 0x3be902f2e97a7081`): a
    /// `config.json` of the tiny model with `num_ca_layer_coarse = 4294967296` made `init`
    /// reserve 6.7 TB for the layer list and abort the process before the weights were read.
    #[test]
    fn a_config_larger_than_its_weights_is_an_error_before_init() {
        let device = Device::flex();
        let cfg = CoarseI2PConfig::tiny();
        let dir = std::env::temp_dir().join(format!("cfi2p-ckpt-sizes-{}", std::process::id()));
        save_checkpoint(&cfg.init(&device), &cfg, &dir).unwrap();
        let path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&path).unwrap();
        let layers = format!("\"num_ca_layer_coarse\": {}", cfg.num_ca_layer_coarse);
        assert!(text.contains(&layers), "{text}");
        let built = std::cell::Cell::new(false);
        let load = |text: String| {
            std::fs::write(&path, text).unwrap();
            load_checkpoint(&dir, |c: &CoarseI2PConfig| {
                built.set(true);
                c.init(&device)
            })
            .map(|(_, c)| c)
        };
        let err = load(text.replace(&layers, "\"num_ca_layer_coarse\": 4294967296")).unwrap_err();
        let message = err.to_string();
        assert!(
            message.contains("config.json")
                && message.contains("num_ca_layer_coarse")
                && message.contains("tensors"),
            "{message}"
        );
        // a width beyond the file's bytes, nested
        let err = load(text.replace("\"mlp_dim\": 32", "\"mlp_dim\": 99999999")).unwrap_err();
        assert!(err.to_string().contains("block.mlp_dim"), "{err}");
        assert!(!built.get(), "init must not run on such a config");
        // fuzz findings (`--target checkpoint`, e.g. `--replay 0x0bb69a7aa2f8583e` and
        // `0xfd42ef15575af922`): sizes that `init` asserts on, and Burn's dropout check
        for (from, to, expect) in [
            ("\"num_head\": 2", "\"num_head\": 0", "not divisible by num_head=0"),
            ("\"dropout\": 0.1", "\"dropout\": 1.0", "Dropout probability"),
            ("\"embed_dim\": 16", "\"embed_dim\": 17", "widths differ"),
        ] {
            let message = load(text.replacen(from, to, 1)).unwrap_err().to_string();
            assert!(
                message.contains("config.json")
                    && message.contains("not a consistent model config")
                    && message.contains(expect),
                "{from} → {to}: {message}"
            );
        }
        // the honest config still loads
        assert_eq!(load(text.clone()).unwrap().num_ca_layer_coarse, cfg.num_ca_layer_coarse);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Fuzz finding (`cfi2p-fuzz --target checkpoint`, input saved for case seed
    /// `0x9fbff5054917345f`): a `model.bpk` of 332 KB whose header claims 33 593 849 bytes of
    /// metadata (`f9 99 00 02` at bytes 6–9) made Burn's reader allocate 32 MiB first.
    #[test]
    fn a_weights_header_claiming_more_than_the_file_is_an_error() {
        let device = Device::flex();
        let cfg = CoarseI2PConfig::tiny();
        let dir = std::env::temp_dir().join(format!("cfi2p-ckpt-header-{}", std::process::id()));
        save_checkpoint(&cfg.init(&device), &cfg, &dir).unwrap();
        let path = dir.join(WEIGHTS_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[6..10].copy_from_slice(&[0xf9, 0x99, 0x00, 0x02]);
        std::fs::write(&path, &bytes).unwrap();
        let message =
            load_checkpoint(&dir, |c: &CoarseI2PConfig| c.init(&device)).unwrap_err().to_string();
        assert!(
            message.contains("model.bpk") && message.contains("claims 33593849 bytes of metadata"),
            "{message}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
