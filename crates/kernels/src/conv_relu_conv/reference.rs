//! The definition: the model's composition without the fused op.

use burn::nn::conv::Conv1d;
use burn::prelude::*;

/// `pointwise_conv1d(m2, relu(pointwise_conv1d(m0, x)))`.
///
/// # Shapes
/// - `x`: `[B, Cin, N]`
/// - output: `[B, Cout, N]`
pub fn conv_relu_conv(m0: &Conv1d, m2: &Conv1d, x: Tensor<3>) -> Tensor<3> {
    crate::pointwise_conv1d(m2, crate::relu(crate::pointwise_conv1d(m0, x)))
}
