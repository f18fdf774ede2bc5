//! The definition: `Drop(fc2(Drop(GELU(fc1(x)))))` with the exact (erf) GELU.

use burn::nn::{Dropout, Linear};
use burn::prelude::*;
use burn::tensor::activation::gelu;

/// # Shapes
/// - `x`: `[B, L, D]`
/// - output: `[B, L, D]`
pub fn mlp_gelu(x: Tensor<3>, fc1: &Linear, fc2: &Linear, dropout: &Dropout) -> Tensor<3> {
    let x = dropout.forward(gelu(fc1.forward(x)));
    dropout.forward(fc2.forward(x))
}
