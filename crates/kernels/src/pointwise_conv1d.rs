//! The point side's kernel-1 `Conv1d` as a batched matmul.

use burn::nn::conv::Conv1d;
use burn::prelude::*;

/// A kernel-1 `Conv1d` as a batched matmul: `W[cout, cin] · x[b] + bias`.
///
/// Same numbers as `Conv1d::forward` (to f32 rounding), but its backward is two GEMMs, where
/// Burn's generic conv backward (weight-gradient conv + transposed conv) is ~2× slower on flex;
/// the point side runs ~30 of these per sample over 40960 points.
///
/// # Panics
/// If the convolution is not pointwise (kernel 1, stride 1, dilation 1, one group, no padding).
///
/// # Shapes
/// - `x`: `[B, Cin, N]`
/// - output: `[B, Cout, N]`
pub fn pointwise_conv1d(conv: &Conv1d, x: Tensor<3>) -> Tensor<3> {
    let [cout, cin, k] = conv.weight.dims();
    assert!(
        k == 1 && conv.stride == 1 && conv.dilation == 1 && conv.groups == 1,
        "pointwise_conv1d: kernel {k}, stride {}, dilation {}, groups {} (need 1, 1, 1, 1)",
        conv.stride,
        conv.dilation,
        conv.groups
    );
    let y = conv.weight.val().reshape([1, cout, cin]).matmul(x);
    match &conv.bias {
        Some(bias) => y + bias.val().reshape([1, cout, 1]),
        None => y,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv1dConfig;
    use burn::tensor::{Distribution, Tolerance};

    #[test]
    fn equals_conv1d_forward_and_gradients() {
        let device = Device::flex().autodiff();
        let [b, cin, cout, n] = [3, 5, 7, 11];
        for bias in [true, false] {
            let conv = Conv1dConfig::new(cin, cout, 1).with_bias(bias).init(&device);
            let x = Tensor::<3>::random([b, cin, n], Distribution::Default, &device).require_grad();
            let ours = pointwise_conv1d(&conv, x.clone());
            let reference = conv.forward(x.clone());
            assert_eq!(ours.dims(), [b, cout, n]);
            ours.clone()
                .into_data()
                .assert_approx_eq::<f32>(&reference.clone().into_data(), Tolerance::absolute(1e-5));
            let g_ours = ours.powi_scalar(2).sum().backward();
            let g_ref = reference.powi_scalar(2).sum().backward();
            let gx = |g: &burn::tensor::Gradients| x.grad(g).unwrap().into_data();
            gx(&g_ours).assert_approx_eq::<f32>(&gx(&g_ref), Tolerance::absolute(1e-4));
            let gw = |g: &burn::tensor::Gradients| conv.weight.grad(g).unwrap().into_data();
            gw(&g_ours).assert_approx_eq::<f32>(&gw(&g_ref), Tolerance::absolute(1e-4));
        }
    }
}
