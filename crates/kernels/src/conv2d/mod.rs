//! The image side's 2-D convolutions.
//!
//! - reference: Burn's `Conv2d::forward` and its autodiff;
//! - `host` (flex, with or without autodiff): the forward, input gradient and weight gradient
//!   as tiles of im2col rows and one GEMM each, in the layouts the GEMM runs fastest
//!   (`host.rs`); `backward` wraps it as an autodiff op. Ungrouped, undilated convolutions
//!   with explicit padding and a bias: every convolution of the reference's image side.

#[cfg(feature = "flex")]
mod backward;
#[cfg(feature = "flex")]
mod host;

use burn::nn::conv::Conv2d;
use burn::prelude::*;

/// `conv.forward(x)`, on the host kernel when on flex.
///
/// # Shapes
/// - `x`: `[B, Cin, H, W]`
/// - output: `[B, Cout, Ho, Wo]`
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if let (Some(bias), nn::PaddingConfig2d::Explicit(top, left, bottom, right)) =
        (&conv.bias, &conv.padding)
    {
        let options = burn::tensor::ops::ConvOptions::new_with_padding(
            conv.stride,
            [(*top, *bottom), (*left, *right)],
            conv.dilation,
            conv.groups,
        );
        if let Some(y) = backward::conv2d(&x, &conv.weight.val(), &bias.val(), &options) {
            return y;
        }
    }
    conv.forward(x)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    /// Kernel, padding (top, left, bottom, right) and stride of each case; an asymmetric
    /// kernel, padding and stride cover the index order.
    const CASES: [([usize; 2], [usize; 4], [usize; 2]); 7] = [
        ([3, 3], [1, 1, 1, 1], [1, 1]),
        ([3, 5], [1, 2, 1, 2], [1, 1]),
        ([1, 3], [0, 0, 0, 0], [1, 1]),
        ([1, 1], [0, 0, 0, 0], [1, 1]),
        ([3, 3], [1, 1, 1, 1], [2, 2]),
        ([3, 3], [0, 1, 0, 1], [2, 3]),
        ([3, 3], [2, 0, 1, 1], [1, 2]),
    ];

    /// Distinct sizes `[B, Cin, Cout, H, W]`: one tile, and several tiles of whole output rows
    /// (150 × 131 is 19650 output pixels at stride 1, 4 tiles; 2 at stride 2).
    const SIZES: [[usize; 5]; 2] = [[2, 3, 5, 7, 11], [2, 4, 3, 150, 131]];

    /// The weight and bias gradients at the larger size sum ~39 k positive f32 terms (every
    /// pixel of both samples), in tiles here and in one pass in Burn: rounding alone reaches
    /// ~1e-5 relative there.
    const LONG_SUM_TOL: f32 = 1e-4;

    fn conv(
        cin: usize,
        cout: usize,
        (kernel, pad, stride): ([usize; 2], [usize; 4], [usize; 2]),
        device: &Device,
    ) -> Conv2d {
        Conv2dConfig::new([cin, cout], kernel)
            .with_stride(stride)
            .with_padding(PaddingConfig2d::Explicit(pad[0], pad[1], pad[2], pad[3]))
            .init(device)
    }

    #[test]
    fn flex_kernel_matches_the_reference_values_and_gradients() {
        let device = Device::flex().autodiff();
        for [b, cin, cout, h, w] in SIZES {
            for case in CASES {
                let conv = conv(cin, cout, case, &device);
                let x = Tensor::<4>::random([b, cin, h, w], Distribution::Default, &device)
                    .require_grad();
                let ours = conv2d(&conv, x.clone());
                let reference = conv.forward(x.clone());
                assert_eq!(ours.dims(), reference.dims());
                assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL, "{case:?}");
                let weights = Tensor::<4>::random(ours.dims(), Distribution::Default, &device);
                let g_ours = (ours * weights.clone()).sum().backward();
                let g_ref = (reference * weights).sum().backward();
                let gx = |g: &burn::tensor::Gradients| x.grad(g).unwrap();
                let d = rel_diff(gx(&g_ours), gx(&g_ref));
                assert!(d < REL_TOL, "x grad {case:?} {h}x{w}: {d}");
                let sum_tol = if h * w > 1000 { LONG_SUM_TOL } else { REL_TOL };
                let gw = |g: &burn::tensor::Gradients| conv.weight.grad(g).unwrap();
                let d = rel_diff(gw(&g_ours), gw(&g_ref));
                assert!(d < sum_tol, "weight grad {case:?} {h}x{w}: {d}");
                let gb = |g: &burn::tensor::Gradients| conv.bias.as_ref().unwrap().grad(g).unwrap();
                assert!(rel_diff(gb(&g_ours), gb(&g_ref)) < sum_tol, "bias grad {case:?}");
            }
        }
    }

    #[test]
    fn only_the_weight_gradient_when_the_input_is_constant() {
        // the first convolution of the image side: its input (the image) needs no gradient
        let device = Device::flex().autodiff();
        let conv = conv(3, 4, CASES[0], &device);
        let x = Tensor::<4>::random([2, 3, 9, 13], Distribution::Default, &device);
        let g_ours = conv2d(&conv, x.clone()).sum().backward();
        let g_ref = conv.forward(x.clone()).sum().backward();
        assert!(x.grad(&g_ours).is_none());
        let gw = |g: &burn::tensor::Gradients| conv.weight.grad(g).unwrap();
        assert!(rel_diff(gw(&g_ours), gw(&g_ref)) < REL_TOL);
    }

    #[test]
    fn a_trainable_layer_on_a_frozen_input() {
        // the fine stage's fusion convolutions: weights on the autodiff device, the frozen
        // coarse network's features on the plain one
        let device = Device::flex().autodiff();
        let conv = conv(3, 4, CASES[0], &device);
        let x = Tensor::<4>::random([2, 3, 9, 13], Distribution::Default, &Device::flex());
        let ours = conv2d(&conv, x.clone());
        let reference = conv.forward(x);
        assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL);
        let gw = |g: &burn::tensor::Gradients| conv.weight.grad(g).unwrap();
        let (g_ours, g_ref) = (ours.sum().backward(), reference.sum().backward());
        assert!(rel_diff(gw(&g_ours), gw(&g_ref)) < REL_TOL);
    }

    #[test]
    fn host_inference_matches_the_reference() {
        let device = Device::flex();
        for [b, cin, cout, h, w] in SIZES {
            for case in CASES {
                let conv = conv(cin, cout, case, &device);
                let x = Tensor::<4>::random([b, cin, h, w], Distribution::Default, &device);
                let (ours, reference) = (conv2d(&conv, x.clone()), conv.forward(x));
                assert_eq!(ours.dims(), reference.dims());
                assert!(rel_diff(ours, reference) < REL_TOL, "{case:?} {h}x{w}");
            }
        }
    }

    #[test]
    fn the_kernel_declines_dilation_and_kernels_larger_than_the_input() {
        let device = Device::flex().autodiff();
        let x = Tensor::<4>::zeros([1, 2, 5, 6], &device);
        let w = Tensor::<4>::zeros([3, 2, 3, 3], &device);
        let bias = Tensor::<1>::zeros([3], &device);
        let dilated = burn::tensor::ops::ConvOptions::new([1, 1], [1, 1], [2, 2], 1);
        assert!(backward::conv2d(&x, &w, &bias, &dilated).is_none());
        // a 7×7 kernel on a 5×6 input padded by 0: no output pixel at all
        let (big, none) = (
            Tensor::<4>::zeros([3, 2, 7, 7], &device),
            burn::tensor::ops::ConvOptions::new([1, 1], [0, 0], [1, 1], 1),
        );
        assert!(backward::conv2d(&x, &big, &bias, &none).is_none());
        let plain = Device::flex();
        let (x, big, bias) = (
            Tensor::<4>::zeros([1, 2, 5, 6], &plain),
            Tensor::<4>::zeros([3, 2, 7, 7], &plain),
            Tensor::<1>::zeros([3], &plain),
        );
        assert!(backward::conv2d(&x, &big, &bias, &none).is_none());
    }
}
