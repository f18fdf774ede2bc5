//! The definition: scaled dot-product attention per head, with dropout on the probabilities.

use burn::nn::Dropout;
use burn::prelude::*;
use burn::tensor::activation::softmax;
use burn::tensor::module::attention as fused_attention;
use burn::tensor::ops::AttentionModuleOptions;

/// `[B, L, H·hd]` → `[B, H, L, hd]`.
pub(crate) fn split_heads(x: Tensor<3>, num_head: usize) -> Tensor<4> {
    let [b, l, d] = x.dims();
    x.reshape([b, l, num_head, d / num_head]).swap_dims(1, 2)
}

/// `[B, H, L, hd]` → `[B, L, H·hd]`.
pub(crate) fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, h, l, hd] = x.dims();
    x.swap_dims(1, 2).reshape([b, l, h * hd])
}

/// `softmax(q_h k_hᵀ · scale) v_h` per head with explicit probabilities, so that their dropout
/// applies (training).
///
/// # Shapes
/// - `q`: `[B, L, H·hd]`, `k`, `v`: `[B, S, H·hd]`
/// - output: `[B, L, H·hd]`
pub fn attention(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    num_head: usize,
    scale: f64,
    dropout: &Dropout,
) -> Tensor<3> {
    let (q, k, v) = (split_heads(q, num_head), split_heads(k, num_head), split_heads(v, num_head));
    let scores = q.matmul(k.swap_dims(2, 3)).mul_scalar(scale); // [B, H, L, S]
    merge_heads(dropout.forward(softmax(scores, 3)).matmul(v))
}

/// `(q ⊙ mask_q, k ⊙ mask_k, v ⊙ mask_k)`: the inputs of the fine stage's `MaskAttention`
/// (true = valid).
///
/// # Shapes
/// - `q`: `[B, L, D]`, `mask_q`: `[B, L]`; `k`, `v`: `[B, S, D]`, `mask_k`: `[B, S]`
pub fn mask_inputs(
    (q, k, v): (Tensor<3>, Tensor<3>, Tensor<3>),
    mask_q: &Tensor<2, Bool>,
    mask_k: &Tensor<2, Bool>,
) -> (Tensor<3>, Tensor<3>, Tensor<3>) {
    let mq = mask_q.clone().float().unsqueeze_dim::<3>(2); // [B, L, 1]
    let mk = mask_k.clone().float().unsqueeze_dim::<3>(2); // [B, S, 1]
    (q * mq, k * mk.clone(), v * mk)
}

/// The same through Burn's fused attention op (no probabilities materialised, no dropout):
/// for inference on devices without a host kernel.
///
/// # Shapes
/// As [`attention`].
pub fn attention_fused(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    num_head: usize,
    scale: f64,
) -> Tensor<3> {
    let options = AttentionModuleOptions { scale: Some(scale), ..Default::default() };
    let (q, k, v) = (split_heads(q, num_head), split_heads(k, num_head), split_heads(v, num_head));
    merge_heads(fused_attention(q, k, v, None, None, options))
}
