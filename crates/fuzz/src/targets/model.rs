//! Targets of the model crate: safetensors and `.pth` state dicts (every tensor read out and
//! converted as the weight import does), and native checkpoints (`config.json` + `model.bpk`).

use std::path::Path;

use cfi2p_model::checkpoint::{CONFIG_FILE, WEIGHTS_FILE, load_checkpoint, save_checkpoint};
use cfi2p_model::{Backend, CoarseI2PConfig, StateDict};

use super::{AllocBound, CONTAINER, Seed, SeedFile, Target, Verdict, rejected};
use crate::mutate::Format;
use crate::seeds::{files_with, read, reduce_safetensors, workspace_root};

/// The initialisation seed of the tiny checkpoint seed.
const CHECKPOINT_SEED_INIT: u64 = 13;
/// Tensors a safetensors seed keeps.
const SAFETENSORS_SEED_TENSORS: usize = 8;

/// A checkpoint builds the tiny coarse model besides reading the weights: the module tree with
/// its lazily initialised parameters and the record peak at ~4 MiB in the campaign (for 325 KiB
/// of files), so the base is a few times that on top of the container bound of the files.
const CHECKPOINT: AllocBound =
    AllocBound { per_input_byte: CONTAINER.per_input_byte, base: 16 << 20 };

pub(super) fn targets(shared: Option<&Path>) -> Vec<Target> {
    vec![safetensors(shared), pth(), checkpoint()]
}

fn pth_fixtures() -> std::path::PathBuf {
    workspace_root().join("crates/model/tests/fixtures/pth")
}

/// Reads every tensor of `dict` out and converts it as the import does (panics only matter:
/// a tensor of another dtype or rank is an ordinary error).
fn exercise(dict: &StateDict) -> Result<(), Verdict> {
    let device = Backend::Flex.device().map_err(rejected)?;
    let keys: Vec<String> = dict.keys().map(str::to_string).collect();
    for key in &keys {
        let Ok(shape) = dict.shape(key) else { continue };
        if dict.data(key).is_err() {
            continue;
        }
        let _ = dict.scalar(key);
        match shape.len() {
            0 | 1 => {
                let _ = dict.float::<1>(key, &device);
                let _ = dict.int::<1>(key, &device);
            }
            2 => {
                let _ = dict.float::<2>(key, &device);
                let _ = dict.bool::<2>(key, &device);
            }
            3 => drop(dict.float::<3>(key, &device)),
            4 => drop(dict.float::<4>(key, &device)),
            _ => {}
        }
    }
    Ok(())
}

fn safetensors(shared: Option<&Path>) -> Target {
    let mut paths = Vec::new();
    if let Some(shared) = shared {
        paths.extend(files_with(&shared.join("fixtures/parity"), ".safetensors", 8));
    }
    paths.push(pth_fixtures().join("tiny_reference.safetensors"));
    let mut seeds: Vec<Seed> = paths
        .iter()
        .filter_map(|p| {
            let bytes = reduce_safetensors(p, SAFETENSORS_SEED_TENSORS)?;
            Some(Seed::one(
                format!("{} (smallest tensors)", p.display()),
                "weights.safetensors",
                Format::Safetensors,
                bytes,
            ))
        })
        .collect();
    let f32s: Vec<u8> = (0..6).flat_map(|v| (v as f32).to_le_bytes()).collect();
    let i64s: Vec<u8> = (0..4).flat_map(|v| (v as i64).to_le_bytes()).collect();
    let scalar = 0.5f32.to_le_bytes();
    let views = [
        ("a.weight", safetensors::Dtype::F32, vec![2, 3], &f32s[..]),
        ("b.idx", safetensors::Dtype::I64, vec![4], &i64s[..]),
        ("bin_score", safetensors::Dtype::F32, vec![], &scalar[..]),
        ("mask", safetensors::Dtype::U8, vec![3], &[1u8, 0, 1][..]),
    ];
    let tensors: Vec<(&str, safetensors::tensor::TensorView<'_>)> = views
        .iter()
        .map(|(name, dtype, shape, data)| {
            (
                *name,
                safetensors::tensor::TensorView::new(*dtype, shape.clone(), data)
                    .expect("consistent"),
            )
        })
        .collect();
    let built = safetensors::serialize(tensors, None).expect("serialises");
    seeds.push(Seed::one(
        "built-in safetensors",
        "weights.safetensors",
        Format::Safetensors,
        built,
    ));
    Target {
        name: "safetensors",
        feeds: "StateDict::from_safetensors, then data / scalar / float / int / bool of every tensor",
        seeds,
        alloc: CONTAINER,
        run: |dir| {
            let dict =
                StateDict::from_safetensors(dir.join("weights.safetensors")).map_err(rejected)?;
            exercise(&dict)
        },
    }
}

fn pth() -> Target {
    let seeds = files_with(&pth_fixtures(), ".pth", 4)
        .into_iter()
        .filter_map(|p| {
            Some(Seed::one(p.display().to_string(), "weights.pth", Format::Pth, read(&p)?))
        })
        .collect();
    Target {
        name: "pth",
        feeds: "StateDict::from_pytorch (bare and under `model`), then every tensor as for safetensors",
        seeds,
        alloc: CONTAINER,
        run: |dir| {
            let path = dir.join("weights.pth");
            let bare = StateDict::from_pytorch(&path, None);
            let nested = StateDict::from_pytorch(&path, Some("model"));
            match (bare, nested) {
                (Ok(dict), _) | (_, Ok(dict)) => exercise(&dict),
                (Err(e), Err(f)) => Err(Verdict::Rejected(format!("{e}; {f}"))),
            }
        },
    }
}

/// A checkpoint of the tiny coarse model, written by the project's own writer.
fn tiny_checkpoint() -> Option<Seed> {
    let device = Backend::Flex.device().ok()?;
    // seeded, so that the seed files (and every case seed's input) are the same in each run
    device.seed(CHECKPOINT_SEED_INIT);
    let config = CoarseI2PConfig::tiny();
    let model = config.init(&device);
    let dir =
        std::env::temp_dir().join(format!("cfi2p-fuzz-checkpoint-seed-{}", std::process::id()));
    save_checkpoint(&model, &config, &dir).ok()?;
    let files = vec![
        SeedFile {
            name: CONFIG_FILE.into(),
            format: Format::Json,
            mutable: true,
            bytes: read(&dir.join(CONFIG_FILE))?,
        },
        SeedFile {
            name: WEIGHTS_FILE.into(),
            format: Format::Binary,
            mutable: true,
            bytes: read(&dir.join(WEIGHTS_FILE))?,
        },
    ];
    std::fs::remove_dir_all(&dir).ok();
    Some(Seed {
        origin: "built-in: save_checkpoint(CoarseI2PConfig::tiny())".into(),
        files,
        expect_ok: true,
    })
}

fn checkpoint() -> Target {
    Target {
        name: "checkpoint",
        feeds: "checkpoint::load_checkpoint::<CoarseI2P, CoarseI2PConfig> (config.json + model.bpk)",
        seeds: tiny_checkpoint().into_iter().collect(),
        alloc: CHECKPOINT,
        run: |dir| {
            let device = Backend::Flex.device().map_err(rejected)?;
            load_checkpoint(dir, |c: &CoarseI2PConfig| c.init(&device)).map(drop).map_err(rejected)
        },
    }
}
