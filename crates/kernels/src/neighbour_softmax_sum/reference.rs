//! The definition: a softmax over the neighbours (dim 2) and the weighted sum.

use burn::prelude::*;
use burn::tensor::activation::softmax;

/// # Shapes
/// - `attn`, `values`: `[B, N, K, C]`
/// - output: `[B, N, C]`
pub fn neighbour_softmax_sum(attn: Tensor<4>, values: Tensor<4>) -> Tensor<3> {
    let [b, n, _, c] = attn.dims();
    (softmax(attn, 2) * values).sum_dim(2).reshape([b, n, c])
}
