//! Loading the official PyTorch `state_dict` (safetensors or `.pth`) into the Burn modules.
//!
//! # Key map (PyTorch → Burn)
//!
//! Rust field names are the PyTorch attribute names, so only what Rust cannot spell changes.
//! Applied in this order, to every key:
//!
//! | rule | PyTorch | Burn |
//! |---|---|---|
//! | 1. BN step counters are ignored (they do not affect eval, nor train mode with momentum 0.1) | `….num_batches_tracked` | — |
//! | 2. the second registration of the image MiniResNet / patch conv (spec §2.3) is checked bit-equal to the readable copy, then ignored | `…embeddings.embedding_layers.0.*`, `…embeddings.embedding_layers.1.*` | (`…embeddings.mini_resnet.*`, `…embeddings.patch_embeddings.*`) |
//! | 3. `nn.Sequential` members are fields `m<index>` of a struct named like the Sequential | `conv_layers.3.weight`, `net.1.bias`, `layer_2.0.weight`, `shortcut.0.weight`, `fc_delta.2.bias`, `fc_gamma.0.weight`, `mlp.2.weight` | `conv_layers.m3.weight`, `net.m1.beta`, `layer_2.m0.weight`, … |
//! | 4. upper-case ModuleList names become snake case | `pixel_to_node_LA.0.…` | `pixel_to_node_la.0.…` |
//! | 5. 0-d parameters (`bin_score`) become shape `[1]` | `bin_score` `[]` | `bin_score` `[1]` |
//!
//! Burn's `PyTorchToBurnAdapter` then transposes `Linear` weights (`[out, in]` → `[in, out]`)
//! and renames normalisation `weight`/`bias` to `gamma`/`beta`. `nn.ModuleList` indices stay as
//! they are (`Vec` fields). The reverse map is used to name PyTorch keys in errors.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::burn_pack::Tensor as PackTensor;
use burn::store::{
    ApplyError, ModuleSnapshot, ModuleStore, PyTorchToBurnAdapter, PytorchStore, SafetensorsStore,
};
use burn::tensor::DType;

/// Errors of weight loading and fixture reading.
#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    /// The file could not be read or parsed.
    #[error("could not read weights from {path}: {message}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The reader's message.
        message: String,
    },
    /// A requested tensor is not in the state dict.
    #[error("tensor `{0}` not found")]
    NotFound(String),
    /// A tensor's shape differs from the module parameter's.
    #[error(
        "shape mismatch for `{key}` (module path `{path}`): module expects {expected:?}, file has {found:?}"
    )]
    ShapeMismatch {
        /// The PyTorch key.
        key: String,
        /// The Burn module path.
        path: String,
        /// The module parameter's shape.
        expected: Vec<usize>,
        /// The file's shape.
        found: Vec<usize>,
    },
    /// Any other per-tensor error while applying (dtype, adapter, data).
    #[error("could not apply `{key}`: {message}")]
    Apply {
        /// The PyTorch key.
        key: String,
        /// What went wrong.
        message: String,
    },
    /// Two registrations of the same PyTorch module hold different values (spec §2.3).
    #[error("duplicated keys differ: `{0}` vs `{1}`")]
    DuplicateMismatch(String, String),
    /// A strict load found module parameters without a value or unused file tensors.
    #[error("strict load failed: {} missing ({}), {} unused ({})", missing.len(), preview(missing), unused.len(), preview(unused))]
    Incomplete {
        /// Module paths with no tensor in the file.
        missing: Vec<String>,
        /// File keys that no parameter took.
        unused: Vec<String>,
    },
    /// An integer tensor holds a value outside the model's `i32` integers (Burn's narrowing
    /// cast would panic on it).
    #[error("tensor `{key}` of {file}: value {value} does not fit the model's i32 integers")]
    IntOutOfRange {
        /// The key.
        key: String,
        /// The file the state dict was read from.
        file: String,
        /// The first value out of range.
        value: i64,
    },
    /// A tensor has an unexpected dtype for the requested conversion.
    #[error("tensor `{key}` has dtype {found:?}, expected {expected}")]
    DType {
        /// The key.
        key: String,
        /// What the caller asked for.
        expected: &'static str,
        /// What the file holds.
        found: DType,
    },
}

fn preview(keys: &[String]) -> String {
    let mut s: Vec<&str> = keys.iter().take(5).map(String::as_str).collect();
    if keys.len() > 5 {
        s.push("…");
    }
    s.join(", ")
}

/// What a load did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Burn module paths that received a tensor.
    pub applied: Vec<String>,
    /// Burn module paths with no tensor in the file.
    pub missing: Vec<String>,
    /// PyTorch keys no parameter took.
    pub unused: Vec<String>,
    /// PyTorch keys skipped on purpose (rules 1 and 2 of the key map).
    pub ignored: Vec<String>,
}

impl LoadReport {
    /// Whether every parameter was set and every file tensor used.
    pub fn is_complete(&self) -> bool {
        self.missing.is_empty() && self.unused.is_empty()
    }
}

/// A PyTorch-named tensor collection (a `state_dict`, or a fixture file).
#[derive(Clone, Default)]
pub struct StateDict {
    tensors: BTreeMap<String, PackTensor>,
    /// The file it was read from, for error messages.
    origin: Option<PathBuf>,
}

impl std::fmt::Debug for StateDict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StateDict").field("len", &self.tensors.len()).finish()
    }
}

impl StateDict {
    /// Reads every tensor of a safetensors file.
    pub fn from_safetensors(path: impl AsRef<Path>) -> Result<Self, WeightError> {
        let path = path.as_ref();
        let mut store = SafetensorsStore::from_file(path);
        let tensors = store
            .get_all_tensors()
            .map_err(|e| WeightError::Read { path: path.to_path_buf(), message: e.to_string() })?;
        Ok(Self { tensors: tensors.clone(), origin: Some(path.to_path_buf()) })
    }

    /// Reads a PyTorch `.pth` checkpoint (a bare `state_dict`, or one under `top_level_key`,
    /// e.g. `"state_dict"`) through Burn's `PytorchStore`, zip or legacy format. Tested on
    /// torch-written files in `tests/pth_import.rs` (fixtures made by `make_pth.py`).
    pub fn from_pytorch(
        path: impl AsRef<Path>,
        top_level_key: Option<&str>,
    ) -> Result<Self, WeightError> {
        let path = path.as_ref();
        // Burn renumbers index gaps by default (`conv_layers.{0,1,3,4}` → `{0,1,2,3}`); the key
        // map keeps PyTorch's indices (`m3`), so the keys must come through unchanged.
        let mut store = PytorchStore::from_file(path).map_indices_contiguous(false);
        if let Some(key) = top_level_key {
            store = store.with_top_level_key(key);
        }
        let tensors = store
            .get_all_tensors()
            .map_err(|e| WeightError::Read { path: path.to_path_buf(), message: e.to_string() })?;
        Ok(Self { tensors: tensors.clone(), origin: Some(path.to_path_buf()) })
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// All keys, sorted.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// Whether `key` is present.
    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// The shape of `key`.
    pub fn shape(&self, key: &str) -> Result<Vec<usize>, WeightError> {
        let t = self.get(key)?;
        Ok(t.shape.to_vec())
    }

    /// The entries under `prefix.`, with the prefix removed.
    pub fn with_prefix(&self, prefix: &str) -> StateDict {
        let p = format!("{prefix}.");
        let tensors = self
            .tensors
            .iter()
            .filter_map(|(k, t)| k.strip_prefix(&p).map(|rest| (rest.to_string(), t.clone())))
            .collect();
        StateDict { tensors, origin: self.origin.clone() }
    }

    /// The file it was read from, as error messages name it.
    fn origin_name(&self) -> String {
        self.origin
            .as_ref()
            .map_or_else(|| "an in-memory state dict".into(), |p| p.display().to_string())
    }

    fn get(&self, key: &str) -> Result<&PackTensor, WeightError> {
        self.tensors.get(key).ok_or_else(|| WeightError::NotFound(key.to_string()))
    }

    /// The raw data of `key`.
    pub fn data(&self, key: &str) -> Result<TensorData, WeightError> {
        let t = self.get(key)?.clone();
        let (_, dtype, shape, _, bytes) = t
            .into_parts()
            .map_err(|e| WeightError::Apply { key: key.to_string(), message: e.to_string() })?;
        Ok(TensorData::from_bytes(bytes, shape, dtype))
    }

    /// A float tensor (F32 or F64 in the file).
    pub fn float<const D: usize>(
        &self,
        key: &str,
        device: &Device,
    ) -> Result<Tensor<D>, WeightError> {
        let data = self.data(key)?;
        let data = match data.dtype() {
            DType::F32 => data,
            DType::F64 => data.convert::<f32>(),
            found => {
                return Err(WeightError::DType { key: key.into(), expected: "F32/F64", found });
            }
        };
        Ok(Tensor::from_data(data.reshape_to::<D>(key)?, device))
    }

    /// An integer tensor (I64, I32 or U8 in the file).
    pub fn int<const D: usize>(
        &self,
        key: &str,
        device: &Device,
    ) -> Result<Tensor<D, Int>, WeightError> {
        let data = self.data(key)?;
        let data = match data.dtype() {
            DType::I64 => {
                // checked first: Burn's cast panics on a value i32 cannot hold
                let values = data.as_slice::<i64>().map_err(|e| WeightError::Apply {
                    key: key.to_string(),
                    message: format!("{e:?}"),
                })?;
                if let Some(&value) = values.iter().find(|v| i32::try_from(**v).is_err()) {
                    return Err(WeightError::IntOutOfRange {
                        key: key.to_string(),
                        file: self.origin_name(),
                        value,
                    });
                }
                data.convert::<i32>()
            }
            DType::I32 | DType::U8 => data.convert::<i32>(),
            found => {
                return Err(WeightError::DType { key: key.into(), expected: "I64/I32/U8", found });
            }
        };
        Ok(Tensor::from_data(data.reshape_to::<D>(key)?, device))
    }

    /// A boolean tensor stored as U8 0/1.
    pub fn bool<const D: usize>(
        &self,
        key: &str,
        device: &Device,
    ) -> Result<Tensor<D, Bool>, WeightError> {
        Ok(self.int::<D>(key, device)?.equal_elem(1))
    }

    /// A scalar (a 0-d or one-element tensor) as f64.
    pub fn scalar(&self, key: &str) -> Result<f64, WeightError> {
        let data = self.data(key)?;
        let v: Vec<f64> = match data.dtype() {
            DType::F32 => data.try_to_vec::<f32>().map(|v| v.into_iter().map(f64::from).collect()),
            DType::F64 => data.try_to_vec::<f64>(),
            DType::I64 => {
                data.try_to_vec::<i64>().map(|v| v.into_iter().map(|x| x as f64).collect())
            }
            DType::U8 => data.try_to_vec::<u8>().map(|v| v.into_iter().map(f64::from).collect()),
            found => return Err(WeightError::DType { key: key.into(), expected: "scalar", found }),
        }
        .map_err(|e| WeightError::Apply { key: key.into(), message: format!("{e:?}") })?;
        v.first().copied().ok_or_else(|| WeightError::NotFound(key.to_string()))
    }
}

trait ReshapeTo {
    fn reshape_to<const D: usize>(self, key: &str) -> Result<TensorData, WeightError>;
}

impl ReshapeTo for TensorData {
    /// 0-d data becomes `[1]`; other ranks must match `D`.
    fn reshape_to<const D: usize>(self, key: &str) -> Result<TensorData, WeightError> {
        let rank = self.shape().len();
        if rank == D {
            return Ok(self);
        }
        if rank == 0 && D == 1 {
            return Ok(TensorData::from_bytes_vec(self.as_bytes().to_vec(), [1], self.dtype()));
        }
        Err(WeightError::ShapeMismatch {
            key: key.to_string(),
            path: key.to_string(),
            expected: vec![0; D],
            found: self.shape().to_vec(),
        })
    }
}

/// The `nn.Sequential` attribute names of the reference (key-map rule 3).
const SEQUENTIALS: [&str; 9] = [
    "conv_layers",
    "shortcut",
    "net",
    "layer_1",
    "layer_2",
    "layer_3",
    "fc_delta",
    "fc_gamma",
    "mlp",
];

/// Duplicate registrations (key-map rule 2): `(duplicate prefix, readable prefix)`.
const DUPLICATES: [(&str, &str); 2] = [
    ("embeddings.embedding_layers.0.", "embeddings.mini_resnet."),
    ("embeddings.embedding_layers.1.", "embeddings.patch_embeddings."),
];

/// Maps one PyTorch key to its Burn module path (key-map rules 3 and 4).
pub fn burn_path(key: &str) -> String {
    let parts: Vec<&str> = key.split('.').collect();
    let mut out: Vec<String> = Vec::with_capacity(parts.len());
    for (i, part) in parts.iter().enumerate() {
        let prev_is_sequential = i > 0 && SEQUENTIALS.contains(&parts[i - 1]);
        if prev_is_sequential && part.chars().all(|c| c.is_ascii_digit()) {
            out.push(format!("m{part}"));
        } else if let Some(stem) = part.strip_suffix("_LA") {
            out.push(format!("{stem}_la"));
        } else {
            out.push((*part).to_string());
        }
    }
    out.join(".")
}

/// Loads a PyTorch-named state dict into `module` through the key map above.
///
/// With `strict`, missing parameters or unused tensors are an error ([`WeightError::Incomplete`]);
/// otherwise they are reported. A shape mismatch is always an error naming the key and both
/// shapes.
pub fn load_state_dict<M: ModuleSnapshot>(
    module: &mut M,
    state_dict: &StateDict,
    strict: bool,
) -> Result<LoadReport, WeightError> {
    let mut ignored = Vec::new();
    let mut to_pytorch: HashMap<String, String> = HashMap::new();
    let mut tensors = Vec::new();
    for (key, tensor) in &state_dict.tensors {
        if key.ends_with("num_batches_tracked") {
            ignored.push(key.clone());
            continue;
        }
        let duplicate = DUPLICATES.iter().find_map(|(d, r)| {
            key.find(d).map(|pos| format!("{}{}{}", &key[..pos], r, &key[pos + d.len()..]))
        });
        // a file holding only the `embedding_layers.*` spelling loads through the readable path
        let mapped_key = match duplicate {
            Some(readable) if state_dict.contains(&readable) => {
                let a = state_dict.data(key)?;
                let b = state_dict.data(&readable)?;
                if a.as_bytes() != b.as_bytes() || a.shape() != b.shape() {
                    return Err(WeightError::DuplicateMismatch(key.clone(), readable));
                }
                ignored.push(key.clone());
                continue;
            }
            Some(readable) => readable,
            None => key.clone(),
        };
        let path = burn_path(&mapped_key);
        let (_, dtype, shape, _, bytes) = tensor
            .clone()
            .into_parts()
            .map_err(|e| WeightError::Apply { key: key.clone(), message: e.to_string() })?;
        let shape: Vec<usize> = if shape.is_empty() { vec![1] } else { shape.to_vec() };
        to_pytorch.insert(path.clone(), key.clone());
        tensors.push(PackTensor::new(path, dtype, shape, None, bytes));
    }

    let result = module.apply(tensors, None, Some(Box::new(PyTorchToBurnAdapter)), false);
    let key_of = |path: &str| to_pytorch.get(path).cloned().unwrap_or_else(|| path.to_string());
    if let Some(err) = result.errors.first() {
        return Err(match err {
            ApplyError::ShapeMismatch { path, expected, found } => WeightError::ShapeMismatch {
                key: key_of(path),
                path: path.clone(),
                expected: expected.to_vec(),
                found: found.to_vec(),
            },
            ApplyError::DTypeMismatch { path, expected, found } => WeightError::Apply {
                key: key_of(path),
                message: format!("dtype mismatch: module {expected:?}, file {found:?}"),
            },
            ApplyError::AdapterError { path, message }
            | ApplyError::LoadError { path, message } => {
                WeightError::Apply { key: key_of(path), message: message.clone() }
            }
        });
    }
    let report = LoadReport {
        applied: result.applied.clone(),
        missing: result.missing.iter().map(|(path, _)| path.clone()).collect(),
        unused: result.unused.iter().map(|path| key_of(path)).collect(),
        ignored,
    };
    if strict && !report.is_complete() {
        return Err(WeightError::Incomplete { missing: report.missing, unused: report.unused });
    }
    Ok(report)
}

/// The parameter count as PyTorch's `sum(p.numel() for p in model.parameters())` gives it:
/// every parameter tensor (frozen ones included), but not the BatchNorm running statistics,
/// which Burn's `num_params` counts and PyTorch keeps as buffers.
pub fn num_parameters<M: ModuleSnapshot>(module: &M) -> usize {
    module
        .collect(None, None, false)
        .iter()
        .filter(|t| !(t.name.ends_with("running_mean") || t.name.ends_with("running_var")))
        .map(|t| t.shape.iter().product::<usize>())
        .sum()
}

/// Gradients of the parameters named by PyTorch keys, in PyTorch layout (`Linear` weights
/// transposed back to `[out, in]`; `bin_score` stays `[1]`). Keys go through the key map; the
/// `embedding_layers.*` duplicates are not accepted (use the `mini_resnet` / `patch_embeddings`
/// spelling). Parameters without a gradient are absent from the result.
pub fn named_gradients<M: Module>(
    module: &M,
    grads: &burn::tensor::Gradients,
    keys: &[String],
) -> BTreeMap<String, TensorData> {
    struct Visitor<'a> {
        path: Vec<String>,
        wanted: HashMap<String, String>,
        grads: &'a burn::tensor::Gradients,
        out: BTreeMap<String, TensorData>,
    }
    impl burn::module::ModuleVisitor for Visitor<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let path = self.path.join(".");
            let Some(key) = self.wanted.get(&path) else { return };
            let Some(grad) = param.val().grad(self.grads) else { return };
            let data = if D == 2 { grad.transpose().into_data() } else { grad.into_data() };
            self.out.insert(key.clone(), data);
        }
    }
    let wanted = keys
        .iter()
        .map(|k| {
            let path = burn_path(k);
            let path = path
                .strip_suffix(".weight")
                .filter(|_| is_norm_key(k))
                .map(|p| format!("{p}.gamma"))
                .or_else(|| {
                    path.strip_suffix(".bias")
                        .filter(|_| is_norm_key(k))
                        .map(|p| format!("{p}.beta"))
                })
                .unwrap_or(path);
            (path, k.clone())
        })
        .collect();
    let mut visitor = Visitor { path: Vec::new(), wanted, grads, out: BTreeMap::new() };
    module.visit(&mut visitor);
    visitor.out
}

/// Whether a PyTorch key names a normalisation parameter (renamed `gamma`/`beta` in Burn):
/// the reference's LayerNorms (`*_norm`, `norm1`, `norm2`) and BatchNorms (Sequential members
/// 1 and 4 of the residual blocks, member 1 of the MiniPointNet layers and shortcuts).
fn is_norm_key(key: &str) -> bool {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.len() < 2 {
        return false;
    }
    let owner = parts[parts.len() - 2];
    if owner.ends_with("_norm") || owner == "norm1" || owner == "norm2" {
        return true;
    }
    if parts.len() >= 3 {
        let seq = parts[parts.len() - 3];
        let bn_members: &[&str] = match seq {
            "conv_layers" | "net" => &["1", "4"],
            "shortcut" | "layer_1" | "layer_2" | "layer_3" => &["1"],
            _ => &[],
        };
        return bn_members.contains(&owner);
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_map_rules() {
        assert_eq!(
            burn_path(
                "coarse_model.img_transformer.embeddings.mini_resnet.residual_learning.2.conv_layers.3.weight"
            ),
            "coarse_model.img_transformer.embeddings.mini_resnet.residual_learning.2.conv_layers.m3.weight"
        );
        assert_eq!(burn_path("node_fuse_convs.0.net.1.bias"), "node_fuse_convs.0.net.m1.bias");
        assert_eq!(
            burn_path("pixel_to_node_LA.3.mlp.2.weight"),
            "pixel_to_node_la.3.mlp.m2.weight"
        );
        assert_eq!(
            burn_path("i2p_ca_layers.5.attn.query.weight"),
            "i2p_ca_layers.5.attn.query.weight"
        );
        assert_eq!(
            burn_path("group_transformer_0.fc_delta.0.bias"),
            "group_transformer_0.fc_delta.m0.bias"
        );
        assert_eq!(burn_path("bin_score"), "bin_score");
        assert!(is_norm_key("img_sa_layers.5.attention_norm.weight"));
        assert!(is_norm_key("x.residual_learning.0.conv_layers.1.weight"));
        assert!(is_norm_key("point_mlp_1.layer_3.1.bias"));
        assert!(!is_norm_key("x.residual_learning.0.conv_layers.0.weight"));
        assert!(!is_norm_key("node_self_LA.0.mlp.0.weight"));
    }

    /// Fuzz finding (`cfi2p-fuzz`, target `pth` seed #1 and `safetensors`): the fixture
    /// `tiny_state_dict.pth` holds an I64 tensor with 2^33, and `int` went through Burn's
    /// narrowing cast, which panics ("Element cannot be represented in the target type").
    #[test]
    fn an_i64_beyond_i32_is_an_error_naming_file_and_key() {
        let dir = std::env::temp_dir().join(format!("cfi2p-weights-i64-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("big.safetensors");
        let values: Vec<u8> = [7i64, 1 << 33].iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![2], &values)
            .unwrap();
        std::fs::write(&path, safetensors::serialize([("steps", view)], None).unwrap()).unwrap();
        let dict = StateDict::from_safetensors(&path).unwrap();
        let device = Device::flex();
        let message = dict.int::<1>("steps", &device).unwrap_err().to_string();
        assert!(
            message.contains("big.safetensors")
                && message.contains("`steps`")
                && message.contains("8589934592"),
            "{message}"
        );
        // in range it still converts
        let small: Vec<u8> = [7i64, -3].iter().flat_map(|v| v.to_le_bytes()).collect();
        let view =
            safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![2], &small).unwrap();
        std::fs::write(&path, safetensors::serialize([("steps", view)], None).unwrap()).unwrap();
        let dict = StateDict::from_safetensors(&path).unwrap();
        let ints = dict.int::<1>("steps", &device).unwrap().into_data();
        assert_eq!(ints.try_to_vec::<i32>().unwrap(), vec![7, -3]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
