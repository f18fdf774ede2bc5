//! Two `Linear`s with a ReLU between, on tokens (the kNN point transformers' `fc_delta` and
//! `fc_gamma`, over `[B, M, K, d]` neighbour tokens).
//!
//! - [`reference`]: the composition, whose second layer keeps the hidden activation for its
//!   weight gradient: 40 MiB a call at B = 8 (1280 nodes × 16 neighbours);
//! - `host` (flex autodiff): one op that keeps only its input and computes the hidden
//!   activation again in the backward, a chunk of tokens at a time. The products are the
//!   `gemm` crate's, in another summation order than Burn's matmul; the ReLU and its
//!   gradient are flex's (NaN passed). [`crate::conv_relu_conv()`] is the same op in the
//!   channels-first layout.

#[cfg(feature = "flex")]
mod host;
pub mod reference;

use burn::nn::Linear;
use burn::prelude::*;

/// `m2.forward(relu(m0.forward(x)))`.
///
/// # Shapes
/// - `x`: `[..., Cin]`
/// - output: `[..., Cout]`
pub fn linear_relu_linear<const D: usize>(m0: &Linear, m2: &Linear, x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "flex")]
    if crate::target::Target::of(&x.device()) == crate::target::Target::FlexAutodiff
        && let (Some(b0), Some(b2)) = (&m0.bias, &m2.bias)
    {
        let flat = |l: &Linear| {
            let [i, o] = l.weight.dims();
            l.weight.val().reshape([i * o])
        };
        let [cin, h] = m0.weight.dims();
        let cout = m2.weight.dims()[1];
        let dims = x.dims();
        let rows = dims[..D - 1].iter().product::<usize>();
        assert_eq!(dims[D - 1], cin, "linear_relu_linear: input width {} != {cin}", dims[D - 1]);
        let x2 = x.reshape([rows, cin]);
        let params = [&flat(m0), &b0.val(), &flat(m2), &b2.val()];
        let y = host::linear_relu_linear_train(&x2, params, [cin, h, cout]);
        let mut out = dims;
        out[D - 1] = cout;
        return y.reshape(out);
    }
    reference::linear_relu_linear(m0, m2, x)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::nn::LinearConfig;
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    /// Weight gradients sum every token's product (~10⁴ terms) in another order.
    const SUM_TOL: f32 = 1e-4;

    /// Distinct sizes `[A, B, C, Cin, H, Cout]`: 3 inputs as `fc_delta`; A·B·C = 5005 tokens,
    /// beyond one chunk (4096) with a ragged tail.
    const SIZES: [[usize; 6]; 2] = [[2, 3, 5, 3, 7, 6], [5, 7, 143, 6, 9, 4]];

    #[test]
    fn flex_kernel_matches_the_composition_values_and_gradients() {
        let device = Device::flex().autodiff();
        for [a, b, c, cin, h, cout] in SIZES {
            let m0 = LinearConfig::new(cin, h).init(&device);
            let m2 = LinearConfig::new(h, cout).init(&device);
            let x = Tensor::<4>::random([a, b, c, cin], Distribution::Normal(0.0, 2.0), &device)
                .require_grad();
            let ours = linear_relu_linear(&m0, &m2, x.clone());
            let composed = reference::linear_relu_linear(&m0, &m2, x.clone());
            assert_eq!(ours.dims(), [a, b, c, cout]);
            assert!(rel_diff(ours.clone(), composed.clone()) < REL_TOL);
            let w = Tensor::<4>::random([a, b, c, cout], Distribution::Default, &device);
            let loss = |y: Tensor<4>| (y.clone() * w.clone() + y.powi_scalar(2)).sum();
            let (g_ours, g_ref) = (loss(ours).backward(), loss(composed).backward());
            let d = rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap());
            assert!(d < REL_TOL, "x grad: {d}");
            for (name, l) in [("m0", &m0), ("m2", &m2)] {
                let d = rel_diff(l.weight.grad(&g_ours).unwrap(), l.weight.grad(&g_ref).unwrap());
                assert!(d < SUM_TOL, "{name} weight grad: {d}");
                let bias = l.bias.as_ref().unwrap();
                let d = rel_diff(bias.grad(&g_ours).unwrap(), bias.grad(&g_ref).unwrap());
                assert!(d < SUM_TOL, "{name} bias grad: {d}");
            }
        }
    }

    #[test]
    fn a_constant_input_gets_no_gradient() {
        let device = Device::flex().autodiff();
        let m0 = LinearConfig::new(3, 5).init(&device);
        let m2 = LinearConfig::new(5, 4).init(&device);
        let x = Tensor::<3>::random([2, 7, 3], Distribution::Default, &device);
        let g = linear_relu_linear(&m0, &m2, x.clone()).sum().backward();
        let g_ref = reference::linear_relu_linear(&m0, &m2, x.clone()).sum().backward();
        assert!(x.grad(&g).is_none());
        let d = rel_diff(m0.weight.grad(&g).unwrap(), m0.weight.grad(&g_ref).unwrap());
        assert!(d < REL_TOL, "{d}");
    }
}
