//! LeakyReLU, with a cheaper backward under autodiff.

use burn::prelude::*;
use burn::tensor::activation::relu;

/// LeakyReLU with a backward that is ~2× cheaper under autodiff on flex.
///
/// Without autodiff this is Burn's `leaky_relu`. With autodiff it is `x + (1 − a)·relu(−x)`:
/// exact for x ≥ 0, within an ulp for x < 0, and differentiated through `relu`'s dedicated
/// backward instead of `mask_where`'s two masked copies.
///
/// # Shapes
/// - `x`: any
/// - output: same as `x`
pub fn leaky_relu<const D: usize>(x: Tensor<D>, slope: f64) -> Tensor<D> {
    if !x.device().is_autodiff() {
        return burn::tensor::activation::leaky_relu(x, slope);
    }
    x.clone() + relu(x.neg()).mul_scalar(1.0 - slope)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tolerance;

    /// `x − (1 − a)·x` rounds twice for x < 0: two f32 ulps.
    const TWO_ULPS: f64 = 2.5e-7;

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
