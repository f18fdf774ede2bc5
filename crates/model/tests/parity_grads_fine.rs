//! Fine backward parity (fixture README §8; its own test binary so that its ~12 GB peak
//! does not overlap the other backward test): `weights` + `grads/batch/*`, dropout 0, BatchNorm in
//! training mode → the coarse and fine losses (through `cfi2p-supervision`) and the stored
//! parameter gradients.

use cfi2p_testkit::model::{LOSS_REL_TOL, batch_input, check_grads, grad_keys, parity_file};

use burn::prelude::*;
use cfi2p_model::fine::{Candidates, FineI2PConfig, FineInput, SamplingReplay};
use cfi2p_model::weights::{load_state_dict, named_gradients};
use cfi2p_supervision::{Reduction, fine_matching_loss};

#[test]
fn parity_grads_fine() {
    let (Some(weights), Some(fx)) =
        (parity_file("weights.safetensors"), parity_file("grads.safetensors"))
    else {
        return;
    };
    let device = Device::flex().autodiff();
    // the released fine training runs the frozen coarse model in training mode (quirk 15)
    let mut model =
        FineI2PConfig::new().without_dropout().with_coarse_train_mode(true).init(&device);
    load_state_dict(&mut model, &weights, true).expect("fine weights");
    let ints = |k: &str| fx.data(k).unwrap().convert::<i64>().try_to_vec::<i64>().unwrap();
    let gt_c = fx.float::<3>("coarse/scores_gt", &device).unwrap();
    let [b, ni1, np1] = gt_c.dims();
    let candidates = Candidates::GroundTruth {
        scores_gt: gt_c.slice([0..b, 0..ni1 - 1, 0..np1 - 1]),
        num_map: fx.float::<3>("coarse/num_map", &device).unwrap(),
    };
    let replay =
        SamplingReplay { pt_idx: None, top_patches: Some(ints("fine/top3_used")), seed: 0 };
    let input = FineInput {
        coarse: batch_input(&fx, &device),
        point_xy_float: fx.float::<3>("batch/point_xy_float", &device).unwrap(),
    };
    let out = model.forward(input, &candidates, &replay);
    let s = &out.sampling;
    let as_i64 = |v: &[usize]| v.iter().map(|&x| x as i64).collect::<Vec<_>>();
    assert_eq!(as_i64(&s.b_idx), ints("fine/b_idx"), "b_idx");
    assert_eq!(as_i64(&s.n_idx), ints("fine/n_idx"), "n_idx");
    assert_eq!(s.pt_idx, ints("fine/sampled_pt_idx"), "sampled_pt_idx");
    let valid: Vec<i64> = s.patch_valid.iter().map(|&v| i64::from(v)).collect();
    assert_eq!(valid, ints("fine/top3_valid"), "top3_valid");

    let gt_f = fx.int::<3>("fine/fine_gt_u8", &device).unwrap().float();
    let loss = fine_matching_loss(out.fine_log_assign, gt_f, Reduction::Mean).expect("fine loss");
    let expected = fx.scalar("fine/loss").unwrap() as f32;
    let ours: f32 = loss.clone().into_scalar();
    eprintln!("fine loss {ours} vs {expected}");
    assert!(((ours - expected) / expected).abs() <= LOSS_REL_TOL, "fine loss {ours} vs {expected}");

    let grads = loss.backward();
    let keys = grad_keys(&fx, "fine/grad/", "");
    let named = named_gradients(&model, &grads, &keys);
    check_grads(&fx, "fine/grad/", "", &named, &device);
    // the frozen coarse model receives no gradient
    let coarse_keys = vec!["coarse_model.bin_score".to_string()];
    assert!(
        named_gradients(&model, &grads, &coarse_keys).is_empty(),
        "coarse parameters got a gradient"
    );
}
