//! Two kernel-1 `Conv1d`s with a ReLU between (the attentive aggregation's `fc_delta` and
//! `fc_gamma`).
//!
//! - [`reference`]: the composition, whose second convolution keeps the hidden activation
//!   for its weight gradient: 80 MiB a call at B = 8 over 40960 points;
//! - `host` (flex autodiff): one op that keeps only its input (3 channels for `fc_delta`;
//!   for `fc_gamma` the tensor the composition's first convolution keeps too) and computes
//!   the hidden activation again in the backward, one sample at a time. The products are the
//!   `gemm` crate's, in another summation order than Burn's matmul; the ReLU and its gradient
//!   are flex's (NaN passed).

#[cfg(feature = "flex")]
mod host;
pub mod reference;

use burn::nn::conv::Conv1d;
use burn::prelude::*;

/// `pointwise_conv1d(m2, relu(pointwise_conv1d(m0, x)))`.
///
/// # Panics
/// If a convolution is not pointwise (see [`crate::pointwise_conv1d`]).
///
/// # Shapes
/// - `x`: `[B, Cin, N]`
/// - output: `[B, Cout, N]`
pub fn conv_relu_conv(m0: &Conv1d, m2: &Conv1d, x: Tensor<3>) -> Tensor<3> {
    #[cfg(feature = "flex")]
    if crate::target::Target::of(&x.device()) == crate::target::Target::FlexAutodiff
        && let (Some(b0), Some(b2)) = (&m0.bias, &m2.bias)
        && [m0, m2]
            .iter()
            .all(|c| c.weight.dims()[2] == 1 && c.stride == 1 && c.dilation == 1 && c.groups == 1)
    {
        let flat = |c: &Conv1d| {
            let [o, i, _] = c.weight.dims();
            c.weight.val().reshape([o * i])
        };
        let params = [&flat(m0), &b0.val(), &flat(m2), &b2.val()];
        return host::conv_relu_conv_train(&x, params);
    }
    reference::conv_relu_conv(m0, m2, x)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::nn::conv::Conv1dConfig;
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    /// Weight gradients sum every position's product (~10⁴ terms) in another order.
    const SUM_TOL: f32 = 1e-4;

    /// Distinct sizes `[B, Cin, H, Cout, N]`: 3 input channels as `fc_delta`, a ragged row
    /// block (21 = 16 + 5), N beyond one weight-gradient column block (4096), not a multiple
    /// of 64.
    const SIZES: [[usize; 5]; 2] = [[2, 3, 5, 7, 11], [3, 6, 21, 4, 4133]];

    #[test]
    fn flex_kernel_matches_the_composition_values_and_gradients() {
        let device = Device::flex().autodiff();
        for [b, cin, h, cout, n] in SIZES {
            let m0 = Conv1dConfig::new(cin, h, 1).init(&device);
            let m2 = Conv1dConfig::new(h, cout, 1).init(&device);
            let x = Tensor::<3>::random([b, cin, n], Distribution::Normal(0.0, 2.0), &device)
                .require_grad();
            let ours = conv_relu_conv(&m0, &m2, x.clone());
            let composed = reference::conv_relu_conv(&m0, &m2, x.clone());
            assert_eq!(ours.dims(), [b, cout, n]);
            assert!(rel_diff(ours.clone(), composed.clone()) < REL_TOL);
            let w = Tensor::<3>::random([b, cout, n], Distribution::Default, &device);
            let loss = |y: Tensor<3>| (y.clone() * w.clone() + y.powi_scalar(2)).sum();
            let (g_ours, g_ref) = (loss(ours).backward(), loss(composed).backward());
            let d = rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap());
            assert!(d < REL_TOL, "x grad {n}: {d}");
            for (name, c) in [("m0", &m0), ("m2", &m2)] {
                let d = rel_diff(c.weight.grad(&g_ours).unwrap(), c.weight.grad(&g_ref).unwrap());
                assert!(d < SUM_TOL, "{name} weight grad {n}: {d}");
                let bias = c.bias.as_ref().unwrap();
                let d = rel_diff(bias.grad(&g_ours).unwrap(), bias.grad(&g_ref).unwrap());
                assert!(d < SUM_TOL, "{name} bias grad {n}: {d}");
            }
        }
    }

    #[test]
    fn a_constant_input_gets_no_gradient() {
        let device = Device::flex().autodiff();
        let m0 = Conv1dConfig::new(3, 5, 1).init(&device);
        let m2 = Conv1dConfig::new(5, 4, 1).init(&device);
        let x = Tensor::<3>::random([2, 3, 9], Distribution::Default, &device);
        let g = conv_relu_conv(&m0, &m2, x.clone()).sum().backward();
        let g_ref = reference::conv_relu_conv(&m0, &m2, x.clone()).sum().backward();
        assert!(x.grad(&g).is_none());
        let d = rel_diff(m0.weight.grad(&g).unwrap(), m0.weight.grad(&g_ref).unwrap());
        assert!(d < REL_TOL, "{d}");
    }
}
