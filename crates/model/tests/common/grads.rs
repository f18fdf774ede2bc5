//! What the two backward-parity tests share: the gradient tolerances, the batch input and the
//! per-parameter gradient check. Included by path from `parity_grads_*.rs` only (the other test
//! binaries do not use it).

use std::collections::BTreeMap;

use burn::prelude::*;
use cfi2p_model::StateDict;
use cfi2p_model::coarse::CoarseInput;

use super::common;

/// Losses: a sum over ~10⁵ f32 terms (README §9 measures 1.1e−7 between thread counts).
pub const LOSS_REL_TOL: f32 = 1e-5;
/// Gradients, relative to each tensor's largest |entry| (issue acceptance).
pub const GRAD_REL_TOL: f32 = 1e-3;
/// Gradients that are sums over whole images or point clouds through a train-mode BatchNorm
/// backward (the first image conv and BN, the fused 128-channel convs of the fine stage): the
/// fixture's own 1- vs 2-thread spread reaches 5e-3 of their max there (README §9: first BN
/// 5.1e-3, img_fuse 2.1e-3, node_fuse 6.2e-4), so they get README's 2e-2 (ours on the first
/// BN weight: 9.9e-3 with the host batch norm's f64 sums, 7.2e-3 with Burn's). The point head's
/// first shortcut conv (a sum over 2 × 40960 points, measured 1.1e-3 here) is the same kind of
/// reduction; README never measured the fine gradients in float64.
pub const GRAD_REL_TOL_LOOSE: f32 = 2e-2;
/// Linear-attention weights of the fine stage: sums over 2 × 5120 pixel tokens; the fixture's
/// thread spread is 3.7e-4 (README §9) and ours varies from run to run up to 8.6e-4 (flex's
/// threaded reductions do not fix their summation order), so 3e-3 keeps the check stable.
pub const GRAD_REL_TOL_LA: f32 = 3e-3;

pub fn loose(key: &str) -> bool {
    key.contains("residual_learning.0.conv_layers.0.weight")
        || key.contains("residual_learning.0.conv_layers.1.weight")
        || key.contains("img_fuse_convs.0.conv_layers.0.weight")
        || key.contains("node_fuse_convs.0.net.0.weight")
        || key.contains("point_fuse_convs.0.shortcut.0.weight")
}

pub fn batch_input(fx: &StateDict, device: &Device) -> CoarseInput {
    CoarseInput {
        img: fx.int::<4>("batch/img_u8", device).unwrap().float().div_scalar(255.0),
        pc: fx.float::<3>("batch/pc", device).unwrap(),
        node: fx.float::<3>("batch/node", device).unwrap(),
        pt2node: fx.int::<2>("batch/pt2node", device).unwrap(),
    }
}

pub fn check_grads(
    fx: &StateDict,
    prefix: &str,
    strip: &str,
    grads: &BTreeMap<String, TensorData>,
    device: &Device,
) {
    let keys: Vec<String> = fx.keys().filter(|k| k.starts_with(prefix)).map(String::from).collect();
    assert!(!keys.is_empty(), "no gradients under {prefix}");
    let mut failures = Vec::new();
    for key in keys {
        let param = key
            .strip_prefix(prefix)
            .unwrap()
            .strip_prefix(strip)
            .unwrap_or_else(|| panic!("{key}"));
        let ours = grads.get(param).unwrap_or_else(|| panic!("no gradient for {param}"));
        let theirs = fx.data(&key).unwrap();
        let n = theirs.shape().iter().product::<usize>();
        assert_eq!(ours.shape().iter().product::<usize>(), n, "{param}: gradient size");
        let flat = |d: TensorData| {
            Tensor::<1>::from_data(
                TensorData::new(d.convert::<f32>().try_to_vec::<f32>().unwrap(), [n]),
                device,
            )
        };
        let tol = if loose(param) {
            GRAD_REL_TOL_LOOSE
        } else if param.contains("_LA.") {
            GRAD_REL_TOL_LA
        } else {
            GRAD_REL_TOL
        };
        let d = common::diff(flat(ours.clone()), flat(theirs));
        eprintln!(
            "grad {param}: max abs {:.3e}, max rel {:.3e} (ref max {:.3e}, tol {tol:e})",
            d.max_abs,
            d.rel(),
            d.ref_max
        );
        if d.rel() > tol {
            failures.push(format!("{param}: rel {:.3e} > {tol:e}", d.rel()));
        }
    }
    assert!(failures.is_empty(), "gradients out of tolerance: {failures:#?}");
}

pub fn grad_keys(fx: &StateDict, prefix: &str, strip: &str) -> Vec<String> {
    fx.keys()
        .filter_map(|k| {
            k.strip_prefix(prefix).and_then(|k| k.strip_prefix(strip)).map(String::from)
        })
        .collect()
}
