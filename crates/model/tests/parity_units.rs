//! Unit parity: every module of `units.safetensors` (fixture README §7) with its own weights,
//! loaded through the documented key map, against the official PyTorch outputs.
//!
//! Skips (one line) when the shared fixtures are absent; `CFI2P_PARITY_DIR` overrides the folder.

use cfi2p_testkit::model::{assert_close, diff, parity_file, sorted_rows};

use burn::module::Module;
use burn::prelude::*;
use cfi2p_kernels::log_optimal_transport;
use cfi2p_model::StateDict;
use cfi2p_model::image::{ResidualBlock2d, ResidualBlock2dConfig};
use cfi2p_model::point::{
    ConvBnReluRes1dConfig, GroupPointTransformerConfig, KnnPointTransformerConfig,
    MiniPointNetConfig,
};
use cfi2p_model::transformer::{
    BlockConfig, LinearAttentionConfig, sinusoid_encoding_2d, sinusoid_table_1d,
};
use cfi2p_model::weights::load_state_dict;

/// Float32 forward of one module against float32 PyTorch: a few ulps of accumulated rounding
/// (the fixture README §9 measures ≤ 3e-6 × max between torch thread counts).
const ABS_TOL: f32 = 1e-5;
/// The same, relative to the reference tensor's largest |value| (issue acceptance bound).
const REL_TOL: f32 = 1e-4;
/// Entries at −1e6 (masked fine rows/columns) carry an f32 ulp of 0.0625; they must stay
/// within one ulp-scale of −1e6, checked separately from the finite part.
const MASKED_ENTRY: f32 = -1e5;

fn units() -> Option<StateDict> {
    parity_file("units.safetensors")
}

fn load<M: burn::store::ModuleSnapshot>(module: &mut M, units: &StateDict, unit: &str) {
    let report = load_state_dict(module, &units.with_prefix(unit), true)
        .unwrap_or_else(|e| panic!("{unit}: {e}"));
    assert!(!report.applied.is_empty(), "{unit}: nothing applied");
}

#[test]
fn parity_sinkhorn_coarse() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let scores = u.float::<3>("sinkhorn_coarse/scores", &device).unwrap();
    let alpha = u.float::<1>("sinkhorn_coarse.bin_score", &device).unwrap();
    let iters = u.scalar("sinkhorn_coarse/iters").unwrap() as usize;
    for (key, it) in [("out", iters), ("out_iters1", 1), ("out_iters3", 3)] {
        let out = log_optimal_transport(scores.clone(), alpha.clone(), it);
        let expected = u.float::<3>(&format!("sinkhorn_coarse/{key}"), &device).unwrap();
        assert_close(
            &format!("sinkhorn_coarse/{key}"),
            out.clone(),
            expected.clone(),
            ABS_TOL,
            REL_TOL,
        );
        assert_close(
            &format!("sinkhorn_coarse/exp({key})"),
            out.exp(),
            expected.exp(),
            ABS_TOL,
            REL_TOL,
        );
    }
}

#[test]
fn parity_sinkhorn_fine() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let scores = u.float::<3>("sinkhorn_fine/scores", &device).unwrap();
    let alpha = u.float::<1>("sinkhorn_fine.bin_score", &device).unwrap();
    let iters = u.scalar("sinkhorn_fine/iters").unwrap() as usize;
    let out = log_optimal_transport(scores, alpha, iters);
    let expected = u.float::<3>("sinkhorn_fine/out", &device).unwrap();
    // the finite part (entries not driven by the −1e6 masks) at the usual tolerance
    let finite = expected.clone().greater_elem(MASKED_ENTRY);
    let zero = expected.zeros_like();
    let out_f = out.clone().mask_where(finite.clone().bool_not(), zero.clone());
    let exp_f = expected.clone().mask_where(finite.clone().bool_not(), zero.clone());
    assert_close("sinkhorn_fine/out (finite entries)", out_f, exp_f, ABS_TOL, REL_TOL);
    // the masked part stays at −1e6 up to its f32 resolution
    let out_m = out.clone().mask_where(finite.clone(), zero.clone());
    let exp_m = expected.clone().mask_where(finite, zero);
    let d = diff(out_m, exp_m);
    assert!(d.max_abs <= 1.0, "sinkhorn_fine masked entries moved by {}", d.max_abs);
    assert_close("sinkhorn_fine/exp(out)", out.exp(), expected.exp(), ABS_TOL, REL_TOL);
}

#[test]
fn parity_pe1d_pe2d() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let table = u.float::<2>("pe1d/table", &device).unwrap();
    let [n, d] = table.dims();
    let ours = sinusoid_table_1d(n, d, &device).reshape([n, d]);
    assert_close("pe1d/table", ours, table, ABS_TOL, REL_TOL);
    let pe = u.float::<3>("pe2d/pe", &device).unwrap();
    let [c, h, w] = pe.dims();
    let ours = sinusoid_encoding_2d(c, h, w, &device).reshape([c, h, w]);
    assert_close("pe2d/pe", ours, pe, ABS_TOL, REL_TOL);
}

#[test]
fn parity_blocks() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let f = |k: &str| u.float::<3>(k, &device).unwrap();

    let mut block = BlockConfig::new().init(&device);
    load(&mut block, &u, "block_cross");
    let out = block.forward_with_branch(f("block_cross/x"), f("block_cross/y"));
    assert_close("block_cross/out", out.out, f("block_cross/out"), ABS_TOL, REL_TOL);
    assert_close("block_cross/attn_out", out.attn_out, f("block_cross/attn_out"), ABS_TOL, REL_TOL);

    let mut block = BlockConfig::new().init(&device);
    load(&mut block, &u, "block_self");
    let x = f("block_self/x");
    assert_close(
        "block_self/out",
        block.forward(x.clone(), x),
        f("block_self/out"),
        ABS_TOL,
        REL_TOL,
    );

    let mut block = BlockConfig::new().init(&device);
    load(&mut block, &u, "masked_block");
    let (x, y) = (f("masked_block/x"), f("masked_block/y"));
    let mx = u.bool::<2>("masked_block/mask_x", &device).unwrap();
    let my = u.bool::<2>("masked_block/mask_y", &device).unwrap();
    let out = block.forward_masked(x.clone(), y.clone(), mx.clone(), my);
    assert_close("masked_block/out", out, f("masked_block/out"), ABS_TOL, REL_TOL);
    let out = block.forward_masked(x.clone(), x.clone(), mx.clone(), mx);
    assert_close("masked_block/out_self", out, f("masked_block/out_self"), ABS_TOL, REL_TOL);
    assert_close(
        "masked_block/out_nomask",
        block.forward(x, y),
        f("masked_block/out_nomask"),
        ABS_TOL,
        REL_TOL,
    );
}

#[test]
fn parity_linear_attention() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let f = |k: &str| u.float::<3>(k, &device).unwrap();
    let mut la = LinearAttentionConfig::new().init(&device);
    load(&mut la, &u, "linear_attention");
    let (x, y) = (f("linear_attention/x"), f("linear_attention/y"));
    assert_close(
        "linear_attention/out",
        la.forward(x.clone(), y),
        f("linear_attention/out"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "linear_attention/out_self",
        la.forward(x.clone(), x),
        f("linear_attention/out_self"),
        ABS_TOL,
        REL_TOL,
    );
}

fn resblock(
    u: &StateDict,
    unit: &str,
    cin: usize,
    cout: usize,
    stride: usize,
    device: &Device,
) -> ResidualBlock2d {
    let mut block = ResidualBlock2dConfig::new(cin, cout).with_stride(stride).init(device);
    load(&mut block, u, unit);
    block
}

#[test]
fn parity_residual_blocks() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let f = |k: &str| u.float::<4>(k, &device).unwrap();
    for (unit, cin, cout, stride) in [
        ("resblock2d_s2", 64, 64, 2),
        ("resblock2d_proj", 128, 64, 1),
        ("resblock2d_c3", 3, 64, 1),
        ("resblock2d_id", 64, 64, 1),
    ] {
        let block = resblock(&u, unit, cin, cout, stride, &device);
        let out = block.forward(f(&format!("{unit}/x")));
        assert_close(&format!("{unit}/out"), out, f(&format!("{unit}/out")), ABS_TOL, REL_TOL);
    }

    // training mode: batch statistics, and PyTorch's running-statistics update
    let ad = Device::flex().autodiff();
    let block = resblock(&u, "resblock2d_s2", 64, 64, 2, &ad);
    let x = u.float::<4>("resblock2d_s2/x", &ad).unwrap();
    let out = block.forward(x);
    let expected = u.float::<4>("resblock2d_s2/out_train", &ad).unwrap();
    assert_close("resblock2d_s2/out_train", out, expected, ABS_TOL, REL_TOL);
    let bn = &block.conv_layers.m1;
    let g = |k: &str| u.float::<1>(k, &ad).unwrap();
    assert_close(
        "resblock2d_s2/bn0_running_mean",
        bn.running_mean.value_sync(),
        g("resblock2d_s2/bn0_running_mean_after_train"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "resblock2d_s2/bn0_running_var",
        bn.running_var.value_sync(),
        g("resblock2d_s2/bn0_running_var_after_train"),
        ABS_TOL,
        REL_TOL,
    );
    // and back in evaluation mode the module is the eval one again
    let eval = block.valid();
    let x = u.float::<4>("resblock2d_s2/x", &device).unwrap();
    let _ = eval.forward(x);
}

#[test]
fn parity_cbr1d_and_minipointnet() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let f = |k: &str| u.float::<3>(k, &device).unwrap();
    for (unit, cin, cout) in [("cbr1d_proj", 128, 64), ("cbr1d_id", 64, 64)] {
        let mut block = ConvBnReluRes1dConfig::new(cin, cout).init(&device);
        load(&mut block, &u, unit);
        let out = block.forward(f(&format!("{unit}/x")));
        assert_close(&format!("{unit}/out"), out, f(&format!("{unit}/out")), ABS_TOL, REL_TOL);
    }
    let mut net = MiniPointNetConfig::new(3).init(&device);
    load(&mut net, &u, "minipointnet");
    assert_close(
        "minipointnet/out",
        net.forward(f("minipointnet/x")),
        f("minipointnet/out"),
        ABS_TOL,
        REL_TOL,
    );

    let ad = Device::flex().autodiff();
    let mut net = MiniPointNetConfig::new(3).init(&ad);
    load(&mut net, &u, "minipointnet");
    let out = net.forward(u.float::<3>("minipointnet/x", &ad).unwrap());
    assert_close(
        "minipointnet/out_train",
        out,
        u.float::<3>("minipointnet/out_train", &ad).unwrap(),
        ABS_TOL,
        REL_TOL,
    );
}

#[test]
fn parity_attentive_aggregation() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let f = |k: &str| u.float::<3>(k, &device).unwrap();
    let mut aa = GroupPointTransformerConfig::new().init(&device);
    load(&mut aa, &u, "aa");
    let idx = u.int::<2>("aa/idx", &device).unwrap();
    let out =
        aa.forward(f("aa/xyz"), f("aa/xyz_features"), f("aa/node"), f("aa/node_features"), idx);
    assert_close("aa/out", out, f("aa/out"), ABS_TOL, REL_TOL);
}

/// Rows whose 16th/17th neighbour distances differ by less than this may legitimately pick a
/// different 16th neighbour (fixture README §9).
const KNN_NEAR_TIE: f32 = 1e-3;

#[test]
fn parity_knn_point_transformer() {
    let Some(u) = units() else { return };
    let device = Device::flex();
    let f = |k: &str| u.float::<3>(k, &device).unwrap();
    let mut layer = KnnPointTransformerConfig::new().init(&device);
    load(&mut layer, &u, "knn_pt");
    let xyz = f("knn_pt/xyz");
    let knn = layer.neighbours(xyz.clone());
    let [b, n, k] = knn.dims();
    let ours = sorted_rows(knn.reshape([b * n, k]));
    let theirs = sorted_rows(u.int::<3>("knn_pt/knn_idx", &device).unwrap().reshape([b * n, k]));
    let gaps = u
        .float::<2>("knn_pt/knn_gap_16_17", &device)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let differing: Vec<usize> = (0..b * n).filter(|&r| ours[r] != theirs[r]).collect();
    eprintln!("knn_pt: {} of {} neighbour sets differ", differing.len(), b * n);
    for r in &differing {
        assert!(gaps[*r] < KNN_NEAR_TIE, "knn row {r} differs with gap {}", gaps[*r]);
    }
    assert_close(
        "knn_pt/out",
        layer.forward(xyz, f("knn_pt/features")),
        f("knn_pt/out"),
        ABS_TOL,
        REL_TOL,
    );
}
