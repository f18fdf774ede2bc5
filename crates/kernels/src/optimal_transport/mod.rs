//! The log-domain optimal transport of the coarse and fine matching (rows: image side,
//! columns: point side).
//!
//! - [`reference`]: log-domain Sinkhorn on tensors (training, and devices without a host
//!   kernel);
//! - [`host`]: exp-domain iterations in f64 for inference on a CPU device, log-domain ones
//!   (f64, one exp per entry and half-iteration) for an item whose scores span beyond the
//!   scalings' range;
//! - `train` + `backward` (flex autodiff): the same iterations, their scalings or potentials
//!   kept, and a hand-written backward pass that replays them in reverse.

#[cfg(feature = "flex")]
mod backward;
#[cfg(feature = "host")]
pub mod host;
pub mod reference;
#[cfg(feature = "flex")]
mod train;

use std::sync::atomic::{AtomicU64, Ordering};

use burn::prelude::*;

#[cfg(feature = "host")]
use crate::target::Target;

/// Items the host and training kernels have run in the log domain since the process started
/// (their scalings would have left the exp domain's range): the slow path, counted so the
/// bench can say how often a step takes it.
static LOG_DOMAIN_ITEMS: AtomicU64 = AtomicU64::new(0);

/// How many items [`log_optimal_transport`] has run in the log domain so far in this process
/// (the host and training kernels' slow path; the composition's calls are not counted).
pub fn log_domain_items() -> u64 {
    LOG_DOMAIN_ITEMS.load(Ordering::Relaxed)
}

/// Counts one item run in the log domain.
#[cfg(feature = "host")]
fn count_log_domain_item() {
    LOG_DOMAIN_ITEMS.fetch_add(1, Ordering::Relaxed);
}

/// SuperGlue's `log_optimal_transport`: scores augmented with a dustbin row and column of the
/// slack score `alpha`, `iters` Sinkhorn iterations (rows, then columns), `log((m+n)·P)`.
///
/// # Shapes
/// - `scores`: `[B, m, n]` (rows: image side, columns: point side)
/// - `alpha`: `[1]`
/// - output: `[B, m + 1, n + 1]`
pub fn log_optimal_transport(scores: Tensor<3>, alpha: Tensor<1>, iters: usize) -> Tensor<3> {
    #[cfg(feature = "host")]
    if Target::of(&scores.device()) == Target::HostInference
        && let Some(out) = host::log_optimal_transport_host(scores.clone(), alpha.clone(), iters)
    {
        return out;
    }
    #[cfg(feature = "flex")]
    if Target::of(&scores.device()) == Target::FlexAutodiff
        && let Some(out) = train::log_optimal_transport_train(&scores, &alpha, iters)
    {
        return out;
    }
    reference::log_optimal_transport_tensor(scores, alpha, iters)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Tolerance};

    #[cfg(feature = "host")]
    #[test]
    fn host_and_tensor_versions_agree() {
        use super::reference::log_optimal_transport_tensor;
        let device = Device::flex();
        let [b, m, n] = [3, 9, 6];
        let scores = Tensor::<3>::random([b, m, n], Distribution::Normal(0.0, 3.0), &device);
        // with masked rows and columns as the fine stage writes them
        let scores = scores
            .slice_assign([1..2, 7..9, 0..n], Tensor::<3>::full([1, 2, n], -1e6, &device))
            .slice_assign([2..3, 0..m, 4..6], Tensor::<3>::full([1, m, 2], -1e6, &device));
        let alpha = Tensor::<1>::from_floats([1.3], &device);
        for iters in [1, 3, 100] {
            let host =
                host::log_optimal_transport_host(scores.clone(), alpha.clone(), iters).unwrap();
            let tensor = log_optimal_transport_tensor(scores.clone(), alpha.clone(), iters);
            host.clone().exp().into_data().assert_approx_eq::<f32>(
                &tensor.clone().exp().into_data(),
                Tolerance::absolute(1e-5),
            );
            // the masked entries stay at −1e6 up to its f32 resolution
            host.into_data().assert_approx_eq::<f32>(&tensor.into_data(), Tolerance::absolute(0.2));
        }
    }

    #[cfg(feature = "host")]
    #[test]
    fn host_kernel_matches_the_reference_on_scores_spanning_thousands() {
        use super::reference::log_optimal_transport_tensor;
        let device = Device::flex();
        let scores = Tensor::<3>::random([2, 7, 10], Distribution::Normal(0.0, 400.0), &device);
        let alpha = Tensor::<1>::from_floats([2.0], &device);
        let host = host::log_optimal_transport_host(scores.clone(), alpha.clone(), 40).unwrap();
        let tensor = log_optimal_transport_tensor(scores, alpha, 40);
        host.exp()
            .into_data()
            .assert_approx_eq::<f32>(&tensor.exp().into_data(), Tolerance::absolute(1e-3));
    }

    /// The kernel's f64 iterations against the reference's f32 log-sum-exps: the gradient
    /// after 50 iterations of the reference carries ~1e-6 relative rounding per iteration.
    #[cfg(feature = "flex")]
    const TRAIN_GRAD_TOL: f32 = 1e-4;

    /// Scores with masked rows and columns as the fine stage writes them, tracked.
    #[cfg(feature = "flex")]
    fn masked_scores(device: &Device, [b, m, n]: [usize; 3], spread: f64) -> Tensor<3> {
        let scores = Tensor::<3>::random([b, m, n], Distribution::Normal(0.0, spread), device);
        scores
            .slice_assign([1..2, m - 2..m, 0..n], Tensor::<3>::full([1, 2, n], -1e6, device))
            .slice_assign([2..3, 0..m, n - 2..n], Tensor::<3>::full([1, m, 2], -1e6, device))
            .require_grad()
    }

    /// The gradients of `scores` and `alpha` through `ours` and through `other` under a loss
    /// that weighs every entry differently (as the NLL on W^c does) agree within `tol`
    /// (relative to the largest).
    #[cfg(feature = "flex")]
    fn gradients_agree(
        (ours, other): (Tensor<3>, Tensor<3>),
        (scores, alpha): (&Tensor<3>, &Tensor<1>),
        tol: f32,
        what: &str,
    ) {
        use crate::testing::rel_diff;
        let w = Tensor::<3>::random(ours.dims(), Distribution::Default, &ours.device());
        let g_ours = (ours * w.clone()).sum().backward();
        let g_other = (other * w).sum().backward();
        let (ds, ds_other) = (scores.grad(&g_ours).unwrap(), scores.grad(&g_other).unwrap());
        let diff = rel_diff(ds, ds_other);
        assert!(diff < tol, "{what}: scores {diff}");
        let (da, da_other) = (alpha.grad(&g_ours).unwrap(), alpha.grad(&g_other).unwrap());
        let diff = rel_diff(da, da_other);
        assert!(diff < tol, "{what}: slack {diff}");
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_kernel_matches_the_reference_in_values_and_gradients() {
        use super::reference::log_optimal_transport_tensor;
        let device = Device::flex().autodiff();
        let [b, m, n] = [3, 9, 6];
        for iters in [1, 3, 50] {
            let scores = masked_scores(&device, [b, m, n], 3.0);
            let alpha = Tensor::<1>::from_floats([1.3], &device).require_grad();
            let ours = train::log_optimal_transport_train(&scores, &alpha, iters)
                .expect("flex autodiff path");
            let reference = log_optimal_transport_tensor(scores.clone(), alpha.clone(), iters);
            assert_eq!(ours.dims(), [b, m + 1, n + 1]);
            ours.clone().exp().into_data().assert_approx_eq::<f32>(
                &reference.clone().exp().into_data(),
                Tolerance::absolute(1e-5),
            );
            let what = format!("{iters} iterations");
            gradients_agree((ours, reference), (&scores, &alpha), TRAIN_GRAD_TOL, &what);
        }
    }

    /// The log-domain and exp-domain iterations, both f64, where both run: they differ by the
    /// rounding of their sums only.
    #[cfg(feature = "flex")]
    const DOMAINS_TOL: f32 = 1e-6;

    #[cfg(feature = "flex")]
    #[test]
    fn log_domain_iterations_match_the_scaled_ones_in_values_and_gradients() {
        let device = Device::flex().autodiff();
        let [b, m, n] = [3, 11, 7];
        for iters in [1, 4, 60] {
            let scores = masked_scores(&device, [b, m, n], 4.0);
            let alpha = Tensor::<1>::from_floats([0.8], &device).require_grad();
            let scaled = train::train_in(&scores, &alpha, iters, train::Domain::ScaledFirst)
                .expect("in the scalings' range");
            let log = train::train_in(&scores, &alpha, iters, train::Domain::Log).unwrap();
            log.clone().into_data().assert_approx_eq::<f32>(
                &scaled.clone().into_data(),
                Tolerance::absolute(1e-4).set_relative(1e-6),
            );
            let what = format!("{iters} iterations");
            gradients_agree((log, scaled), (&scores, &alpha), DOMAINS_TOL, &what);
        }
    }

    /// Whether each item of `scores` stays in the exp domain's range ([`host::forward_item`]),
    /// and in how many frames of `K`.
    #[cfg(feature = "flex")]
    fn in_scaled_range(scores: &Tensor<3>, alpha: f64, iters: usize) -> Vec<(bool, usize)> {
        let [b, m, n] = scores.dims();
        let (m1, n1) = (m + 1, n + 1);
        let s = scores.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        (0..b)
            .map(|item| {
                let mut tape = host::ScaledItem::new([m, n, iters]);
                let mut out = vec![0f32; m1 * n1];
                let src = &s[item * m * n..(item + 1) * m * n];
                let ok = host::forward_item(src, alpha, [m, n, iters], &mut tape, &mut out);
                (ok, tape.frames.len())
            })
            .collect()
    }

    /// Rows 600 apart (a span of ~6000, the fine stage's masked rows and columns included):
    /// with one shift for the item, every row but the top one would have K ≈ 0 and its scaling
    /// would overflow; each row shifted by its own maximum, the exp domain holds.
    #[cfg(feature = "flex")]
    #[test]
    fn rows_far_apart_stay_in_the_exp_domain_and_match_the_log_domain() {
        let device = Device::flex().autodiff();
        let [b, m, n] = [3, 11, 7];
        let offsets: Vec<f32> = (0..m).map(|i| 600.0 * i as f32).collect();
        let offsets = Tensor::<1>::from_floats(offsets.as_slice(), &device).reshape([1, m, 1]);
        let scores = (masked_scores(&device, [b, m, n], 3.0).detach() + offsets.expand([b, m, n]))
            .detach()
            .require_grad();
        let iters = 50;
        assert_eq!(in_scaled_range(&scores, 0.8, iters), vec![(true, 1); b]);
        let alpha = Tensor::<1>::from_floats([0.8], &device).require_grad();
        let scaled = train::train_in(&scores, &alpha, iters, train::Domain::ScaledFirst).unwrap();
        let log = train::train_in(&scores, &alpha, iters, train::Domain::Log).unwrap();
        log.clone().into_data().assert_approx_eq::<f32>(
            &scaled.clone().into_data(),
            Tolerance::absolute(1e-3).set_relative(1e-6),
        );
        gradients_agree((log, scaled), (&scores, &alpha), DOMAINS_TOL, "rows far apart");
    }

    /// The reference's f32 log-sum-exps on scores of magnitude ~1000: each carries ~1e-4
    /// absolute rounding (f32's resolution there), which the softmaxes of its backward scale.
    #[cfg(feature = "flex")]
    const WIDE_SPAN_TOL: f32 = 2e-3;

    /// The exp-domain iterations with their scalings absorbed against the log-domain ones,
    /// both f64, on scores of magnitude 1000: their sums differ in rounding only, but each
    /// absorption rounds the frame's potentials (~1e-16 of 1000) into every later entry.
    #[cfg(feature = "flex")]
    const ABSORBED_TOL: f32 = 1e-5;

    #[cfg(feature = "flex")]
    #[test]
    fn scalings_beyond_their_range_are_absorbed_and_match_the_log_domain_and_the_reference() {
        use super::reference::log_optimal_transport_tensor;
        let device = Device::flex().autodiff();
        // every row prefers the last column, 1000 above the others (and the dustbin): the
        // rows cannot all be served by it and push their scalings up ~m-fold an iteration,
        // out of one frame's range within 100 iterations
        let [b, m, n] = [2, 40, 8];
        let scores = Tensor::<3>::random([b, m, n], Distribution::Normal(0.0, 3.0), &device)
            .slice_assign([0..b, 0..m, n - 1..n], Tensor::<3>::full([b, m, 1], 1000.0, &device))
            .require_grad();
        let alpha = Tensor::<1>::from_floats([0.5], &device).require_grad();
        let iters = 100;
        for (ok, frames) in in_scaled_range(&scores, 0.5, iters) {
            assert!(ok && frames > 1, "in range through {frames} frames");
        }
        let ours = log_optimal_transport(scores.clone(), alpha.clone(), iters);
        let before = log_domain_items();
        let log = train::train_in(&scores, &alpha, iters, train::Domain::Log).unwrap();
        // (other tests of this binary may count theirs meanwhile)
        assert!(log_domain_items() - before >= b as u64, "each log-domain item counted");
        log.clone().into_data().assert_approx_eq::<f32>(
            &ours.clone().into_data(),
            Tolerance::absolute(1e-3).set_relative(1e-6),
        );
        let reference = log_optimal_transport_tensor(scores.clone(), alpha.clone(), iters);
        let (p, p_ref) = (ours.clone().exp(), reference.clone().exp());
        p.into_data().assert_approx_eq::<f32>(&p_ref.into_data(), Tolerance::absolute(1e-3));
        let inputs = (&scores, &alpha);
        gradients_agree((ours, log), inputs, ABSORBED_TOL, "against the log domain");
        // a backward consumes its graph: the kernel again for the second comparison
        let ours = log_optimal_transport(scores.clone(), alpha.clone(), iters);
        gradients_agree((ours, reference), inputs, WIDE_SPAN_TOL, "against the reference");
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_dispatch_falls_back_to_the_reference_for_non_finite_scores() {
        use super::reference::log_optimal_transport_tensor;
        let device = Device::flex().autodiff();
        let scores = Tensor::<3>::zeros([1, 4, 3], &device)
            .slice_assign([0..1, 1..2, 2..3], Tensor::<3>::full([1, 1, 1], f32::NAN, &device))
            .require_grad();
        let alpha = Tensor::<1>::from_floats([0.5], &device).require_grad();
        assert!(train::log_optimal_transport_train(&scores, &alpha, 10).is_none());
        let dispatched = log_optimal_transport(scores.clone(), alpha.clone(), 10);
        let reference = log_optimal_transport_tensor(scores, alpha, 10);
        let nan = |t: Tensor<3>| t.into_data().iter::<f32>().map(f32::is_nan).collect::<Vec<_>>();
        assert_eq!(nan(dispatched), nan(reference), "NaN where the composition puts it");
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_kernel_is_what_flex_autodiff_dispatches_to() {
        use crate::testing::rel_diff;
        let device = Device::flex().autodiff();
        let scores = masked_scores(&device, [4, 7, 5], 2.0);
        let alpha = Tensor::<1>::from_floats([1.0], &device).require_grad();
        let ours = train::log_optimal_transport_train(&scores, &alpha, 20).unwrap();
        let dispatched = log_optimal_transport(scores, alpha, 20);
        assert_eq!(rel_diff(dispatched, ours), 0.0);
    }

    #[test]
    fn marginals_after_the_final_column_update() {
        let device = Device::flex();
        let [b, m, n] = [2, 5, 7];
        let scores = Tensor::<3>::random([b, m, n], Distribution::Normal(0.0, 2.0), &device);
        let alpha = Tensor::<1>::from_floats([0.7], &device);
        let z = log_optimal_transport(scores, alpha, 100);
        assert_eq!(z.dims(), [b, m + 1, n + 1]);
        let p = z.exp();
        // every real column sums to 1, the dustbin column to m
        let cols = p.clone().sum_dim(1).reshape([b, n + 1]);
        let mut expected = vec![1.0f32; n + 1];
        expected[n] = m as f32;
        let expected: Vec<f32> = (0..b).flat_map(|_| expected.clone()).collect();
        cols.into_data().assert_approx_eq::<f32>(
            &TensorData::new(expected, [b, n + 1]),
            Tolerance::absolute(1e-4),
        );
        // rows: ≈ 1 and n for the dustbin row after convergence
        let rows = p.sum_dim(2).reshape([b, m + 1]).into_data().try_to_vec::<f32>().unwrap();
        for bb in 0..b {
            for i in 0..m {
                assert!(
                    (rows[bb * (m + 1) + i] - 1.0).abs() < 1e-3,
                    "row {i}: {}",
                    rows[bb * (m + 1) + i]
                );
            }
            assert!((rows[bb * (m + 1) + m] - n as f32).abs() < 1e-2);
        }
    }

    #[test]
    fn masked_rows_and_columns_go_to_the_dustbins() {
        let device = Device::flex();
        let [m, n] = [4, 3];
        let scores = Tensor::<3>::random([1, m, n], Distribution::Default, &device);
        // row 3 and column 2 masked with −1e6 as the fine stage does
        let masked = scores
            .clone()
            .slice_assign([0..1, 3..4, 0..n], Tensor::<3>::full([1, 1, n], -1e6, &device))
            .slice_assign([0..1, 0..m, 2..3], Tensor::<3>::full([1, m, 1], -1e6, &device));
        let p = log_optimal_transport(masked, Tensor::<1>::from_floats([1.0], &device), 100).exp();
        let v = p.into_data().try_to_vec::<f32>().unwrap();
        let at = |i: usize, j: usize| v[i * (n + 1) + j];
        for j in 0..n {
            assert!(at(3, j) < 1e-6);
        }
        for i in 0..m {
            assert!(at(i, 2) < 1e-6);
        }
        assert!((at(m, 2) - 1.0).abs() < 1e-5, "masked column's mass is in the dustbin row");
    }
}
