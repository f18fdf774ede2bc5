//! The definition: the model's composition.

use burn::nn::conv::Conv1d;
use burn::prelude::*;

/// `[w_a(first(x)), w_b(first(x))]`.
///
/// # Shapes
/// - `x`: `[B, Cin, N]`
/// - outputs: `[B, Ca, N]`, `[B, Cb, N]`
pub fn folded_projections(
    first: &Conv1d,
    [w_a, w_b]: [&Conv1d; 2],
    x: Tensor<3>,
) -> [Tensor<3>; 2] {
    let h = crate::pointwise_conv1d(first, x);
    [crate::pointwise_conv1d(w_a, h.clone()), crate::pointwise_conv1d(w_b, h)]
}
