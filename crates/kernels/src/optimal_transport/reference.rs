//! The definition (SuperGlue's `log_optimal_transport`, reference `utils/OptimalTransport.py`;
//! the paper's Sinkhorn step): log-domain iterations on tensors, differentiable.

use burn::prelude::*;

/// Numerically stable `log(sum(exp(x)))` along `dim`, keeping `dim` with size 1.
///
/// The max is detached: the result is exact for any shift, so its gradient does not depend on
/// it. Rows must contain at least one finite value (a row of only `-inf` gives NaN); the fine
/// stage masks with a large finite negative (−1e6) exactly as the reference does.
///
/// # Shapes
/// - `x`: `[..., n, ...]`
/// - output: `[..., 1, ...]`
pub fn logsumexp<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let max = x.clone().max_dim(dim).detach();
    (x - max.clone()).exp().sum_dim(dim).log() + max
}

/// `iters` log-domain Sinkhorn iterations, each a row update then a **column** update (so the
/// columns of the result sum exactly to their marginals).
///
/// `u_i = log μ_i − LSE_j(Z_ij + v_j)`, `v_j = log ν_j − LSE_i(Z_ij + u_i)`; returns
/// `Z + u_i + v_j`.
///
/// # Shapes
/// - `z`: `[B, m, n]`
/// - `log_mu`: `[B, m]`, `log_nu`: `[B, n]`
/// - output: `[B, m, n]`
pub fn log_sinkhorn_iterations(
    z: Tensor<3>,
    log_mu: Tensor<2>,
    log_nu: Tensor<2>,
    iters: usize,
) -> Tensor<3> {
    let log_mu = log_mu.unsqueeze_dim::<3>(2); // [B, m, 1]
    let log_nu = log_nu.unsqueeze_dim::<3>(1); // [B, 1, n]
    let mut u = log_mu.zeros_like();
    let mut v = log_nu.zeros_like();
    for _ in 0..iters {
        u = log_mu.clone() - logsumexp(z.clone() + v, 2);
        v = log_nu.clone() - logsumexp(z.clone() + u.clone(), 1);
    }
    z + u + v
}

/// The differentiable log-domain version of [`super::log_optimal_transport`]: augments the
/// scores with a dustbin row and column filled with the one slack score `alpha`, runs
/// [`log_sinkhorn_iterations`] with marginals `[1/(m+n)]·m ++ [n/(m+n)]` (rows) and
/// `[1/(m+n)]·n ++ [m/(m+n)]` (columns), and returns `log((m+n)·P)`.
///
/// # Shapes
/// - `scores`: `[B, m, n]`, `alpha`: `[1]`
/// - output: `[B, m + 1, n + 1]`
pub fn log_optimal_transport_tensor(
    scores: Tensor<3>,
    alpha: Tensor<1>,
    iters: usize,
) -> Tensor<3> {
    let [b, m, n] = scores.dims();
    let device = scores.device();
    let bins0 = alpha.clone().reshape([1, 1, 1]).expand([b, m, 1]);
    let bins1 = alpha.clone().reshape([1, 1, 1]).expand([b, 1, n]);
    let corner = alpha.reshape([1, 1, 1]).expand([b, 1, 1]);
    let couplings = Tensor::cat(
        vec![Tensor::cat(vec![scores, bins0], 2), Tensor::cat(vec![bins1, corner], 2)],
        1,
    ); // [B, m+1, n+1]
    // f32 as the reference computes them
    let (ms, ns) = (m as f32, n as f32);
    let norm = -(ms + ns).ln();
    let mut mu = vec![norm; m + 1];
    mu[m] = ns.ln() + norm;
    let mut nu = vec![norm; n + 1];
    nu[n] = ms.ln() + norm;
    let log_mu = Tensor::<1>::from_data(TensorData::new(mu, [m + 1]), &device)
        .unsqueeze_dim::<2>(0)
        .expand([b, m + 1]);
    let log_nu = Tensor::<1>::from_data(TensorData::new(nu, [n + 1]), &device)
        .unsqueeze_dim::<2>(0)
        .expand([b, n + 1]);
    log_sinkhorn_iterations(couplings, log_mu, log_nu, iters).sub_scalar(norm as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tolerance;

    #[test]
    fn matches_the_naive_formula_and_survives_large_values() {
        let device = Device::flex();
        let x = Tensor::<2>::from_floats([[1000.0, 1000.0], [-1000.0, -1001.0]], &device);
        let out = logsumexp(x, 1);
        let expected = Tensor::<2>::from_floats(
            [[1000.0 + 2f32.ln()], [-1000.0 + (1.0 + (-1.0f32).exp()).ln()]],
            &device,
        );
        out.into_data().assert_approx_eq::<f32>(&expected.into_data(), Tolerance::absolute(1e-3));

        let y = Tensor::<2>::from_floats([[0.1, -0.4, 2.0], [0.0, 0.0, 0.0]], &device);
        let naive = y.clone().exp().sum_dim(0).log();
        logsumexp(y, 0)
            .into_data()
            .assert_approx_eq::<f32>(&naive.into_data(), Tolerance::absolute(1e-6));
    }

    #[test]
    fn masked_entries_at_minus_1e6_carry_no_mass() {
        let device = Device::flex();
        let x = Tensor::<2>::from_floats([[0.5, -1e6, 1.5]], &device);
        let reference = Tensor::<2>::from_floats([[0.5, 1.5]], &device);
        logsumexp(x, 1).into_data().assert_approx_eq::<f32>(
            &logsumexp(reference, 1).into_data(),
            Tolerance::absolute(1e-6),
        );
    }
}
