//! Coarse backward parity (fixture README §8): `weights` + `grads/batch/*`, dropout 0, BatchNorm in
//! training mode → the coarse and fine losses (through `cfi2p-supervision`) and the stored
//! parameter gradients.

use cfi2p_testkit::model::{
    LOSS_REL_TOL, assert_close, batch_input, check_grads, grad_keys, parity_file,
};

use burn::prelude::*;
use cfi2p_model::CoarseI2PConfig;
use cfi2p_model::weights::{load_state_dict, named_gradients};
use cfi2p_supervision::{Reduction, coarse_matching_loss};

/// Train-mode activations (batch statistics over 2 images), relative to their max.
const ACT_REL_TOL: f32 = 1e-4;

#[test]
fn parity_grads_coarse() {
    let (Some(weights), Some(fx)) =
        (parity_file("weights.safetensors"), parity_file("grads.safetensors"))
    else {
        return;
    };
    let device = Device::flex().autodiff();
    let mut model = CoarseI2PConfig::new().without_dropout().init(&device);
    load_state_dict(&mut model, &weights.with_prefix("coarse_model"), true)
        .expect("coarse weights");
    let out = model.forward(batch_input(&fx, &device));

    // train-mode activations
    let rows = fx.shape("coarse/img_feat_rows0_7").unwrap()[2];
    let img_rows = out.img_feat.clone().narrow(2, 0, rows);
    assert_close(
        "coarse/img_feat_rows0_7",
        img_rows,
        fx.float::<4>("coarse/img_feat_rows0_7", &device).unwrap(),
        0.0,
        ACT_REL_TOL,
    );
    assert_close(
        "coarse/node_feat",
        out.node_feat.clone(),
        fx.float::<3>("coarse/node_feat", &device).unwrap(),
        0.0,
        ACT_REL_TOL,
    );
    assert_close(
        "coarse/coarse_log_ot",
        out.log_assign.clone(),
        fx.float::<3>("coarse/coarse_log_ot", &device).unwrap(),
        0.0,
        ACT_REL_TOL,
    );

    let gt = fx.float::<3>("coarse/scores_gt", &device).unwrap();
    let loss = coarse_matching_loss(out.log_assign, gt, Reduction::Mean).expect("coarse loss");
    let expected = fx.scalar("coarse/loss").unwrap() as f32;
    let ours: f32 = loss.clone().into_scalar();
    eprintln!("coarse loss {ours} vs {expected}");
    assert!(
        ((ours - expected) / expected).abs() <= LOSS_REL_TOL,
        "coarse loss {ours} vs {expected}"
    );

    let grads = loss.backward();
    let keys = grad_keys(&fx, "coarse/grad/", "coarse_model.");
    let named = named_gradients(&model, &grads, &keys);
    check_grads(&fx, "coarse/grad/", "coarse_model.", &named, &device);

    // BatchNorm running statistics after the one train forward (PyTorch's unbiased update)
    let bn = &model.img_transformer.embeddings.mini_resnet.residual_learning[0].conv_layers.m1;
    let key = "coarse/bn_after/coarse_model.img_transformer.embeddings.mini_resnet.residual_learning.0.conv_layers.1";
    assert_close(
        "bn_after running_mean",
        bn.running_mean.value_sync(),
        fx.float::<1>(&format!("{key}.running_mean"), &device).unwrap(),
        0.0,
        ACT_REL_TOL,
    );
    assert_close(
        "bn_after running_var",
        bn.running_var.value_sync(),
        fx.float::<1>(&format!("{key}.running_var"), &device).unwrap(),
        0.0,
        ACT_REL_TOL,
    );
}
