//! `StateDict::from_pytorch` on files written by a real `torch.save` (torch 2.15): the tiny
//! model's state_dict under the official key names, in the zip format and, wrapped under a
//! top-level key, in the legacy pickle format, against the same tensors in safetensors.
//! The fixtures are committed next to this file (`fixtures/pth/`, made by `make_pth.py` there).

use std::collections::BTreeSet;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::ModuleSnapshot;
use burn::tensor::DType;
use cfi2p_model::StateDict;
use cfi2p_model::fine::{FineI2P, FineI2PConfig};
use cfi2p_model::weights::{load_state_dict, num_parameters};

/// Tensors in the fixture (`make_pth.py` prints it).
const TENSORS: usize = 640;
/// BatchNorm step counters in the fixture: 0-d int64, set to `COUNTER_BASE + i`.
const COUNTERS: usize = 50;
/// Above 2^32, so a reader that keeps only 32 bits of an int64 is caught.
const COUNTER_BASE: i64 = 1 << 33;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pth").join(name)
}

fn reference() -> StateDict {
    StateDict::from_safetensors(fixture("tiny_reference.safetensors")).unwrap()
}

/// The train crate's `preset = "tiny"`; a size that differs from the fixture fails the
/// strict load with the key.
fn tiny_config() -> FineI2PConfig {
    FineI2PConfig::tiny()
}

/// Same keys, and per key the same dtype, shape and bytes (bit-identical values).
fn assert_same(what: &str, got: &StateDict, expected: &StateDict) {
    let got_keys: BTreeSet<&str> = got.keys().collect();
    let expected_keys: BTreeSet<&str> = expected.keys().collect();
    let extra: Vec<&&str> = got_keys.difference(&expected_keys).take(5).collect();
    let absent: Vec<&&str> = expected_keys.difference(&got_keys).take(5).collect();
    assert!(
        extra.is_empty() && absent.is_empty(),
        "{what}: {} keys, reference {}; not in the reference: {extra:?}; not read: {absent:?}",
        got_keys.len(),
        expected_keys.len(),
    );
    for key in expected.keys() {
        let a = got.data(key).unwrap();
        let b = expected.data(key).unwrap();
        assert_eq!(a.dtype(), b.dtype(), "{what}: dtype of `{key}`");
        assert_eq!(a.shape(), b.shape(), "{what}: shape of `{key}`");
        assert_eq!(got.shape(key).unwrap(), expected.shape(key).unwrap(), "{what}: `{key}`");
        assert!(a.as_bytes() == b.as_bytes(), "{what}: values of `{key}` differ");
    }
}

/// What the fixture is meant to hold, so that the reference itself is not vacuous.
fn check_reference(sd: &StateDict) {
    assert_eq!(sd.len(), TENSORS);
    assert!(sd.shape("bin_score").unwrap().is_empty(), "bin_score must be 0-d");
    assert!(sd.shape("coarse_model.bin_score").unwrap().is_empty());
    let counters: Vec<&str> = sd.keys().filter(|k| k.ends_with("num_batches_tracked")).collect();
    assert_eq!(counters.len(), COUNTERS);
    let mut values = BTreeSet::new();
    for key in &counters {
        let data = sd.data(key).unwrap();
        assert_eq!(data.dtype(), DType::I64, "{key}");
        assert!(data.shape().is_empty(), "{key} must be 0-d");
        let v = data.try_to_vec::<i64>().unwrap()[0];
        assert!((COUNTER_BASE..COUNTER_BASE + COUNTERS as i64).contains(&v), "{key}: {v}");
        values.insert(v);
    }
    assert!(values.len() > 1, "counters all equal: {values:?}");
    // the gaps of nn.Sequential indices (ReLUs have no parameters) must survive the reader
    assert!(sd.keys().any(|k| k.ends_with("conv_layers.3.weight")));
    assert!(sd.keys().any(|k| k.ends_with("fc_delta.2.weight")));
}

#[test]
fn zip_state_dict_reads_bit_identical() {
    let expected = reference();
    check_reference(&expected);
    let path = fixture("tiny_state_dict.pth");
    let got = StateDict::from_pytorch(&path, None).unwrap_or_else(|e| panic!("{e}"));
    assert_same("tiny_state_dict.pth", &got, &expected);
}

#[test]
fn legacy_checkpoint_under_a_top_level_key_reads_bit_identical() {
    let expected = reference();
    let path = fixture("tiny_checkpoint_legacy.pth");
    let got = StateDict::from_pytorch(&path, Some("model")).unwrap_or_else(|e| panic!("{e}"));
    assert_same("tiny_checkpoint_legacy.pth[model]", &got, &expected);
}

fn loaded(sd: &StateDict, device: &Device) -> FineI2P {
    let mut model = tiny_config().init(device);
    let report = load_state_dict(&mut model, sd, true).unwrap_or_else(|e| panic!("{e}"));
    assert!(report.is_complete(), "{report:?}");
    assert!(report.missing.is_empty() && report.unused.is_empty());
    // ignored on purpose: the step counters and the duplicate registrations
    let ignored = sd
        .keys()
        .filter(|k| {
            k.ends_with("num_batches_tracked") || k.contains("embeddings.embedding_layers.")
        })
        .count();
    assert_eq!(report.ignored.len(), ignored, "{:?}", report.ignored);
    assert_eq!(report.applied.len(), TENSORS - report.ignored.len());
    model
}

#[test]
fn pth_loads_strictly_into_the_tiny_model_like_the_safetensors() {
    let device = Device::flex();
    let path = fixture("tiny_state_dict.pth");
    let from_pth = StateDict::from_pytorch(&path, None).unwrap_or_else(|e| panic!("{e}"));
    let reference = reference();
    let a = loaded(&from_pth, &device);
    let b = loaded(&reference, &device);

    let expected_params: usize = reference
        .keys()
        .filter(|k| {
            !(k.ends_with("num_batches_tracked")
                || k.ends_with("running_mean")
                || k.ends_with("running_var")
                || k.contains("embeddings.embedding_layers."))
        })
        .map(|k| reference.shape(k).unwrap().iter().product::<usize>())
        .sum();
    assert_eq!(num_parameters(&a), expected_params);
    assert_eq!(num_parameters(&b), expected_params);

    let fresh = tiny_config().init(&device).collect(None, None, false);
    let ta = a.collect(None, None, false);
    let tb = b.collect(None, None, false);
    assert_eq!(ta.len(), tb.len());
    let mut changed = 0;
    for ((x, y), f) in ta.iter().zip(&tb).zip(&fresh) {
        assert_eq!(x.name, y.name);
        let dx = burn::store::bridge::to_data(x).unwrap();
        let dy = burn::store::bridge::to_data(y).unwrap();
        let df = burn::store::bridge::to_data(f).unwrap();
        assert_eq!((dx.dtype(), dx.shape()), (dy.dtype(), dy.shape()), "{}", x.name);
        assert!(
            dx.as_bytes() == dy.as_bytes(),
            "`{}` differs between .pth and safetensors",
            x.name
        );
        changed += usize::from(dx.as_bytes() != df.as_bytes());
    }
    // the load replaced the initial values (497 of 498 tensors differ from a fresh model with
    // the committed fixture; half leaves room for a regenerated one)
    assert!(changed * 2 > ta.len(), "only {changed} of {} tensors differ from init", ta.len());
}

#[test]
fn a_truncated_pth_is_an_error_naming_the_file() {
    let dir = std::env::temp_dir().join(format!("cfi2p-pth-import-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (name, top) in
        [("tiny_state_dict.pth", None), ("tiny_checkpoint_legacy.pth", Some("model"))]
    {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let path = dir.join(format!("truncated_{name}"));
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let result = catch_unwind(AssertUnwindSafe(|| StateDict::from_pytorch(&path, top)));
        let result = result.unwrap_or_else(|_| panic!("{name}: the reader panicked"));
        let err = result.expect_err(&format!("{name}: a truncated file was accepted")).to_string();
        assert!(err.contains(&path.display().to_string()), "{name}: {err}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
