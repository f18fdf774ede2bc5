//! Weights under the official PyTorch key names (so the authors' `FineI2P.load_state_dict`
//! accepts them) and the import of the authors' `.pth` into our checkpoint format.
//!
//! Burn → PyTorch, the inverse of the model crate's key map (`cfi2p_model::weights`):
//!
//! | Burn | PyTorch |
//! |---|---|
//! | `…conv_layers.m3.weight` (Sequential member fields `m<i>`) | `…conv_layers.3.weight` |
//! | `pixel_to_node_la.…` (snake-case ModuleLists) | `pixel_to_node_LA.…` |
//! | norm `gamma` / `beta` | `weight` / `bias` |
//! | `Linear` weight `[in, out]` | `[out, in]` (transposed) |
//! | `bin_score` `[1]` | `bin_score` `[]` |
//! | — | `…num_batches_tracked` = 0 (int64) beside every BatchNorm |
//! | `…embeddings.mini_resnet.*`, `…embeddings.patch_embeddings.*` | also written as `…embeddings.embedding_layers.{0,1}.*` (the reference registers them twice) |

use std::collections::BTreeMap;
use std::path::Path;

use burn::store::ModuleSnapshot;
use burn::tensor::DType;
use safetensors::{Dtype, tensor::TensorView};

use crate::error::{Result, TrainError};

/// One exported tensor: PyTorch key, shape, dtype and little-endian bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportTensor {
    /// The PyTorch key.
    pub key: String,
    /// Shape (`[]` for 0-d).
    pub shape: Vec<usize>,
    /// `F32` or `I64`.
    pub dtype: Dtype,
    /// Raw bytes.
    pub bytes: Vec<u8>,
}

/// The PyTorch key of a Burn parameter path (rules of the table above, without the transpose).
pub fn pytorch_key(burn_path: &str) -> String {
    let parts: Vec<&str> = burn_path.split('.').collect();
    let last = parts.len() - 1;
    parts
        .iter()
        .enumerate()
        .map(|(i, part)| {
            let digits = part
                .strip_prefix('m')
                .filter(|d| !d.is_empty() && d.chars().all(|c| c.is_ascii_digit()));
            if let Some(d) = digits {
                d.to_string()
            } else if let Some(stem) = part.strip_suffix("_la") {
                format!("{stem}_LA")
            } else if i == last && *part == "gamma" {
                "weight".into()
            } else if i == last && *part == "beta" {
                "bias".into()
            } else {
                (*part).to_string()
            }
        })
        .collect::<Vec<_>>()
        .join(".")
}

/// The module's tensors under PyTorch names and layouts, duplicates and BatchNorm counters
/// included, sorted by key.
pub fn to_pytorch<M: ModuleSnapshot>(module: &M) -> Result<Vec<ExportTensor>> {
    let mut out: BTreeMap<String, ExportTensor> = BTreeMap::new();
    for t in module.collect(None, None, false) {
        let data = burn::store::bridge::to_data(&t)
            .map_err(|e| TrainError::Other(format!("tensor {}: {e}", t.name)))?;
        if data.dtype() != DType::F32 {
            return Err(TrainError::Other(format!(
                "tensor {}: dtype {:?}, expected f32",
                t.name,
                data.dtype()
            )));
        }
        let mut shape = data.shape().to_vec();
        let mut values: Vec<f32> = data
            .try_to_vec::<f32>()
            .map_err(|e| TrainError::Other(format!("{}: {e:?}", t.name)))?;
        let key = pytorch_key(&t.name);
        let is_norm = t.name.ends_with(".gamma") || t.name.ends_with(".beta");
        if shape.len() == 2 && t.name.ends_with(".weight") && !is_norm {
            // Burn's Linear stores [in, out]; PyTorch [out, in]
            let (r, c) = (shape[0], shape[1]);
            let mut tr = vec![0f32; values.len()];
            for i in 0..r {
                for j in 0..c {
                    tr[j * r + i] = values[i * c + j];
                }
            }
            values = tr;
            shape = vec![c, r];
        }
        if key.ends_with("bin_score") && shape == [1] {
            shape = vec![];
        }
        if key.ends_with(".running_mean") {
            let counter = key.replace(".running_mean", ".num_batches_tracked");
            out.insert(
                counter.clone(),
                ExportTensor {
                    key: counter,
                    shape: vec![],
                    dtype: Dtype::I64,
                    bytes: 0i64.to_le_bytes().to_vec(),
                },
            );
        }
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        out.insert(key.clone(), ExportTensor { key, shape, dtype: Dtype::F32, bytes });
    }
    let duplicates: Vec<ExportTensor> = out
        .values()
        .filter_map(|t| {
            let dup = t
                .key
                .replace("embeddings.mini_resnet.", "embeddings.embedding_layers.0.")
                .replace("embeddings.patch_embeddings.", "embeddings.embedding_layers.1.");
            (dup != t.key).then(|| ExportTensor { key: dup, ..t.clone() })
        })
        .collect();
    for d in duplicates {
        out.insert(d.key.clone(), d);
    }
    Ok(out.into_values().collect())
}

/// Writes the tensors as a safetensors file (atomically).
pub fn write_safetensors(tensors: &[ExportTensor], path: &Path) -> Result<()> {
    // before serialising, and naming `path` (the atomic write would name its temporary file)
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        return Err(TrainError::Other(format!(
            "{}: cannot write: {} is not a folder",
            path.display(),
            dir.display()
        )));
    }
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|t| {
            TensorView::new(t.dtype, t.shape.clone(), &t.bytes)
                .map(|v| (t.key.clone(), v))
                .map_err(|e| TrainError::Other(format!("{}: {e}", t.key)))
        })
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views, None)
        .map_err(|e| TrainError::Other(format!("{}: {e}", path.display())))?;
    crate::checkpoint::write_atomic(path, &bytes)
}

/// Reads a state dict (`.pth` through Burn's PyTorch reader, else safetensors) into a fine
/// model of the given sizes; returns the model and what the load did (applied / missing /
/// unused / ignored keys). With `strict`, a missing or unused key is an error.
pub fn import_state_dict(
    path: &Path,
    config: &cfi2p_model::fine::FineI2PConfig,
    device: &burn::prelude::Device,
    top_level_key: Option<&str>,
    strict: bool,
) -> Result<(cfi2p_model::fine::FineI2P, cfi2p_model::LoadReport)> {
    if !path.is_file() {
        return Err(TrainError::checkpoint(path, "no such file"));
    }
    let is_pth = path.extension().is_some_and(|e| e == "pth" || e == "pt");
    let sd = if is_pth {
        cfi2p_model::StateDict::from_pytorch(path, top_level_key)
    } else {
        cfi2p_model::StateDict::from_safetensors(path)
    }
    .map_err(|e| TrainError::checkpoint(path, e.to_string()))?;
    let mut model = config.init(device);
    let report = cfi2p_model::weights::load_state_dict(&mut model, &sd, strict)
        .map_err(|e| TrainError::checkpoint(path, e.to_string()))?;
    Ok((model, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference's full `FineI2P.state_dict()` (spec §4.3): entries and numbers.
    const OFFICIAL_ENTRIES: usize = 1386;
    const OFFICIAL_NUMBERS: usize = 9_263_936;

    #[test]
    fn official_export_has_the_reference_state_dict_size_and_reloads() {
        let device = cfi2p_model::Backend::Flex.device().unwrap();
        let cfg = cfi2p_model::fine::FineI2PConfig::new();
        let model = cfg.init(&device);
        let tensors = to_pytorch(&model).unwrap();
        let numbers: usize = tensors.iter().map(|t| t.shape.iter().product::<usize>()).sum();
        assert_eq!((tensors.len(), numbers), (OFFICIAL_ENTRIES, OFFICIAL_NUMBERS));
        let path =
            std::env::temp_dir().join(format!("cfi2p-export-{}.safetensors", std::process::id()));
        write_safetensors(&tensors, &path).unwrap();
        let (back, report) = import_state_dict(&path, &cfg, &device, None, true).unwrap();
        assert!(report.is_complete());
        assert_eq!(to_pytorch(&back).unwrap(), tensors, "export → import → export is the identity");
        std::fs::remove_file(&path).ok();
    }

    #[test]
    fn an_output_in_a_missing_folder_names_the_output() {
        let dir = std::env::temp_dir().join(format!("cfi2p-export-nodir-{}", std::process::id()));
        let err = write_safetensors(&[], &dir.join("w.safetensors")).unwrap_err().to_string();
        assert!(
            err.contains("w.safetensors: cannot write") && err.contains("not a folder"),
            "{err}"
        );
    }

    #[test]
    fn keys_invert_the_model_crate_map() {
        for key in [
            "coarse_model.img_transformer.embeddings.mini_resnet.residual_learning.2.conv_layers.3.weight",
            "node_fuse_convs.0.net.1.bias",
            "pixel_to_node_LA.3.mlp.2.weight",
            "i2p_ca_layers.5.attn.query.weight",
            "group_transformer_0.fc_delta.0.bias",
            "bin_score",
        ] {
            let burn = cfi2p_model::weights::burn_path(key);
            assert_eq!(pytorch_key(&burn), key, "{burn}");
        }
        assert_eq!(
            pytorch_key("img_sa_layers.5.attention_norm.gamma"),
            "img_sa_layers.5.attention_norm.weight"
        );
        assert_eq!(pytorch_key("x.conv_layers.m1.beta"), "x.conv_layers.1.bias");
    }
}
