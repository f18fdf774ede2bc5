//! The definition: Burn's training-mode batch norm (statistics over every dim but 1).

use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;

/// # Shapes
/// - `x`: `[B, C, ...]`, `gamma`, `beta`: `[C]`
/// - output: like `x`; mean and biased variance `[C]`
pub fn batch_norm_train<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
) -> BatchNormTrainOutput<D> {
    burn::tensor::module::batch_norm_train(x, gamma, beta, epsilon)
}
