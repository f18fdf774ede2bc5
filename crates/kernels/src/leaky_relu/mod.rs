//! LeakyReLU, with a cheaper backward under autodiff.
//!
//! - [`reference`]: `x + (1 − a)·relu(−x)` (any autodiff backend);
//! - `backward` (flex autodiff): its values in one host pass, one bit an element kept for a
//!   one-pass backward.

#[cfg(feature = "flex")]
mod backward;
pub mod reference;

use burn::prelude::*;

/// LeakyReLU with a backward that is cheaper under autodiff.
///
/// Without autodiff this is Burn's `leaky_relu`. With autodiff it is
/// [`reference::leaky_relu_composed`] (within an ulp of `a·x` for x < 0), on flex autodiff as
/// one host pass that keeps a bit an element for its backward instead of a tensor.
///
/// # Shapes
/// - `x`: any
/// - output: same as `x`
pub fn leaky_relu<const D: usize>(x: Tensor<D>, slope: f64) -> Tensor<D> {
    if !x.device().is_autodiff() {
        return burn::tensor::activation::leaky_relu(x, slope);
    }
    #[cfg(feature = "flex")]
    if crate::flex::is_flex_autodiff(&x.device()) {
        return backward::leaky_relu_train(&x, slope);
    }
    reference::leaky_relu_composed(x, slope)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tolerance;

    /// `x − (1 − a)·x` rounds twice for x < 0: two f32 ulps.
    const TWO_ULPS: f64 = 2.5e-7;

    /// Values and gradients of the flex kernel against the composition, bit for bit: random
    /// values with exact zeros of both signs, at a size of several work items and a tail
    /// (not a multiple of 64), the output used twice downstream. (An input with other
    /// consumers would sum its gradients in another order; the model's never has.)
    #[cfg(feature = "flex")]
    #[test]
    fn flex_kernel_equals_the_composition_bit_for_bit() {
        use burn::tensor::Distribution;
        let device = Device::flex().autodiff();
        let [a, b, c] = [3, 7, 3001];
        let x = Tensor::<3>::random([a, b, c], Distribution::Normal(0.0, 2.0), &device);
        let x = x
            .slice_assign([0..1, 0..1, 0..2], Tensor::<3>::from_floats([[[0.0, -0.0]]], &device))
            .detach()
            .require_grad();
        let w = Tensor::<3>::random([a, b, c], Distribution::Default, &device);
        let ours = backward::leaky_relu_train(&x, 0.2);
        let composed = reference::leaky_relu_composed(x.clone(), 0.2);
        let bits =
            |t: Tensor<3>| t.into_data().iter::<f32>().map(f32::to_bits).collect::<Vec<u32>>();
        assert_eq!(bits(ours.clone()), bits(composed.clone()), "values");
        let loss = |y: Tensor<3>| (y.clone() * w.clone() + y.powi_scalar(2)).sum();
        let (g_ours, g_comp) = (loss(ours).backward(), loss(composed).backward());
        assert_eq!(bits(x.grad(&g_ours).unwrap()), bits(x.grad(&g_comp).unwrap()), "gradients");
    }

    #[cfg(feature = "flex")]
    #[test]
    fn flex_autodiff_dispatches_to_the_kernel_and_passes_nan() {
        let device = Device::flex().autodiff();
        let x = Tensor::<1>::from_floats([f32::NAN, -1.0, 1.0], &device).require_grad();
        let y = leaky_relu(x.clone(), 0.2);
        let v = y.clone().into_data().try_to_vec::<f32>().unwrap();
        assert!(v[0].is_nan());
        let g = y.sum().backward();
        let gx = x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(&gx[1..], &[1.0 - 0.8f32, 1.0]);
    }

    #[test]
    fn matches_burn_leaky_relu_values_and_gradient() {
        let device = Device::flex().autodiff();
        let x = Tensor::<2>::from_floats([[-3.0, -0.5, 0.0], [0.25, 2.0, -1e-3]], &device)
            .require_grad();
        let ours = leaky_relu(x.clone(), 0.2);
        let reference = burn::tensor::activation::leaky_relu(x.clone(), 0.2);
        ours.clone()
            .into_data()
            .assert_approx_eq::<f32>(&reference.into_data(), Tolerance::rel_abs(TWO_ULPS, 0.0));
        let g = ours.sum().backward();
        let expected = TensorData::from([[0.2f32, 0.2, 1.0], [1.0, 1.0, 0.2]]);
        x.grad(&g)
            .unwrap()
            .into_data()
            .assert_approx_eq::<f32>(&expected, Tolerance::absolute(1e-7));
    }
}
