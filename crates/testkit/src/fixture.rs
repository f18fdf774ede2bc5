//! A recorded fixture file (safetensors), read whole, with typed access by tensor name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

/// One safetensors file; every accessor panics with the file and tensor named, as a test
/// should on a malformed fixture.
#[derive(Debug)]
pub struct Fixture {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl Fixture {
    /// Reads `dir/name`.
    pub fn open(dir: &Path, name: &str) -> Self {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        Self { path, bytes }
    }

    fn view(&self, name: &str) -> (Dtype, Vec<u8>, Vec<usize>) {
        let tensors = SafeTensors::deserialize(&self.bytes)
            .unwrap_or_else(|e| panic!("{}: {e}", self.path.display()));
        let view = tensors
            .tensor(name)
            .unwrap_or_else(|e| panic!("{}: `{name}`: {e}", self.path.display()));
        (view.dtype(), view.data().to_vec(), view.shape().to_vec())
    }

    fn typed(&self, name: &str, dtype: Dtype) -> (Vec<u8>, Vec<usize>) {
        let (found, bytes, shape) = self.view(name);
        assert_eq!(found, dtype, "{}: `{name}` dtype", self.path.display());
        (bytes, shape)
    }

    /// A tensor's shape.
    pub fn shape(&self, name: &str) -> Vec<usize> {
        self.view(name).2
    }

    /// A float32 tensor and its shape.
    pub fn f32s(&self, name: &str) -> (Vec<f32>, Vec<usize>) {
        let (bytes, shape) = self.typed(name, Dtype::F32);
        (bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect(), shape)
    }

    /// A float64 tensor, or a float32 one widened, and its shape.
    pub fn f64s(&self, name: &str) -> (Vec<f64>, Vec<usize>) {
        let (dtype, bytes, shape) = self.view(name);
        let values = match dtype {
            Dtype::F64 => {
                bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
            }
            Dtype::F32 => bytes
                .chunks_exact(4)
                .map(|c| f64::from(f32::from_le_bytes(c.try_into().unwrap())))
                .collect(),
            other => panic!("{}: `{name}` has dtype {other:?}", self.path.display()),
        };
        (values, shape)
    }

    /// An int64 tensor and its shape.
    pub fn i64s(&self, name: &str) -> (Vec<i64>, Vec<usize>) {
        let (bytes, shape) = self.typed(name, Dtype::I64);
        (bytes.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect(), shape)
    }

    /// A u8 tensor and its shape.
    pub fn u8s(&self, name: &str) -> (Vec<u8>, Vec<usize>) {
        self.typed(name, Dtype::U8)
    }

    /// A bool tensor (stored as u8) and its shape.
    pub fn bools(&self, name: &str) -> (Vec<bool>, Vec<usize>) {
        let (bytes, shape) = self.typed(name, Dtype::U8);
        (bytes.iter().map(|&b| b != 0).collect(), shape)
    }

    /// The `info` JSON object of the file's metadata, values as strings.
    pub fn info(&self) -> HashMap<String, String> {
        let (_, metadata) = SafeTensors::read_metadata(&self.bytes)
            .unwrap_or_else(|e| panic!("{}: {e}", self.path.display()));
        let info = metadata
            .metadata()
            .as_ref()
            .and_then(|m| m.get("info"))
            .unwrap_or_else(|| panic!("{}: no `info` metadata", self.path.display()));
        let json: serde_json::Value = serde_json::from_str(info)
            .unwrap_or_else(|e| panic!("{}: `info`: {e}", self.path.display()));
        json.as_object()
            .unwrap_or_else(|| panic!("{}: `info` is not an object", self.path.display()))
            .iter()
            .map(|(k, v)| {
                (k.clone(), v.as_str().map(String::from).unwrap_or_else(|| v.to_string()))
            })
            .collect()
    }
}
