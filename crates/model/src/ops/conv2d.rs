#[cfg(feature = "flex")]
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::prelude::*;

/// `conv.forward(x)`, with the faster weight gradient of
/// [`flex_autodiff::conv2d`](super::flex_autodiff::conv2d) when training on flex (ungrouped,
/// undilated, explicit padding, with bias: every convolution of the reference's image side).
///
/// # Shapes
/// - `x`: `[B, Cin, H, W]`
/// - output: `[B, Cout, Ho, Wo]`
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if let (Some(bias), PaddingConfig2d::Explicit(top, left, bottom, right)) =
        (&conv.bias, &conv.padding)
    {
        let options = burn::tensor::ops::ConvOptions::new_with_padding(
            conv.stride,
            [(*top, *bottom), (*left, *right)],
            conv.dilation,
            conv.groups,
        );
        if let Some(y) = super::flex_autodiff::conv2d(&x, &conv.weight.val(), &bias.val(), &options)
        {
            return y;
        }
    }
    conv.forward(x)
}
