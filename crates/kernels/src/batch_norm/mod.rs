//! Training-mode batch normalisation (the normalised output and the batch statistics; the
//! running statistics are the layer's business).
//!
//! - [`reference`]: Burn's `batch_norm_train`, which differentiates through swapped and
//!   reshaped copies and ~15 full-size passes;
//! - `host` + `backward` (flex autodiff): two host passes forward and two backward, f64 sums.

#[cfg(feature = "flex")]
mod backward;
#[cfg(feature = "flex")]
pub(crate) mod host;
pub mod reference;

use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;

/// Normalises `x` over every dim but 1 with the batch's mean and biased variance, then scales
/// by `gamma` and shifts by `beta`.
///
/// # Shapes
/// - `x`: `[B, C, ...]`, `gamma`, `beta`: `[C]`
/// - output: like `x` (tracked); mean and biased variance `[C]` (untracked)
pub fn batch_norm_train<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
) -> BatchNormTrainOutput<D> {
    #[cfg(feature = "flex")]
    if crate::target::Target::of(&x.device()) == crate::target::Target::FlexAutodiff
        && let Some(out) = host::batch_norm_train(&x, &gamma, &beta, epsilon)
    {
        return out;
    }
    reference::batch_norm_train(x, gamma, beta, epsilon)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    #[test]
    fn host_matches_the_reference_values_statistics_and_gradients() {
        let device = Device::flex().autodiff();
        let [b, c, h, w] = [3, 4, 5, 6];
        let x = Tensor::<4>::random([b, c, h, w], Distribution::Normal(2.0, 3.0), &device)
            .require_grad();
        let gamma = Tensor::<1>::random([c], Distribution::Default, &device).require_grad();
        let beta = Tensor::<1>::random([c], Distribution::Default, &device).require_grad();
        let ours = batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5);
        let reference = reference::batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5);
        assert!(rel_diff(ours.output.clone(), reference.output.clone()) < REL_TOL);
        assert!(rel_diff(ours.mean.clone(), reference.mean.clone().detach()) < REL_TOL);
        assert!(rel_diff(ours.variance.clone(), reference.variance.clone().detach()) < REL_TOL);
        let weights = Tensor::<4>::random([b, c, h, w], Distribution::Default, &device);
        let g_ours = (ours.output * weights.clone()).sum().backward();
        let g_ref = (reference.output * weights).sum().backward();
        // dx sums two near-cancelling terms per element
        assert!(rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap()) < 10.0 * REL_TOL);
        assert!(rel_diff(gamma.grad(&g_ours).unwrap(), gamma.grad(&g_ref).unwrap()) < REL_TOL);
        assert!(rel_diff(beta.grad(&g_ours).unwrap(), beta.grad(&g_ref).unwrap()) < REL_TOL);
    }

    #[test]
    fn a_rank_3_input_and_a_non_contiguous_one() {
        let device = Device::flex().autodiff();
        let [b, c, n] = [2, 3, 7];
        let x = Tensor::<3>::random([b, n, c], Distribution::Default, &device)
            .require_grad()
            .swap_dims(1, 2); // [B, C, N], strided
        let gamma = Tensor::<1>::ones([c], &device);
        let beta = Tensor::<1>::zeros([c], &device);
        let ours = batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5);
        let reference = reference::batch_norm_train(x, gamma, beta, 1e-5);
        assert_eq!(ours.output.dims(), [b, c, n]);
        assert!(rel_diff(ours.output, reference.output) < REL_TOL);
    }
}
