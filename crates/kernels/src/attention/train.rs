//! The training kernel (flex autodiff): the host kernel's row passes ([`forward_host`]) with
//! the dropout of the probabilities fused in, tracked through [`super::backward::AttentionBackward`].
//!
//! The reference composition materialises the scores, the softmax's intermediates, a
//! Bernoulli tensor from Burn's ChaCha generator and the dropped probabilities, each
//! `[B, H, L, S]` (for one KITTI sample's fine pixel self-attention, 101 × 8 × 192 × 192, i.e.
//! 119 MB each), and its matmuls run 8-wide heads as hundreds of tiny GEMMs. Here only each
//! row's max and 1/Σ are kept; the backward recomputes the probabilities, and the dropout mask
//! comes from a counter-based generator keyed by the row, so both passes draw the same mask
//! without storing it.

use std::sync::Arc;

use burn::nn::Dropout;
use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;

use super::host::{Dims, Valid, forward_host};
use crate::dropout::DropMask;
use crate::flex::{
    contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff, true_indices,
};

/// What the backward pass needs: the inputs, each row's max and 1/Σ (`[B, H, L]`), the mask.
#[derive(Debug)]
pub(super) struct AttentionTape {
    pub(super) q: FlexTensor,
    pub(super) k: FlexTensor,
    pub(super) v: FlexTensor,
    pub(super) max: Vec<f32>,
    pub(super) inv: Vec<f32>,
    pub(super) mask: DropMask,
    pub(super) dims: Dims,
    pub(super) scale: f32,
    /// The rows of a masked call.
    pub(super) valid: Option<Valid>,
}

/// [`super::attention`] on flex autodiff with the dropout of `dropout` (when it is in
/// training mode) fused in; `None` on any other device or for empty inputs. The mask's seed
/// is drawn from the device's generator, so `device.seed` makes it reproducible as it does
/// Burn's dropout.
///
/// # Shapes
/// - `q`: `[B, L, H·hd]`, `k`, `v`: `[B, S, H·hd]`
/// - output: `[B, L, H·hd]`
pub(super) fn attention_train(
    (q, k, v): (&Tensor<3>, &Tensor<3>, &Tensor<3>),
    num_head: usize,
    scale: f64,
    dropout: &Dropout,
    masks: Option<(&Tensor<2, Bool>, &Tensor<2, Bool>)>,
) -> Option<Tensor<3>> {
    let device = q.device();
    let [b, l, d] = q.dims();
    let [_, s, _] = k.dims();
    if b * l * s * d == 0 || !is_flex_autodiff(&device) {
        return None;
    }
    assert_eq!(k.dims(), [b, s, d], "attention: key shape {:?}", k.dims());
    assert_eq!(v.dims(), [b, s, d], "attention: value shape {:?}", v.dims());
    assert!(num_head > 0 && d % num_head == 0, "attention: width {d} over {num_head} heads");
    let valid = masks.map(|(mask_q, mask_k)| {
        assert_eq!(mask_q.dims(), [b, l], "attention: a [{b}, {l}] query mask");
        assert_eq!(mask_k.dims(), [b, s], "attention: a [{b}, {s}] key mask");
        valid_rows(mask_q, mask_k)
    });
    let mask = DropMask::of(dropout, &device);
    Some(attention_train_masked((q, k, v), num_head, scale, mask, valid))
}

/// The rows of a masked call from its `[B, L]` query and `[B, S]` key masks (true = valid).
pub(super) fn valid_rows(mask_q: &Tensor<2, Bool>, mask_k: &Tensor<2, Bool>) -> Valid {
    let [b, l] = mask_q.dims();
    let [_, s] = mask_k.dims();
    let mut queries = vec![false; b * l];
    for i in true_indices(mask_q) {
        queries[i as usize] = true;
    }
    let mut keys = vec![Vec::new(); b];
    for j in true_indices(mask_k) {
        keys[j as usize / s].push(j % s as u32);
    }
    Valid { queries, keys }
}

/// [`attention_train`] with a given dropout mask and the rows of a masked call (flex
/// autodiff tensors, non-empty).
pub(super) fn attention_train_masked(
    (q, k, v): (&Tensor<3>, &Tensor<3>, &Tensor<3>),
    num_head: usize,
    scale: f64,
    mask: DropMask,
    valid: Option<Valid>,
) -> Tensor<3> {
    let [b, l, d] = q.dims();
    let [_, s, _] = k.dims();
    let dims = Dims { b, l, s, d, h: num_head };
    let (q_ad, k_ad, v_ad) = (into_ad(q.clone()), into_ad(k.clone()), into_ad(v.clone()));
    let (qc, kc, vc) =
        (contiguous(q_ad.primitive()), contiguous(k_ad.primitive()), contiguous(v_ad.primitive()));
    let scale = scale as f32;
    let (out, max, inv) = forward_host(
        (host_f32(&qc), host_f32(&kc), host_f32(&vc)),
        dims,
        scale,
        mask,
        valid.as_ref(),
    );
    let out = flex_from_vec(out, vec![b, l, d]);
    let tracked = match super::backward::AttentionBackward
        .prepare::<NoCheckpointing>([q_ad.node(), k_ad.node(), v_ad.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let tape = AttentionTape { q: qc, k: kc, v: vc, max, inv, mask, dims, scale, valid };
            prep.finish(Arc::new(tape), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    from_ad(tracked)
}
