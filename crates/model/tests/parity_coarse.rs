//! Coarse forward parity (fixture README §5): `weights.safetensors` (`coarse_model.*`) +
//! `sample.safetensors` → every tensor of `coarse.safetensors`, in eval mode.

use cfi2p_testkit::model::{assert_close, node2proxy, parity_file, sorted_rows};

use burn::prelude::*;
use cfi2p_model::coarse::CoarseInput;
use cfi2p_model::weights::load_state_dict;
use cfi2p_model::{CoarseI2P, CoarseI2PConfig, StateDict, Traced};

/// Every stored intermediate, relative to its largest |value| (issue acceptance: 1e-4; the
/// fixtures' own float32-vs-float64 spread is ~1e-6 of the max, README §9).
const REL_TOL: f32 = 1e-4;
/// Absolute floor for tensors whose values are all tiny.
const ABS_TOL: f32 = 1e-5;
/// kNN rows whose 16th/17th distance gap is below this may pick another 16th neighbour.
const KNN_NEAR_TIE: f32 = 1e-3;

/// Loads the coarse part of the official weights.
pub fn coarse_model(weights: &StateDict, device: &Device) -> CoarseI2P {
    let mut model = CoarseI2PConfig::new().init(device);
    let report = load_state_dict(&mut model, &weights.with_prefix("coarse_model"), true)
        .expect("coarse weights");
    assert!(report.ignored.iter().any(|k| k.contains("embedding_layers")), "duplicates checked");
    model
}

/// The sample's inputs; the node → proxy map (computed by the reference inside the network,
/// by the data crate here) comes from the model crate's oracle, checked below.
fn sample_input(sample: &StateDict, device: &Device) -> CoarseInput {
    let node = sample.float::<2>("node", device).unwrap().unsqueeze_dim(0);
    CoarseInput {
        img: sample.float::<3>("img", device).unwrap().unsqueeze_dim(0),
        pc: sample.float::<2>("pc", device).unwrap().unsqueeze_dim(0),
        node2proxy: node2proxy(&node, CoarseI2PConfig::new().point.num_proxy),
        node,
        pt2node: sample.int::<1>("pt2node", device).unwrap().unsqueeze_dim(0),
    }
}

#[test]
fn parity_coarse_forward() {
    let (Some(weights), Some(sample), Some(fx)) = (
        parity_file("weights.safetensors"),
        parity_file("sample.safetensors"),
        parity_file("coarse.safetensors"),
    ) else {
        return;
    };
    let device = Device::flex();
    let model = coarse_model(&weights, &device);
    let input = sample_input(&sample, &device);
    let input_node2proxy = input.node2proxy.clone();
    let (out, trace) = model.forward_traced(input);
    let check2 = |name: &str, ours: Tensor<2>| {
        assert_close(name, ours, fx.float::<2>(name, &device).unwrap(), ABS_TOL, REL_TOL);
    };
    let check3 = |name: &str, ours: Tensor<3>| {
        assert_close(name, ours, fx.float::<3>(name, &device).unwrap(), ABS_TOL, REL_TOL);
    };
    let first = |t: Tensor<3>, n: usize| {
        let [_, c, _] = t.dims();
        t.narrow(2, 0, n).reshape([c, n])
    };
    let drop_b3 = |t: Tensor<3>| {
        let [_, a, b] = t.dims();
        t.reshape([a, b])
    };
    let stack = |v: &[Tensor<3>]| Tensor::cat(v.to_vec(), 0);

    // image branch
    let [_, d, h, w] = out.img_feat.dims();
    check3("img_feat", out.img_feat.clone().reshape([d, h, w]));
    let [_, _, hp, wp] = trace.patch_conv_out.dims();
    check3("patch_conv_out", trace.patch_conv_out.clone().reshape([d, hp, wp]));
    check2("pixel_embed", drop_b3(trace.pixel_embed.clone()));
    check3("pixel_proxy_sa", stack(&trace.pixel_proxy_sa));
    check2("pixel_proxy_init", drop_b3(trace.pixel_proxy_sa.last().unwrap().clone()));

    // point branch
    let pt = &trace.point.embeddings;
    let n512 = fx.shape("x_feat_raw_first512").unwrap()[1];
    check2("x_feat_raw_first512", first(pt.x_feat_raw.clone(), n512));
    check2("node_feat_raw", drop_b3(pt.node_feat_raw.clone()));
    check2("node_feat_aa0", drop_b3(pt.node_feat_aa0.clone()));
    check2("x_feat_mlp0_first512", first(pt.x_feat_mlp0.clone(), n512));
    check2("node_feat_aa1", drop_b3(pt.node_feat_aa1.clone()));
    let n2048 = fx.shape("pt_feat_first2048").unwrap()[1];
    check2("pt_feat_first2048", first(out.pt_feat.clone(), n2048));
    check2("node_feat_aa_node", drop_b3(pt.node_feat_aa_node.clone()));
    check3("node_feat_knn", stack(&pt.node_feat_knn));
    check2("node_feat", drop_b3(out.node_feat.clone()));
    check2("proxy_feat_aa", drop_b3(pt.proxy_feat_aa.clone()));
    check3("point_proxy_sa", stack(&trace.point.sa_states));
    check2("point_proxy_init", drop_b3(trace.point_proxy_init.clone()));

    // kNN sets: identical except documented near-ties
    let [_, m, k] = pt.knn_idx.dims();
    let ours = sorted_rows(pt.knn_idx.clone().reshape([m, k]));
    let theirs = sorted_rows(fx.int::<2>("knn_idx", &device).unwrap());
    let gaps =
        fx.float::<1>("knn_gap_16_17", &device).unwrap().into_data().try_to_vec::<f32>().unwrap();
    let differing: Vec<usize> = (0..m).filter(|&r| ours[r] != theirs[r]).collect();
    eprintln!("knn_idx: {} of {m} neighbour sets differ", differing.len());
    for r in differing {
        assert!(gaps[r] < KNN_NEAR_TIE, "knn row {r} differs with gap {}", gaps[r]);
    }
    // node2proxy (the oracle the data crate's map is tested against): exact
    let n2p =
        input_node2proxy.reshape([m]).into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
    let n2p_ref = fx
        .int::<1>("node2proxy", &device)
        .unwrap()
        .into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .unwrap();
    assert_eq!(n2p, n2p_ref, "node2proxy");

    // interaction rounds
    check3("round_img_after_p2i", stack(&trace.round_img_after_p2i));
    check3("round_pt_after_i2p", stack(&trace.round_pt_after_i2p));
    check3("round_img_after_sa", stack(&trace.round_img_after_sa));
    check3("round_pt_after_sa", stack(&trace.round_pt_after_sa));
    check2("pixel_proxy_final", drop_b3(out.img_proxy.clone()));
    check2("point_proxy_final", drop_b3(out.pt_proxy.clone()));

    // scores and OT (log space and probabilities)
    check2("coarse_scores_raw", drop_b3(out.scores_raw.clone()));
    check2("coarse_log_ot", drop_b3(out.log_assign.clone()));
    let exp_ref = fx.float::<2>("coarse_log_ot", &device).unwrap().exp();
    assert_close(
        "exp(coarse_log_ot)",
        drop_b3(out.log_assign.clone()).exp(),
        exp_ref,
        ABS_TOL,
        REL_TOL,
    );
}
