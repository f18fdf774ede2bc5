//! The fine stage end to end on a tiny model: output shapes with GT-guided and predicted
//! candidates, and the frozen coarse model's mode.

use burn::prelude::*;
use cfi2p_model::Traced;
use cfi2p_model::fine::{Candidates, CountRule, FineI2P, FineRequest, SamplingReplay};
use cfi2p_testkit::model::{random_fine_input, tiny_fine_config};

#[test]
fn tiny_forward_shapes_both_candidate_sources() {
    let device = Device::flex();
    let cfg = tiny_fine_config();
    let model = cfg.init(&device);
    let (h, w, d) = (cfg.coarse.image.image_h, cfg.coarse.image.image_w, cfg.block.embed_dim);
    let (ni, np) = (cfg.coarse.image.num_patches(), cfg.coarse.point.num_proxy);
    let [b, n, m] = [2, 60, 20];
    let input = random_fine_input(&cfg, [b, n, m], &device);
    // training-style candidates: every set of sample 0, set 1 of sample 1
    let mut gt = vec![0f32; b * ni * np];
    for j in 0..np {
        gt[j] = 0.5;
    }
    gt[ni * np + 1] = 0.25;
    let gt = Tensor::<3>::from_data(TensorData::new(gt, [b, ni, np]), &device);
    let candidates = Candidates::GroundTruth { scores_gt: gt.clone(), num_map: gt };
    let request = FineRequest {
        input: input.clone(),
        candidates: candidates.clone(),
        replay: SamplingReplay::default(),
    };
    let (out, trace) = model.forward_traced(request);
    let l = np + 1;
    let (pn, k, p) = (cfg.pt_sample_num, cfg.topk_proxy, cfg.coarse.image.patch_size);
    assert_eq!(out.sampling.b_idx.len(), l);
    assert_eq!(out.features.img_feat_fine.dims(), [b, d, h, w]);
    assert_eq!(out.features.pt_feat_fine.dims(), [b, d, n]);
    assert_eq!(trace.tokens.pix.dims(), [l, k * p * p, d]);
    assert_eq!(trace.tokens.pts.dims(), [l, pn, d]);
    // the plain forward gives the same OT as the traced one
    let plain = model.forward(input.clone(), &candidates, &SamplingReplay::default());
    assert_eq!(plain.fine_log_assign.into_data(), out.fine_log_assign.clone().into_data());
    assert_eq!(out.sampling.pixel_xy.dims(), [l, 2, k * p * p]);
    assert_eq!(out.sampling.point_3d.dims(), [l, 3, pn]);
    assert_eq!(out.fine_log_assign.dims(), [l, k * p * p + 1, pn + 1]);
    // only patch 0 ranks positive for each candidate (ties keep the lowest index)
    assert!(out.sampling.patch_valid.chunks(k).all(|c| c[0] && !c[1]));
    // evaluation-style candidates: the coarse scores are thresholded, the caller's kept
    let (out, ex) = model.correspondences(input, CountRule::Code, 5);
    assert_eq!(ex.count.len(), out.sampling.b_idx.len());
    assert!(ex.corr_cand.iter().all(|&c| c < out.sampling.b_idx.len()));
    let low: i64 =
        out.coarse_scores.clone().lower_elem(cfg.coarse_matching_thres).int().sum().into_scalar();
    let zero: i64 = out.coarse_scores.clone().equal_elem(0.0).int().sum().into_scalar();
    assert_eq!(low, zero, "every score under the threshold is zeroed");
}

#[test]
fn frozen_coarse_model_eval_by_default_train_mode_as_option() {
    let ad = Device::flex().autodiff();
    let cfg = tiny_fine_config();
    let input = random_fine_input(&cfg, [1, 40, 20], &ad);
    let first_bn = |model: &FineI2P| {
        let bn = &model.coarse_model.img_transformer.embeddings.mini_resnet.residual_learning[0]
            .conv_layers
            .m1;
        bn.running_mean.value_sync().into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
    };
    for train_mode in [false, true] {
        let model = cfg.clone().with_coarse_train_mode(train_mode).init(&ad);
        let before = first_bn(&model);
        let out = model.forward(input.clone(), &Candidates::Predicted, &SamplingReplay::default());
        let grads = out.fine_log_assign.sum().backward();
        // the coarse model never gets a gradient; the fine head does
        assert!(model.coarse_model.bin_score.val().grad(&grads).is_none());
        assert!(model.bin_score.val().grad(&grads).is_some());
        // its BatchNorm statistics move only in the (quirk-15) training mode
        assert_eq!(first_bn(&model) != before, train_mode, "train_mode = {train_mode}");
    }
}
