//! Helpers shared by the fault tests: a stage's last checkpoint as comparable values.

#![allow(dead_code)] // each test binary uses its own subset

use std::collections::BTreeMap;
use std::path::Path;

use cfi2p_model::fine::{FineI2P, FineI2PConfig};
use cfi2p_model::{Backend, CoarseI2P, CoarseI2PConfig};
use cfi2p_testkit::model::{float_bits, param_paths};
use cfi2p_train::checkpoint::{self, LAST, OPTIM_FILE};

/// A stage's last checkpoint: its step, every float tensor of the model as bits (weights and
/// BatchNorm statistics) and the optimiser state by tensor and scalar name.
#[derive(Debug, PartialEq)]
pub struct StageState {
    pub step: usize,
    pub weights: Vec<(String, Vec<u32>)>,
    pub optimizer: BTreeMap<String, Vec<u8>>,
}

/// Reads `RUN/<stage>/last.json` and its checkpoint (`stage` is `coarse` or `fine`).
pub fn last_state(run: &Path, stage: &str) -> StageState {
    let stage_dir = run.join(stage);
    let pointer = checkpoint::read_pointer(&stage_dir.join(LAST)).unwrap();
    let dir = stage_dir.join(&pointer.dir);
    let device = Backend::Flex.device().unwrap();
    let (weights, paths) = if stage == "coarse" {
        let init = |c: &CoarseI2PConfig| c.init(&device);
        let (model, _) = checkpoint::load_model(&dir, None::<&CoarseI2PConfig>, init).unwrap();
        (float_bits::<CoarseI2P>(&model), param_paths(&model))
    } else {
        let init = |c: &FineI2PConfig| c.init(&device);
        let (model, _) = checkpoint::load_model(&dir, None::<&FineI2PConfig>, init).unwrap();
        (float_bits::<FineI2P>(&model), param_paths(&model))
    };
    let optimizer = optimizer_state(&dir.join(OPTIM_FILE))
        .into_iter()
        .map(|(key, value)| {
            // `{param id}.{field}`: ids are drawn afresh by every run, paths are not
            let (id, field) = key.split_once('.').unwrap_or((&key, ""));
            let path =
                paths.get(id).unwrap_or_else(|| panic!("optimizer state of no parameter: {key}"));
            (format!("{path}.{field}"), value)
        })
        .collect();
    StageState { step: pointer.step, weights, optimizer }
}

/// The optimiser file's tensors and scalars by name. Burn writes them in its hash map's order,
/// so two equal states need not be equal files.
pub fn optimizer_state(path: &Path) -> BTreeMap<String, Vec<u8>> {
    let reader = burn_pack::Reader::from_file(path).unwrap();
    let mut out: BTreeMap<String, Vec<u8>> = reader
        .tensor_names()
        .into_iter()
        .map(|name| (name.to_string(), reader.tensor_data(name).unwrap()))
        .collect();
    for (name, value) in reader.scalars() {
        out.insert(name.clone(), format!("scalar {value:?}").into_bytes());
    }
    out
}

/// What differs between two states, for a failure message.
pub fn differences(a: &StageState, b: &StageState) -> Vec<String> {
    let mut out = Vec::new();
    if a.step != b.step {
        out.push(format!("step {} vs {}", a.step, b.step));
    }
    for ((name, x), (_, y)) in a.weights.iter().zip(&b.weights) {
        if x != y {
            out.push(format!("weights {name}"));
        }
    }
    for (name, x) in &a.optimizer {
        if b.optimizer.get(name) != Some(x) {
            out.push(format!("optimizer {name}"));
        }
    }
    out
}
