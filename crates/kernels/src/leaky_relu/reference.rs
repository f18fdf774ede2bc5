//! The definition under autodiff: `x + (1 − a)·relu(−x)`, differentiated through `relu`'s
//! dedicated backward (cheaper than Burn's `leaky_relu`, whose `mask_where` backward makes two
//! masked copies); exact for x ≥ 0 and within an ulp of `a·x` for x < 0.

use burn::prelude::*;
use burn::tensor::activation::relu;

/// # Shapes
/// - `x`: any
/// - output: same as `x`
pub fn leaky_relu_composed<const D: usize>(x: Tensor<D>, slope: f64) -> Tensor<D> {
    x.clone() + relu(x.neg()).mul_scalar(1.0 - slope)
}
