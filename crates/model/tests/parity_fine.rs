//! Fine forward parity (fixture README §6): `weights` + `sample` → `fine.safetensors`, eval
//! mode, replaying the recorded random patch fills (`top3_used`); and the test-time extraction
//! from the stored inputs.

use cfi2p_testkit::model::{assert_close, diff, node2proxy, parity_file};

use burn::prelude::*;
use cfi2p_model::coarse::CoarseInput;
use cfi2p_model::fine::{
    Candidates, CountRule, ExtractionInput, FineI2P, FineI2PConfig, FineInput, FineRequest,
    SamplingReplay, extract_correspondences,
};
use cfi2p_model::weights::load_state_dict;
use cfi2p_model::{StateDict, Traced};

/// Every stored intermediate, relative to its largest |value| (issue acceptance: 1e-4).
const REL_TOL: f32 = 1e-4;
/// Absolute floor for tensors whose values are all tiny.
const ABS_TOL: f32 = 1e-5;
/// Entries below this are the −1e6 masked scores (f32 ulp 0.0625 there), compared apart.
const MASKED_ENTRY: f32 = -1e5;

fn ints(sd: &StateDict, key: &str) -> Vec<i64> {
    sd.data(key).unwrap().convert::<i64>().try_to_vec::<i64>().unwrap()
}

fn host_ints<const D: usize>(t: Tensor<D, Int>) -> Vec<i64> {
    t.into_data().convert::<i64>().try_to_vec::<i64>().unwrap()
}

fn host_bools<const D: usize>(t: Tensor<D, Bool>) -> Vec<i64> {
    host_ints(t.int())
}

/// Compares a tensor with −1e6 masked entries: the finite part at the usual tolerance, the
/// masked part at its f32 resolution.
fn assert_close_masked<const D: usize>(name: &str, ours: Tensor<D>, theirs: Tensor<D>) {
    let finite = theirs.clone().greater_elem(MASKED_ENTRY);
    let zero = theirs.zeros_like();
    let pick = |t: Tensor<D>, m: Tensor<D, Bool>| t.mask_where(m, zero.clone());
    assert_close(
        &format!("{name} (finite)"),
        pick(ours.clone(), finite.clone().bool_not()),
        pick(theirs.clone(), finite.clone().bool_not()),
        ABS_TOL,
        REL_TOL,
    );
    let d = diff(pick(ours, finite.clone()), pick(theirs, finite));
    assert!(d.max_abs <= 1.0, "{name}: masked entries moved by {}", d.max_abs);
}

fn fine_model(weights: &StateDict, device: &Device) -> FineI2P {
    let mut model = FineI2PConfig::new().init(device);
    load_state_dict(&mut model, weights, true).expect("fine weights");
    model
}

#[test]
fn parity_fine_forward() {
    let (Some(weights), Some(sample), Some(fx)) = (
        parity_file("weights.safetensors"),
        parity_file("sample.safetensors"),
        parity_file("fine.safetensors"),
    ) else {
        return;
    };
    let device = Device::flex();
    let model = fine_model(&weights, &device);
    let node = sample.float::<2>("node", &device).unwrap().unsqueeze_dim(0);
    let input = FineInput {
        coarse: CoarseInput {
            img: sample.float::<3>("img", &device).unwrap().unsqueeze_dim(0),
            pc: sample.float::<2>("pc", &device).unwrap().unsqueeze_dim(0),
            node2proxy: node2proxy(&node, model.coarse_model.pt_transformer.embeddings.num_proxy),
            node,
            pt2node: sample.int::<1>("pt2node", &device).unwrap().unsqueeze_dim(0),
        },
        point_xy_float: sample.float::<2>("point_xy_float", &device).unwrap().unsqueeze_dim(0),
    };
    // our own (stable-sort) point sampling is checked against the record; only the random
    // patch fills are replayed
    let replay =
        SamplingReplay { pt_idx: None, top_patches: Some(ints(&fx, "top3_used")), seed: 0 };
    let request = FineRequest { input: input.clone(), candidates: Candidates::Predicted, replay };
    let (out, trace) = model.forward_traced(request);
    let f2 = |k: &str| fx.float::<2>(k, &device).unwrap();
    let f3 = |k: &str| fx.float::<3>(k, &device).unwrap();
    let drop_b3 = |t: Tensor<3>| {
        let [_, a, b] = t.dims();
        t.reshape([a, b])
    };
    let drop_b4 = |t: Tensor<4>| {
        let [_, a, b, c] = t.dims();
        t.reshape([a, b, c])
    };

    // (a)–(e) features
    let feats = &trace.features;
    assert_close(
        "node_fused_conv0",
        drop_b3(feats.node_fused_conv0.clone()),
        f2("node_fused_conv0"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "node_fused_conv",
        drop_b3(feats.node_fused.clone()),
        f2("node_fused_conv"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "img_fused_conv",
        drop_b4(feats.img_fused.clone()),
        f3("img_fused_conv"),
        ABS_TOL,
        REL_TOL,
    );
    let first256 =
        |v: &[Tensor<3>]| Tensor::cat(v.iter().map(|t| t.clone().narrow(1, 0, 256)).collect(), 0);
    assert_close(
        "la_node_states_first256",
        first256(&feats.la_node_states),
        f3("la_node_states_first256"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "la_pixel_states_first256",
        first256(&feats.la_pixel_states),
        f3("la_pixel_states_first256"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "la_node_out",
        drop_b3(feats.la_node_states.last().unwrap().clone()),
        f2("la_node_out"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "la_pixel_out",
        drop_b3(feats.la_pixel_states.last().unwrap().clone()),
        f2("la_pixel_out"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "img_feat_fine",
        drop_b4(out.features.img_feat_fine.clone()),
        f3("img_feat_fine"),
        ABS_TOL,
        REL_TOL,
    );
    let n2048 = fx.shape("pt_feat_fine_first2048").unwrap()[1];
    let pt_fine = drop_b3(out.features.pt_feat_fine.clone().narrow(2, 0, n2048));
    assert_close("pt_feat_fine_first2048", pt_fine, f2("pt_feat_fine_first2048"), ABS_TOL, REL_TOL);

    // (f) thresholded coarse scores and candidates
    let [_, ni, np] = out.coarse_scores.dims();
    let thr_ref = f2("scores_thresholded").slice([0..ni, 0..np]);
    assert_close(
        "scores_thresholded",
        drop_b3(out.coarse_scores.clone()),
        thr_ref,
        ABS_TOL,
        REL_TOL,
    );
    let s = &out.sampling;
    let as_i64 = |v: &[usize]| v.iter().map(|&x| x as i64).collect::<Vec<_>>();
    assert_eq!(as_i64(&s.b_idx), ints(&fx, "b_idx"), "b_idx");
    assert_eq!(as_i64(&s.n_idx), ints(&fx, "n_idx"), "n_idx");
    assert_eq!(as_i64(&s.set_sizes[0]), ints(&fx, "set_sizes"), "set_sizes");
    // (g) sampling: identical indices (stable sort) and masks
    assert_eq!(s.pt_idx, ints(&fx, "sampled_pt_idx"), "sampled_pt_idx");
    assert_eq!(host_bools(s.pt_mask.clone()), ints(&fx, "sample_pt_mask"), "sample_pt_mask");
    assert_close("sampled_point_xy", s.point_xy.clone(), f3("sampled_point_xy"), ABS_TOL, REL_TOL);
    assert_close("sampled_point_3d", s.point_3d.clone(), f3("sampled_point_3d"), ABS_TOL, REL_TOL);
    assert_close(
        "sampled_coarse_scores",
        s.coarse_scores.clone(),
        f2("sampled_coarse_scores"),
        ABS_TOL,
        REL_TOL,
    );
    // (h) top-k: our ranking equals the recorded one wherever it is valid
    let valid_ref = ints(&fx, "top3_valid");
    let raw_ref = ints(&fx, "top3_raw");
    let valid_ours: Vec<i64> = s.patch_valid.iter().map(|&v| i64::from(v)).collect();
    assert_eq!(valid_ours, valid_ref, "top3_valid");
    let rng_free = SamplingReplay::default();
    let ours_raw = model
        .sample(
            out.coarse_scores.clone(),
            &Candidates::Predicted,
            &input,
            &rng_free,
            out.coarse.img_feat.dims()[3],
        )
        .top_patches;
    for i in 0..raw_ref.len() {
        if valid_ref[i] == 1 {
            assert_eq!(ours_raw[i], raw_ref[i], "top3_raw[{i}]");
        }
    }
    assert_eq!(host_ints(s.pixel_xy.clone()), ints(&fx, "sampled_pixel_xy"), "sampled_pixel_xy");
    assert_eq!(
        host_bools(s.pixel_mask.clone()),
        ints(&fx, "sample_pixel_mask"),
        "sample_pixel_mask"
    );

    // (i) masked interaction on the recorded subset
    let subset = fx.int::<1>("masked_subset", &device).unwrap();
    let sub = |t: Tensor<3>| t.select(0, subset.clone());
    assert_close(
        "masked_subset_in_pix",
        sub(trace.tokens.pix.clone()),
        f3("masked_subset_in_pix"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "masked_subset_in_pts",
        sub(trace.tokens.pts.clone()),
        f3("masked_subset_in_pts"),
        ABS_TOL,
        REL_TOL,
    );
    let states = |v: &[[Tensor<3>; 2]]| {
        Tensor::stack::<5>(
            v.iter()
                .map(|[a, b]| Tensor::stack::<4>(vec![sub(a.clone()), sub(b.clone())], 0))
                .collect(),
            0,
        )
    };
    let f5 = |k: &str| fx.float::<5>(k, &device).unwrap();
    assert_close(
        "masked_subset_pix_states",
        states(&trace.matching.pix_states),
        f5("masked_subset_pix_states"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "masked_subset_pts_states",
        states(&trace.matching.pts_states),
        f5("masked_subset_pts_states"),
        ABS_TOL,
        REL_TOL,
    );
    // (j) fine scores and OT
    assert_close_masked(
        "masked_subset_fine_scores_masked",
        sub(trace.fine_scores_masked.clone()),
        f3("masked_subset_fine_scores_masked"),
    );
    assert_close_masked("fine_log_ot", out.fine_log_assign.clone(), f3("fine_log_ot"));
    assert_close(
        "exp(fine_log_ot)",
        out.fine_log_assign.clone().exp(),
        f3("fine_log_ot").exp(),
        ABS_TOL,
        REL_TOL,
    );
}

#[test]
fn parity_fine_extraction() {
    let Some(fx) = parity_file("fine.safetensors") else { return };
    let device = Device::flex();
    let set_sizes = ints(&fx, "set_sizes");
    let n_idx = ints(&fx, "n_idx");
    let input = ExtractionInput {
        fine_log_assign: fx.float::<3>("fine_log_ot", &device).unwrap(),
        coarse_scores: fx.float::<2>("sampled_coarse_scores", &device).unwrap(),
        pt_mask: fx.bool::<2>("sample_pt_mask", &device).unwrap(),
        pixel_mask: fx.bool::<2>("sample_pixel_mask", &device).unwrap(),
        pixel_xy: fx.int::<3>("sampled_pixel_xy", &device).unwrap(),
        point_3d: fx.float::<3>("sampled_point_3d", &device).unwrap(),
        set_sizes: n_idx.iter().map(|&j| set_sizes[j as usize] as usize).collect(),
        topk: 3,
    };
    let ex = extract_correspondences(input.clone(), CountRule::Code);
    let l = ex.count.len();
    let tensor = |v: Vec<f32>, shape: Vec<usize>| {
        Tensor::<1>::from_data(TensorData::new(v, [shape.iter().product::<usize>()]), &device)
    };
    let flat = |k: &str| {
        let t = fx.data(k).unwrap();
        let n = t.shape().iter().product::<usize>();
        Tensor::<1>::from_data(
            TensorData::new(t.convert::<f32>().try_to_vec::<f32>().unwrap(), [n]),
            &device,
        )
    };
    assert_close(
        "test_coarse_top3",
        tensor(ex.coarse_topk.clone(), vec![l * 3]),
        flat("test_coarse_top3"),
        ABS_TOL,
        REL_TOL,
    );
    assert_eq!(ex.count, ints(&fx, "test_N"), "test_N");
    assert_close(
        "test_dustbin_row",
        tensor(ex.dustbin.clone(), vec![ex.dustbin.len()]),
        flat("test_dustbin_row"),
        ABS_TOL,
        REL_TOL,
    );
    let thr_idx: Vec<i64> = ex.thr_index.iter().map(|t| t.map_or(-1, |t| t as i64)).collect();
    assert_eq!(thr_idx, ints(&fx, "test_thr_index"), "test_thr_index");
    assert_close("test_thr", tensor(ex.thr.clone(), vec![l]), flat("test_thr"), ABS_TOL, REL_TOL);
    assert_close(
        "test_e_xy",
        tensor(ex.e_xy.clone(), vec![ex.e_xy.len()]),
        flat("test_e_xy"),
        ABS_TOL,
        REL_TOL,
    );
    let keep: Vec<i64> = ex.keep.iter().map(|&k| i64::from(k)).collect();
    assert_eq!(keep, ints(&fx, "test_keep_mask"), "test_keep_mask");
    let as_i64 = |v: &[usize]| v.iter().map(|&x| x as i64).collect::<Vec<_>>();
    assert_eq!(as_i64(&ex.corr_cand), ints(&fx, "test_corr_cand"), "test_corr_cand");
    assert_eq!(as_i64(&ex.corr_slot), ints(&fx, "test_corr_slot"), "test_corr_slot");
    let p3: Vec<f32> = ex.pts3d.iter().flatten().copied().collect();
    let p2: Vec<f32> = ex.pts2d.iter().flatten().copied().collect();
    assert_close(
        "test_pts3d",
        tensor(p3.clone(), vec![p3.len()]),
        flat("test_pts3d"),
        ABS_TOL,
        REL_TOL,
    );
    assert_close(
        "test_pts2d_pred",
        tensor(p2.clone(), vec![p2.len()]),
        flat("test_pts2d_pred"),
        ABS_TOL,
        REL_TOL,
    );
    eprintln!("kept {} correspondences", ex.corr_cand.len());

    // the other count rules keep at most as many points per candidate as the code's
    let fixed = extract_correspondences(input, CountRule::FixedOffByOne);
    assert!(fixed.corr_cand.len() < ex.corr_cand.len());
}
