//! ReLU whose backward keeps its output, not its input.
//!
//! - reference: Burn's `relu`, whose autodiff keeps the input for the backward;
//! - `backward` (flex autodiff): the same values, the output kept instead. flex's
//!   `relu_backward` passes the gradient where its argument is positive or NaN, and `relu`
//!   maps exactly those inputs to positive or NaN outputs, so the gradient is bit for bit the
//!   same. Every ReLU of the model feeds a linear layer, which keeps its input (this output)
//!   anyway: the pre-activation tensor is freed at once instead of living to the backward.

#[cfg(feature = "flex")]
mod backward;

use burn::prelude::*;

/// `relu(x)`, keeping its output for the backward on flex autodiff.
///
/// # Shapes
/// - `x`: any
/// - output: same as `x`
pub fn relu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "flex")]
    if crate::flex::is_flex_autodiff(&x.device()) {
        return backward::relu_train(x);
    }
    burn::tensor::activation::relu(x)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    fn bits<const D: usize>(t: Tensor<D>) -> Vec<u32> {
        t.into_data().iter::<f32>().map(f32::to_bits).collect()
    }

    /// Values and gradients bit for bit against Burn's `relu`: exact zeros of both signs and
    /// NaN in the input, the output used twice downstream, distinct sizes.
    #[test]
    fn flex_kernel_equals_burn_relu_bit_for_bit() {
        let device = Device::flex().autodiff();
        let [a, b, c] = [3, 5, 7];
        let x = Tensor::<3>::random([a, b, c], Distribution::Normal(0.0, 1.0), &device);
        let special = Tensor::<3>::from_floats([[[0.0, -0.0, f32::NAN]]], &device);
        let x = x.slice_assign([0..1, 0..1, 0..3], special).detach().require_grad();
        let w = Tensor::<3>::random([a, b, c], Distribution::Default, &device);
        let ours = relu(x.clone());
        let reference = burn::tensor::activation::relu(x.clone());
        assert_eq!(bits(ours.clone()), bits(reference.clone()), "values");
        let loss = |y: Tensor<3>| {
            (y.clone() * w.clone()).sum() + y.clone().matmul(y.swap_dims(1, 2)).sum()
        };
        let (g_ours, g_ref) = (loss(ours).backward(), loss(reference).backward());
        assert_eq!(bits(x.grad(&g_ours).unwrap()), bits(x.grad(&g_ref).unwrap()), "gradients");
    }

    #[test]
    fn untracked_input_gives_no_gradient() {
        let device = Device::flex().autodiff();
        let x = Tensor::<2>::from_floats([[-1.0, 2.0]], &device);
        let w = Tensor::<2>::from_floats([[3.0, 4.0]], &device).require_grad();
        let g = (relu(x.clone()) * w.clone()).sum().backward();
        assert!(x.grad(&g).is_none());
        let gw = w.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(gw, [0.0, 2.0]);
    }
}
