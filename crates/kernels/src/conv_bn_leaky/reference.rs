//! The definition: the three layers as the model composes them without the fused op.

use burn::nn::conv::Conv1d;
use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;

/// `leaky_relu(batch_norm_train(pointwise_conv1d(conv, x)))`, with the batch statistics.
///
/// # Shapes
/// - `x`: `[B, Cin, N]`; `gamma`, `beta`: `[Cout]`
/// - output: `[B, Cout, N]`; mean and biased variance `[Cout]`
pub fn conv_bn_leaky(
    conv: &Conv1d,
    x: Tensor<3>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
    slope: f64,
) -> BatchNormTrainOutput<3> {
    let z = crate::pointwise_conv1d(conv, x);
    let bn = crate::batch_norm_train(z, gamma, beta, epsilon);
    BatchNormTrainOutput { output: crate::leaky_relu(bn.output, slope), ..bn }
}
