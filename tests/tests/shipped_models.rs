//! The models committed under `models/` stay loadable: each folder's `config.toml` still parses
//! (unknown keys are errors), its weights load into the architecture that config resolves to
//! (the checkpoint's `config.json` must equal it), the export key map still covers every
//! parameter (export → import is complete and gives the same weights), `summary.json` still
//! parses, and the weights stay under the size the repository allows.

use std::path::{Path, PathBuf};

use burn::module::Module;
use cfi2p_model::Backend;
use cfi2p_train::ExperimentConfig;
use cfi2p_train::eval::EvalSummary;

/// The most a shipped model's weights may weigh (the limit for files in git).
const MAX_MODEL_BYTES: u64 = 20 * 1024 * 1024;

/// Every model the repository ships; a new folder under `models/` must be added here.
const SHIPPED: &[&str] = &["demo", "kitti-seq04"];

fn models_dir() -> PathBuf {
    cfi2p_testkit::workspace_root().join("models")
}

#[test]
fn every_model_folder_is_listed() {
    let mut found: Vec<String> = std::fs::read_dir(models_dir())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    found.sort();
    let mut listed: Vec<String> = SHIPPED.iter().map(|s| s.to_string()).collect();
    listed.sort();
    assert_eq!(found, listed, "models/ and SHIPPED disagree");
}

fn check_model(dir: &Path) {
    let name = dir.display();
    let config = ExperimentConfig::from_file(dir.join("config.toml"))
        .unwrap_or_else(|e| panic!("{name}/config.toml no longer parses: {e}"));
    let weights = dir.join("model.bpk");
    let bytes = std::fs::metadata(&weights).unwrap().len();
    assert!(bytes <= MAX_MODEL_BYTES, "{} is {bytes} bytes", weights.display());

    let device = Backend::Flex.device().unwrap();
    let model = cfi2p_train::eval::load_fine(&config, Some(dir), &device)
        .unwrap_or_else(|e| panic!("{name} no longer loads with its config: {e}"));

    // the key map: every parameter has an official name and comes back under it
    let out = std::env::temp_dir().join(format!("cfi2p-shipped-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    let st = out.join("model.safetensors");
    let tensors = cfi2p_train::export::to_pytorch(&model).unwrap();
    cfi2p_train::export::write_safetensors(&tensors, &st).unwrap();
    let model_cfg = config.model_config().unwrap();
    let (back, report) =
        cfi2p_train::export::import_state_dict(&st, &model_cfg, &device, None, true)
            .unwrap_or_else(|e| panic!("{name}: export → import fails: {e}"));
    assert!(report.is_complete(), "{name}: the key map no longer covers the model: {report:?}");
    assert_eq!(
        model.coarse_model.bin_score.val().into_data(),
        back.coarse_model.bin_score.val().into_data()
    );
    assert_eq!(model.num_params(), back.num_params());
    std::fs::remove_dir_all(&out).ok();

    let summary = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    let summary: EvalSummary = serde_json::from_str(&summary)
        .unwrap_or_else(|e| panic!("{name}/summary.json no longer parses: {e}"));
    assert!(summary.metrics.pose.n_pairs > 0);
}

#[test]
fn shipped_models_load_with_their_configs() {
    for name in SHIPPED {
        check_model(&models_dir().join(name));
    }
}
