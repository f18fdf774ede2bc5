//! Training checkpoints that survive a kill at any instant.
//!
//! A stage folder holds complete checkpoint folders `ckpt-<step>/` (`model.bpk` +
//! `config.json` from the model crate, `optim.bpk`, `state.json`) and two pointer files,
//! `last.json` and `best.json`, naming one of them. A save writes a new folder under a
//! temporary name, flushes it, renames it into place, then replaces the pointer by writing
//! `*.json.tmp` and renaming it over (an atomic replace on POSIX file systems); folders no
//! pointer names are removed last. So whenever the process dies, each pointer names a
//! complete folder: the previous one or the new one.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::config::Config;
use burn::prelude::*;
use cfi2p_model::checkpoint::{CONFIG_FILE, WEIGHTS_FILE, load_checkpoint, save_checkpoint};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// The optimizer state inside a checkpoint folder.
pub const OPTIM_FILE: &str = "optim.bpk";
/// The loop state inside a checkpoint folder.
pub const STATE_FILE: &str = "state.json";
/// The pointer to the most recent checkpoint of a stage.
pub const LAST: &str = "last.json";
/// The pointer to the checkpoint with the lowest validation loss.
pub const BEST: &str = "best.json";

/// Where the loop stood when a checkpoint was written. Every random draw of training is a
/// function of `seed` and the step (dropout and sampling seeds per step, sample draws per epoch
/// and index, the epoch order per epoch), so this is the whole RNG state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopState {
    /// `coarse` or `fine`.
    pub stage: String,
    /// Optimizer steps taken.
    pub step: usize,
    /// The epoch the next step belongs to.
    pub epoch: usize,
    /// Batches of that epoch already used.
    pub batch_in_epoch: usize,
    /// The base seed of every draw.
    pub seed: u64,
    /// Lowest validation loss so far and its step.
    pub best_val: Option<(usize, f32)>,
    /// Validation loss at this step, when one ran.
    pub val_loss: Option<f32>,
    /// Training wall time of the run so far, seconds (steps, validations, evaluations and
    /// checkpoints; the fine stage continues the coarse stage's count).
    #[serde(default)]
    pub elapsed_s: f64,
    /// Non-finite steps skipped since the last finite one.
    #[serde(default)]
    pub nonfinite_in_a_row: usize,
}

/// A pointer file's content.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pointer {
    /// The checkpoint folder's name inside the stage folder.
    pub dir: String,
    /// Its step.
    pub step: usize,
    /// Its validation loss, if any.
    pub val_loss: Option<f32>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::io(path, e)
}

fn sync_file(path: &Path) -> Result<()> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// Writes `bytes` to `path` atomically (temporary file, flush, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path
        .with_extension(format!("{}.tmp", path.extension().and_then(|e| e.to_str()).unwrap_or("")));
    {
        let mut f = fs::File::create(&tmp).map_err(io(&tmp))?;
        f.write_all(bytes).map_err(io(&tmp))?;
        f.sync_all().map_err(io(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io(path))?;
    if let Some(dir) = path.parent() {
        // make the rename itself durable; some file systems refuse to sync a folder
        let _ = fs::File::open(dir).and_then(|d| d.sync_all());
    }
    Ok(())
}

/// Saves a checkpoint of `model` (+ optimizer, + loop state) into `stage_dir` and points
/// `pointers` (any of [`LAST`], [`BEST`]) at it.
pub fn save<M: Module, C: Config>(
    stage_dir: &Path,
    model: &M,
    config: &C,
    optim: &burn::optim::ModuleOptimizer,
    state: &LoopState,
    pointers: &[&str],
) -> Result<PathBuf> {
    fs::create_dir_all(stage_dir).map_err(io(stage_dir))?;
    let name = format!("ckpt-{:08}", state.step);
    let dest = stage_dir.join(&name);
    if !dest.join(STATE_FILE).is_file() {
        let tmp = stage_dir.join(format!(".tmp-{name}-{}", std::process::id()));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        let written = write_folder(&tmp, model, config, optim, state);
        if written.is_err() {
            // a full disk: free what the partial folder holds; the pointers still name the
            // previous checkpoint
            let _ = fs::remove_dir_all(&tmp);
        }
        written?;
        if dest.exists() {
            // an incomplete folder of the same step (no state file): replace it
            fs::remove_dir_all(&dest).map_err(io(&dest))?;
        }
        fs::rename(&tmp, &dest).map_err(io(&dest))?;
    }
    let pointer = Pointer { dir: name, step: state.step, val_loss: state.val_loss };
    let bytes = serde_json::to_vec_pretty(&pointer).expect("pointer serialises");
    for p in pointers {
        write_atomic(&stage_dir.join(p), &bytes)?;
    }
    collect_garbage(stage_dir)?;
    Ok(dest)
}

/// Writes and syncs the four files of a checkpoint into `tmp`.
fn write_folder<M: Module, C: Config>(
    tmp: &Path,
    model: &M,
    config: &C,
    optim: &burn::optim::ModuleOptimizer,
    state: &LoopState,
) -> Result<()> {
    save_checkpoint(model, config, tmp).map_err(|e| TrainError::checkpoint(tmp, e.to_string()))?;
    let optim_path = tmp.join(OPTIM_FILE);
    optim.save(&optim_path).map_err(|e| TrainError::checkpoint(&optim_path, e.to_string()))?;
    let state_json = serde_json::to_vec_pretty(state).expect("state serialises");
    let state_path = tmp.join(STATE_FILE);
    fs::write(&state_path, state_json).map_err(io(&state_path))?;
    for file in [CONFIG_FILE, WEIGHTS_FILE, OPTIM_FILE, STATE_FILE] {
        sync_file(&tmp.join(file))?;
    }
    Ok(())
}

/// Removes checkpoint folders no pointer names, and stale temporary folders.
fn collect_garbage(stage_dir: &Path) -> Result<()> {
    let keep: Vec<String> = [LAST, BEST]
        .iter()
        .filter_map(|p| read_pointer(&stage_dir.join(p)).ok())
        .map(|p| p.dir)
        .collect();
    for entry in fs::read_dir(stage_dir).map_err(io(stage_dir))?.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        let stale = name.starts_with("ckpt-") && !keep.contains(&name)
            || name.starts_with(".tmp-") && !name.ends_with(&format!("-{}", std::process::id()));
        if stale && entry.path().is_dir() {
            fs::remove_dir_all(entry.path()).map_err(io(&entry.path()))?;
        }
    }
    Ok(())
}

/// Reads a pointer file.
pub fn read_pointer(path: &Path) -> Result<Pointer> {
    let text = fs::read_to_string(path).map_err(io(path))?;
    serde_json::from_str(&text)
        .map_err(|e| TrainError::checkpoint(path, format!("bad pointer: {e}")))
}

/// Resolves what a user names as a checkpoint: a checkpoint folder, a stage folder (its
/// `best.json`, else `last.json`), or a run folder (`fine/`, else `coarse/`).
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if !path.is_dir() {
        let what = if path.exists() { "not a folder" } else { "no such folder" };
        return Err(TrainError::checkpoint(path, what));
    }
    if path.join(WEIGHTS_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    for pointer in [BEST, LAST] {
        let p = path.join(pointer);
        if p.is_file() {
            return Ok(path.join(read_pointer(&p)?.dir));
        }
    }
    for stage in ["fine", "coarse"] {
        if path.join(stage).is_dir()
            && let Ok(found) = resolve(&path.join(stage))
        {
            return Ok(found);
        }
    }
    Err(TrainError::checkpoint(
        path,
        format!("no checkpoint here (expected {WEIGHTS_FILE}, {BEST}/{LAST}, or a run folder)"),
    ))
}

/// Loads the model of a checkpoint folder, checking that its architecture is `expected`
/// (the sizes in its `config.json`); `init` builds the module from the file's config.
pub fn load_model<M: Module, C: Config + PartialEqJson>(
    dir: &Path,
    expected: Option<&C>,
    init: impl FnOnce(&C) -> M,
) -> Result<(M, C)> {
    let cfg_path = dir.join(CONFIG_FILE);
    if !cfg_path.is_file() {
        return Err(TrainError::checkpoint(dir, format!("{CONFIG_FILE} is missing")));
    }
    let file_cfg = C::load(&cfg_path).map_err(|e| {
        let kind = std::any::type_name::<C>().rsplit("::").next().unwrap_or("model");
        TrainError::checkpoint(
            &cfg_path,
            format!("not a {kind} (a checkpoint of another stage or model?): {e}"),
        )
    })?;
    if let Some(expected) = expected
        && let Some(diff) = file_cfg.json_difference(expected)
    {
        return Err(TrainError::checkpoint(
            dir,
            format!("architecture differs from the config: {diff}"),
        ));
    }
    load_checkpoint(dir, init)
        .map_err(|e| TrainError::checkpoint(dir, abbreviate_lists(&e.to_string(), 3)))
}

/// `message` with every `[a, b, …]` list of more than `keep + 1` items cut to its first `keep`
/// and a count: Burn lists every missing tensor of a foreign weights file, hundreds of names.
fn abbreviate_lists(message: &str, keep: usize) -> String {
    let mut out = String::new();
    let mut rest = message;
    while let Some(open) = rest.find('[') {
        let Some(len) = rest[open..].find(']') else { break };
        let items: Vec<&str> = rest[open + 1..open + len].split(", ").collect();
        out.push_str(&rest[..=open]);
        if items.len() > keep + 1 {
            out.push_str(&items[..keep].join(", "));
            out.push_str(&format!(", … {} more", items.len() - keep));
        } else {
            out.push_str(&items.join(", "));
        }
        out.push(']');
        rest = &rest[open + len + 1..];
    }
    out.push_str(rest);
    out
}

/// Loads the optimizer state and loop state of a checkpoint folder.
pub fn load_training_state(
    dir: &Path,
    optim: burn::optim::ModuleOptimizer,
) -> Result<(burn::optim::ModuleOptimizer, LoopState)> {
    let optim_path = dir.join(OPTIM_FILE);
    let optim =
        optim.load(&optim_path).map_err(|e| TrainError::checkpoint(&optim_path, e.to_string()))?;
    Ok((optim, load_state(dir)?))
}

/// Loads the loop state of a checkpoint folder.
pub fn load_state(dir: &Path) -> Result<LoopState> {
    let state_path = dir.join(STATE_FILE);
    let text = fs::read_to_string(&state_path).map_err(io(&state_path))?;
    serde_json::from_str(&text)
        .map_err(|e| TrainError::checkpoint(&state_path, format!("bad loop state: {e}")))
}

/// Compares two configs through their JSON form (Burn configs have no `PartialEq`).
pub trait PartialEqJson: Serialize {
    /// The first differing key path, or `None` when equal.
    fn json_difference(&self, other: &Self) -> Option<String> {
        let a = serde_json::to_value(self).ok()?;
        let b = serde_json::to_value(other).ok()?;
        first_difference(&a, &b, String::new())
    }
}

impl<T: Serialize> PartialEqJson for T {}

fn first_difference(a: &serde_json::Value, b: &serde_json::Value, at: String) -> Option<String> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, va) in x {
                let path = if at.is_empty() { k.clone() } else { format!("{at}.{k}") };
                match y.get(k) {
                    Some(vb) => {
                        if let Some(d) = first_difference(va, vb, path) {
                            return Some(d);
                        }
                    }
                    None => return Some(format!("`{path}` only in the checkpoint")),
                }
            }
            y.keys().find(|k| !x.contains_key(*k)).map(|k| format!("`{at}.{k}` only in the config"))
        }
        _ if a == b => None,
        _ => Some(format!("`{at}`: checkpoint {a}, config {b}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::optim::AdamConfig;
    use cfi2p_model::CoarseI2PConfig;

    fn state(step: usize) -> LoopState {
        LoopState {
            stage: "coarse".into(),
            step,
            epoch: 0,
            batch_in_epoch: step,
            seed: 1,
            best_val: None,
            val_loss: None,
            elapsed_s: 1.5,
            nonfinite_in_a_row: 0,
        }
    }

    #[test]
    fn long_lists_in_messages_are_cut() {
        let message = "Missing tensors: [\"a\", \"b\", \"c\", \"d\", \"e\"] in [x, y]";
        assert_eq!(
            abbreviate_lists(message, 3),
            "Missing tensors: [\"a\", \"b\", \"c\", … 2 more] in [x, y]"
        );
        assert_eq!(abbreviate_lists("[a, b, c, d] [", 3), "[a, b, c, d] [");
    }

    #[test]
    fn a_missing_checkpoint_folder_is_named_as_such() {
        let path = Path::new("/nonexistent/cfi2p-run");
        let err = resolve(path).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/cfi2p-run: no such folder"), "{err}");
    }

    #[test]
    fn interrupted_saves_leave_the_previous_checkpoint() {
        let device = cfi2p_model::Backend::Flex.device().unwrap();
        let dir = std::env::temp_dir().join(format!("cfi2p-ckpt-atomic-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let cfg = CoarseI2PConfig::tiny();
        let model = cfg.init(&device);
        let optim = AdamConfig::new().init();
        save(&dir, &model, &cfg, &optim, &state(3), &[LAST, BEST]).unwrap();
        // a later save killed mid-way: its temporary folder holds a truncated weights file,
        // and the pointer's temporary file is half written
        let tmp = dir.join(".tmp-ckpt-00000004-999999");
        fs::create_dir_all(&tmp).unwrap();
        fs::write(tmp.join(WEIGHTS_FILE), b"BURNPACK-trunc").unwrap();
        fs::write(dir.join("last.json.tmp"), b"{\"dir\": \"ckpt-000").unwrap();
        let found = resolve(&dir).unwrap();
        assert!(found.ends_with("ckpt-00000003"), "{found:?}");
        let (loaded, _) =
            load_model(&found, Some(&cfg), |c: &CoarseI2PConfig| c.init(&device)).unwrap();
        let (_, st) = load_training_state(&found, AdamConfig::new().init()).unwrap();
        assert_eq!(st, state(3));
        assert_eq!(
            cfi2p_model::weights::num_parameters(&loaded),
            cfi2p_model::weights::num_parameters(&model)
        );
        // the next complete save moves `last`, keeps `best`, and cleans the stale folder
        save(&dir, &model, &cfg, &optim, &state(5), &[LAST]).unwrap();
        assert_eq!(read_pointer(&dir.join(LAST)).unwrap().step, 5);
        assert_eq!(read_pointer(&dir.join(BEST)).unwrap().step, 3);
        assert!(!tmp.exists());
        // a truncated weights file is an error naming it
        fs::write(dir.join("ckpt-00000005").join(WEIGHTS_FILE), b"BURN").unwrap();
        let err = load_model(&dir.join("ckpt-00000005"), Some(&cfg), |c: &CoarseI2PConfig| {
            c.init(&device)
        })
        .unwrap_err();
        assert!(err.to_string().contains(WEIGHTS_FILE), "{err}");
        // another architecture is refused with the differing key
        let other = cfg.clone().with_num_ca_layer_coarse(2);
        let err = load_model(&dir.join("ckpt-00000003"), Some(&other), |c: &CoarseI2PConfig| {
            c.init(&device)
        })
        .unwrap_err();
        assert!(err.to_string().contains("num_ca_layer_coarse"), "{err}");
        fs::remove_dir_all(&dir).ok();
    }
}
