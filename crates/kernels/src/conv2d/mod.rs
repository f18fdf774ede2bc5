//! The image side's 2-D convolutions.
//!
//! - reference: Burn's `Conv2d::forward` and its autodiff;
//! - `backward` + `im2col` (flex autodiff): the same forward and input gradient, the weight
//!   gradient as im2col × GEMM per sample. Ungrouped, undilated convolutions with explicit
//!   padding and a bias: every convolution of the reference's image side.

#[cfg(feature = "flex")]
mod backward;
#[cfg(feature = "flex")]
mod im2col;

use burn::nn::conv::Conv2d;
use burn::prelude::*;

/// `conv.forward(x)`, with the faster weight gradient when training on flex.
///
/// # Shapes
/// - `x`: `[B, Cin, H, W]`
/// - output: `[B, Cout, Ho, Wo]`
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if crate::target::Target::of(&x.device()) == crate::target::Target::FlexAutodiff
        && let (Some(bias), nn::PaddingConfig2d::Explicit(top, left, bottom, right)) =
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

    #[test]
    fn flex_kernel_matches_the_reference_values_and_gradients() {
        let device = Device::flex().autodiff();
        // distinct sizes; an asymmetric kernel and padding cover the index order
        let [b, cin, cout, h, w] = [2, 3, 5, 7, 11];
        let cases = [
            ([3, 3], [1, 1], [1, 1]),
            ([3, 5], [1, 2], [1, 1]),
            ([1, 3], [0, 0], [1, 1]),
            ([1, 1], [0, 0], [1, 1]),
            ([3, 3], [1, 1], [2, 2]),
            ([3, 3], [0, 1], [2, 3]),
        ];
        for (kernel, pad, stride) in cases {
            let conv = Conv2dConfig::new([cin, cout], kernel)
                .with_stride(stride)
                .with_padding(PaddingConfig2d::Explicit(pad[0], pad[1], pad[0], pad[1]))
                .init(&device);
            let x =
                Tensor::<4>::random([b, cin, h, w], Distribution::Default, &device).require_grad();
            let options = burn::tensor::ops::ConvOptions::new(stride, pad, [1, 1], 1);
            let bias = conv.bias.as_ref().unwrap().val();
            let ours = backward::conv2d(&x, &conv.weight.val(), &bias, &options).expect("kernel");
            let dispatched = conv2d(&conv, x.clone());
            let reference = conv.forward(x.clone());
            assert_eq!(ours.dims(), reference.dims());
            assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL);
            assert!(rel_diff(dispatched, reference.clone()) < REL_TOL);
            let weights = Tensor::<4>::random(ours.dims(), Distribution::Default, &device);
            let g_ours = (ours * weights.clone()).sum().backward();
            let g_ref = (reference * weights).sum().backward();
            let gx = |g: &burn::tensor::Gradients| x.grad(g).unwrap();
            assert!(rel_diff(gx(&g_ours), gx(&g_ref)) < REL_TOL, "x grad {kernel:?} {stride:?}");
            let gw = |g: &burn::tensor::Gradients| conv.weight.grad(g).unwrap();
            assert!(
                rel_diff(gw(&g_ours), gw(&g_ref)) < REL_TOL,
                "weight grad {kernel:?} {stride:?}"
            );
            let gb = |g: &burn::tensor::Gradients| conv.bias.as_ref().unwrap().grad(g).unwrap();
            assert!(rel_diff(gb(&g_ours), gb(&g_ref)) < REL_TOL, "bias grad {kernel:?} {stride:?}");
        }
    }

    #[test]
    fn the_kernel_declines_dilation() {
        let device = Device::flex().autodiff();
        let x = Tensor::<4>::zeros([1, 2, 5, 6], &device);
        let w = Tensor::<4>::zeros([3, 2, 3, 3], &device);
        let bias = Tensor::<1>::zeros([3], &device);
        let dilated = burn::tensor::ops::ConvOptions::new([1, 1], [1, 1], [2, 2], 1);
        assert!(backward::conv2d(&x, &w, &bias, &dilated).is_none());
    }
}
