//! A point-side layer in training: kernel-1 `Conv1d` → training-mode batch norm → LeakyReLU
//! (`MiniPointNet`'s layers).
//!
//! - [`reference`]: the three ops composed, which keeps the convolution's output (the batch
//!   norm's input) for the backward: 80 MiB a layer at B = 8 over 40960 points;
//! - `host` + `backward` (flex autodiff): one op that keeps only its input (held by the
//!   previous layer's consumers anyway) and a bit an element, and computes the convolution
//!   again in the backward (one 64 × Cin GEMM per sample). The normalisation, LeakyReLU and
//!   their gradients are the `batch_norm_train` and `leaky_relu` kernels' arithmetic; the
//!   products are the `gemm` crate's, in another summation order than Burn's matmul.

#[cfg(feature = "flex")]
pub(crate) mod backward;
#[cfg(feature = "flex")]
pub(crate) mod host;
pub mod reference;

use burn::nn::conv::Conv1d;
use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;

/// `leaky_relu(batch_norm_train(conv(x), gamma, beta, epsilon), slope)` with the batch's
/// mean and biased variance (the running statistics are the layer's business).
///
/// # Panics
/// If the convolution is not pointwise (see [`crate::pointwise_conv1d`]).
///
/// # Shapes
/// - `x`: `[B, Cin, N]`; `gamma`, `beta`: `[Cout]`
/// - output: `[B, Cout, N]` (tracked); mean and biased variance `[Cout]` (untracked)
pub fn conv_bn_leaky(
    conv: &Conv1d,
    x: Tensor<3>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
    slope: f64,
) -> BatchNormTrainOutput<3> {
    #[cfg(feature = "flex")]
    if crate::target::Target::of(&x.device()) == crate::target::Target::FlexAutodiff
        && let Some(bias) = &conv.bias
    {
        let [cout, cin, k] = conv.weight.dims();
        if k == 1 && conv.stride == 1 && conv.dilation == 1 && conv.groups == 1 {
            let weight = conv.weight.val().reshape([cout * cin]);
            let params = [&weight, &bias.val(), &gamma, &beta];
            return host::conv_bn_leaky_train(&x, params, epsilon, slope);
        }
    }
    reference::conv_bn_leaky(conv, x, gamma, beta, epsilon, slope)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::nn::conv::Conv1dConfig;
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    /// The batch norm's input gradient sums two near-cancelling terms per element (as in
    /// `batch_norm_train`'s own test), after products summed in another order.
    const DX_TOL: f32 = 10.0 * REL_TOL;

    /// A sum that cancels exactly (the bias gradient) against one that does not: f32 rounding
    /// of ~10⁴ terms.
    const CANCELLED_TOL: f32 = 1e-4;

    /// Distinct sizes `[B, Cin, Cout, N]`: a ragged row block (Cout 21 = 16 + 5), N not a
    /// multiple of 64 and beyond one weight-gradient column block (4096).
    const SIZES: [[usize; 4]; 2] = [[2, 3, 5, 7], [3, 6, 21, 4133]];

    #[test]
    fn flex_kernel_matches_the_composition_values_statistics_and_gradients() {
        let device = Device::flex().autodiff();
        for [b, cin, cout, n] in SIZES {
            let conv = Conv1dConfig::new(cin, cout, 1).init(&device);
            let x = Tensor::<3>::random([b, cin, n], Distribution::Normal(0.5, 2.0), &device)
                .require_grad();
            let gamma = Tensor::<1>::random([cout], Distribution::Uniform(0.5, 1.5), &device)
                .require_grad();
            let beta = Tensor::<1>::random([cout], Distribution::Default, &device).require_grad();
            let run = |f: fn(&Conv1d, Tensor<3>, Tensor<1>, Tensor<1>, f64, f64) -> _| {
                f(&conv, x.clone(), gamma.clone(), beta.clone(), 1e-5, 0.2)
            };
            let (ours, composed): (BatchNormTrainOutput<3>, BatchNormTrainOutput<3>) =
                (run(conv_bn_leaky), run(reference::conv_bn_leaky));
            assert_eq!(ours.output.dims(), [b, cout, n]);
            assert!(rel_diff(ours.output.clone(), composed.output.clone()) < REL_TOL);
            assert!(rel_diff(ours.mean.clone(), composed.mean.clone().detach()) < REL_TOL);
            let var = rel_diff(ours.variance.clone(), composed.variance.clone().detach());
            assert!(var < REL_TOL);
            let w = Tensor::<3>::random([b, cout, n], Distribution::Default, &device);
            let loss = |y: Tensor<3>| (y.clone() * w.clone() + y.powi_scalar(2)).sum();
            let (g_ours, g_ref) = (loss(ours.output).backward(), loss(composed.output).backward());
            let d = rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap());
            assert!(d < DX_TOL, "x grad {n}: {d}");
            let grads = [
                ("weight", conv.weight.grad(&g_ours).unwrap(), conv.weight.grad(&g_ref).unwrap()),
                (
                    "gamma",
                    gamma.grad(&g_ours).unwrap().unsqueeze(),
                    gamma.grad(&g_ref).unwrap().unsqueeze(),
                ),
                (
                    "beta",
                    beta.grad(&g_ours).unwrap().unsqueeze(),
                    beta.grad(&g_ref).unwrap().unsqueeze(),
                ),
            ];
            for (name, ours, theirs) in grads {
                let d = rel_diff(ours, theirs);
                assert!(d < DX_TOL, "{name} grad {n}: {d}");
            }
            // a bias before a batch norm has gradient 0 (the norm removes the mean): both
            // are rounding noise, small against the gradients that do not cancel
            let bias = conv.bias.as_ref().unwrap();
            let max = |t: Tensor<1>| t.abs().max().into_scalar::<f32>();
            let scale = max(beta.grad(&g_ref).unwrap());
            for g in [&g_ours, &g_ref] {
                let noise = max(bias.grad(g).unwrap()) / scale;
                assert!(noise < CANCELLED_TOL, "bias grad {n}: {noise}");
            }
        }
    }

    #[test]
    fn a_constant_input_gets_no_gradient_and_the_parameters_do() {
        let device = Device::flex().autodiff();
        let conv = Conv1dConfig::new(3, 4, 1).init(&device);
        let x = Tensor::<3>::random([2, 3, 9], Distribution::Default, &device);
        let (gamma, beta) = (Tensor::<1>::ones([4], &device), Tensor::<1>::zeros([4], &device));
        let y = conv_bn_leaky(&conv, x.clone(), gamma, beta, 1e-5, 0.2).output;
        let g = y.powi_scalar(2).sum().backward();
        assert!(x.grad(&g).is_none());
        let reference = reference::conv_bn_leaky(
            &conv,
            x,
            Tensor::<1>::ones([4], &device),
            Tensor::<1>::zeros([4], &device),
            1e-5,
            0.2,
        );
        let g_ref = reference.output.powi_scalar(2).sum().backward();
        let d = rel_diff(conv.weight.grad(&g).unwrap(), conv.weight.grad(&g_ref).unwrap());
        assert!(d < DX_TOL, "{d}");
    }
}
