//! Two bias-free projections of one pointwise convolution's output (the attentive
//! aggregation's keys and values, `w_ks(fc1_0(f))` and `w_vs(fc1_0(f))`).
//!
//! - [`reference`]: the composition, which keeps the shared `fc1_0(f)` for both projections'
//!   weight gradients: 80 MiB a call at B = 8 over 40960 points;
//! - flex autodiff: each projection folded into the first convolution,
//!   `(W_k·W_1)·f + W_k·b_1`, a 64 × 64 product of the weights formed per call, so the two
//!   products read `f` (kept anyway by its other consumers) and nothing new is kept; one
//!   GEMM over the points fewer. The same map in another association order: values within
//!   f32 rounding of the composition's. Inference keeps the composition (its outputs are the
//!   released model's to the last digits).

pub mod reference;

use burn::nn::conv::Conv1d;
use burn::prelude::*;

/// `[w_a(first(x)), w_b(first(x))]` for pointwise `first` (with a bias) and bias-free `w_a`,
/// `w_b`.
///
/// # Panics
/// If a convolution is not pointwise (see [`crate::pointwise_conv1d`]).
///
/// # Shapes
/// - `x`: `[B, Cin, N]`
/// - outputs: `[B, Ca, N]`, `[B, Cb, N]`
pub fn folded_projections(
    first: &Conv1d,
    [w_a, w_b]: [&Conv1d; 2],
    x: Tensor<3>,
) -> [Tensor<3>; 2] {
    if crate::target::Target::of(&x.device()) == crate::target::Target::FlexAutodiff
        && let Some(b1) = &first.bias
        && w_a.bias.is_none()
        && w_b.bias.is_none()
    {
        let matrix = |c: &Conv1d| {
            let [o, i, k] = c.weight.dims();
            assert_eq!(k, 1, "folded_projections: kernel {k} (need 1)");
            c.weight.val().reshape([o, i])
        };
        let w1 = matrix(first);
        let b1 = b1.val().unsqueeze_dim::<2>(1); // [H, 1]
        let fold = |w: &Conv1d| {
            let w = matrix(w);
            let [o, _] = w.dims();
            let weight = w.clone().matmul(w1.clone()).unsqueeze_dim::<3>(0); // [1, O, Cin]
            let bias = w.matmul(b1.clone()).reshape([1, o, 1]);
            weight.matmul(x.clone()) + bias
        };
        return [fold(w_a), fold(w_b)];
    }
    reference::folded_projections(first, [w_a, w_b], x)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::nn::conv::Conv1dConfig;
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    /// The folded products sum in another association order.
    const FOLD_TOL: f32 = 1e-4;

    #[test]
    fn folded_equals_the_composition_values_and_gradients() {
        let device = Device::flex().autodiff();
        let [b, cin, h, ca, cb, n] = [2, 5, 6, 7, 3, 11];
        let first = Conv1dConfig::new(cin, h, 1).init(&device);
        let w_a = Conv1dConfig::new(h, ca, 1).with_bias(false).init(&device);
        let w_b = Conv1dConfig::new(h, cb, 1).with_bias(false).init(&device);
        let x = Tensor::<3>::random([b, cin, n], Distribution::Default, &device).require_grad();
        let ours = folded_projections(&first, [&w_a, &w_b], x.clone());
        let composed = reference::folded_projections(&first, [&w_a, &w_b], x.clone());
        assert_eq!([ours[0].dims(), ours[1].dims()], [[b, ca, n], [b, cb, n]]);
        let loss = |[a, c]: [Tensor<3>; 2]| (a.clone() * a).sum() + c.sum();
        for (o, r) in ours.iter().zip(&composed) {
            assert!(rel_diff(o.clone(), r.clone()) < REL_TOL);
        }
        let (g_ours, g_ref) = (loss(ours).backward(), loss(composed).backward());
        let d = rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap());
        assert!(d < FOLD_TOL, "x grad: {d}");
        for (name, c) in [("first", &first), ("a", &w_a), ("b", &w_b)] {
            let d = rel_diff(c.weight.grad(&g_ours).unwrap(), c.weight.grad(&g_ref).unwrap());
            assert!(d < FOLD_TOL, "{name} weight grad: {d}");
        }
        let bias = first.bias.as_ref().unwrap();
        let d = rel_diff(bias.grad(&g_ours).unwrap(), bias.grad(&g_ref).unwrap());
        assert!(d < FOLD_TOL, "bias grad: {d}");
    }
}
