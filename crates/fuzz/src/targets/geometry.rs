//! Targets of the geometry crate: the PnP problem set (`problems.json` + `problems.bin`) and
//! its result files.

use std::path::Path;

use cfi2p_geometry::pnp::problems::{load_problem_set, load_results};
use serde_json::json;

use super::{RECORDS, Seed, SeedFile, TEXT, Target, rejected};
use crate::mutate::Format;
use crate::seeds::{reduce_pnp, reduce_results};

/// Problems a seed keeps (n = 300 each: 6.3 KB of point data).
const PNP_SEED_PROBLEMS: usize = 3;
/// Records a results seed keeps.
const RESULT_SEED_RECORDS: usize = 8;

pub(super) fn targets(shared: Option<&Path>) -> Vec<Target> {
    let pnp = shared.map(|s| s.join("fixtures/pnp"));
    vec![problems(pnp.as_deref()), results(pnp.as_deref())]
}

fn problem_seed(origin: String, manifest: Vec<u8>, bin: Vec<u8>) -> Seed {
    Seed {
        origin,
        files: vec![
            SeedFile {
                name: "problems.json".into(),
                format: Format::Json,
                mutable: true,
                bytes: manifest,
            },
            SeedFile {
                name: "problems.bin".into(),
                format: Format::Binary,
                mutable: true,
                bytes: bin,
            },
        ],
        expect_ok: true,
    }
}

/// One problem of four correspondences, three true.
fn builtin_problem() -> (Vec<u8>, Vec<u8>) {
    let manifest = json!({
        "cameras": {"cam": {"K": [[90.0, 0.0, 64.0], [0.0, 90.0, 20.0], [0.0, 0.0, 1.0]], "width": 128, "height": 40}},
        "problems": [{"id": 7, "camera": "cam", "n": 4, "n_outliers": 1, "outlier_ratio": 0.25,
                      "R_gt": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "t_gt": [0.0, 0.0, 0.0],
                      "byte_offset": 0}]
    });
    let mut bin = Vec::new();
    for v in [0.0f32, 0.0, 10.0, 1.0, 0.0, 10.0, 0.0, 1.0, 12.0, 1.0, 1.0, 20.0] {
        bin.extend_from_slice(&v.to_le_bytes());
    }
    for v in [64.0f32, 20.0, 73.0, 20.0, 64.0, 27.5, 0.0, 0.0] {
        bin.extend_from_slice(&v.to_le_bytes());
    }
    bin.extend_from_slice(&[1, 1, 1, 0]);
    (serde_json::to_vec_pretty(&manifest).expect("serialises"), bin)
}

fn problems(pnp: Option<&Path>) -> Target {
    let mut seeds = Vec::new();
    if let Some(dir) = pnp
        && let Some((manifest, bin)) = reduce_pnp(dir, PNP_SEED_PROBLEMS)
    {
        seeds.push(problem_seed(format!("{} (first problems)", dir.display()), manifest, bin));
    }
    let (manifest, bin) = builtin_problem();
    seeds.push(problem_seed("built-in PnP problem".into(), manifest, bin));
    Target {
        name: "pnp-problems",
        feeds: "pnp::problems::load_problem_set (problems.json + problems.bin)",
        seeds,
        // the manifest is text, the point data records: the text bound covers both
        alloc: super::AllocBound {
            per_input_byte: TEXT.per_input_byte.max(RECORDS.per_input_byte),
            base: TEXT.base,
        },
        run: |dir| load_problem_set(dir).map(drop).map_err(rejected),
    }
}

fn results(pnp: Option<&Path>) -> Target {
    let mut seeds = Vec::new();
    if let Some(path) = pnp.map(|d| d.join("results_opencv-4.12.0.json"))
        && let Some(bytes) = reduce_results(&path, RESULT_SEED_RECORDS)
    {
        seeds.push(Seed::one(
            format!("{} (first records)", path.display()),
            "results.json",
            Format::Json,
            bytes,
        ));
    }
    let builtin = json!({"records": [
        {"id": 0, "method": "m", "ok": true, "time_ms": 2.0, "rre_deg": 0.1, "rte_m": 0.05, "n_inliers": 3},
        {"id": 1, "method": "m", "ok": false, "time_ms": 1.0}]});
    seeds.push(Seed::one(
        "built-in results",
        "results.json",
        Format::Json,
        serde_json::to_vec(&builtin).expect("serialises"),
    ));
    Target {
        name: "pnp-results",
        feeds: "pnp::problems::load_results",
        seeds,
        alloc: TEXT,
        run: |dir| load_results(&dir.join("results.json")).map(drop).map_err(rejected),
    }
}
