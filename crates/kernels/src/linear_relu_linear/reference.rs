//! The definition: the model's composition.

use burn::nn::Linear;
use burn::prelude::*;

/// `m2.forward(relu(m0.forward(x)))`.
///
/// # Shapes
/// - `x`: `[..., Cin]`
/// - output: `[..., Cout]`
pub fn linear_relu_linear<const D: usize>(m0: &Linear, m2: &Linear, x: Tensor<D>) -> Tensor<D> {
    m2.forward(crate::relu(m0.forward(x)))
}
