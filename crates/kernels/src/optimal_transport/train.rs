//! The training kernel (flex autodiff): [`super::host`]'s exp-domain f64 iterations
//! ([`forward_item`]), or its log-domain ones for an item beyond their range
//! ([`forward_item_log`]), keeping every iteration's scalings or potentials so that the
//! backward pass ([`super::backward`]) replays them in reverse. The reference composition
//! records ~12 full-size tensors per iteration for its backward (1200 at 100 iterations:
//! 7.8 GiB for one KITTI sample's fine OT); this keeps one full-size matrix and two vectors
//! per iteration.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use rayon::prelude::*;

use super::host::{forward_item, forward_item_log};
use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff};

/// What the backward pass needs of one item, in the domain its forward ran in.
#[derive(Debug)]
pub(super) enum ItemTape {
    /// [`forward_item`]: `k = exp(C − max C)` (`[m+1, n+1]`), the row scalings `a^t` (t =
    /// 1..T, `[T, m+1]`) and the column scalings `b^t` (t = 0..T, `[T+1, n+1]`, `b^0 = 1`).
    Scaled { k: Vec<f64>, a: Vec<f64>, b: Vec<f64> },
    /// [`forward_item_log`] (scores beyond the scalings' range): the couplings `c`
    /// (`[m+1, n+1]`) and the potentials `u^t` (`[T, m+1]`), `v^t` (`[T+1, n+1]`, `v^0 = 0`).
    Log { c: Vec<f64>, u: Vec<f64>, v: Vec<f64> },
}

/// The tape of one call: one [`ItemTape`] per item, and `[B, m, n, T]`.
#[derive(Debug)]
pub(super) struct SinkhornTape {
    pub(super) items: Vec<ItemTape>,
    pub(super) dims: [usize; 4],
}

/// [`super::log_optimal_transport`] on flex autodiff, tracked through
/// [`super::backward::LogOtBackward`]; `None` on any other device, for non-finite scores, or
/// for 0 iterations (the caller then runs the reference).
///
/// # Shapes
/// - `scores`: `[B, m, n]`, `alpha`: `[1]`
/// - output: `[B, m + 1, n + 1]`
pub(super) fn log_optimal_transport_train(
    scores: &Tensor<3>,
    alpha: &Tensor<1>,
    iters: usize,
) -> Option<Tensor<3>> {
    train_in(scores, alpha, iters, Domain::ScaledFirst)
}

/// Which iterations the training kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Domain {
    /// The exp-domain scalings, the log domain for an item beyond their range (production).
    ScaledFirst,
    /// The log domain for every item (tests: the two must agree where both run).
    #[cfg(test)]
    Log,
}

/// [`log_optimal_transport_train`] in the given [`Domain`].
pub(super) fn train_in(
    scores: &Tensor<3>,
    alpha: &Tensor<1>,
    iters: usize,
    domain: Domain,
) -> Option<Tensor<3>> {
    // no iteration (nothing to replay) or no real row or column: the reference handles them
    let [bsz, m, n] = scores.dims();
    if iters == 0 || m == 0 || n == 0 || !is_flex_autodiff(&scores.device()) {
        return None;
    }
    let (m1, n1) = (m + 1, n + 1);
    let (scores_ad, alpha_ad) = (into_ad(scores.clone()), into_ad(alpha.clone()));
    let src = contiguous(scores_ad.primitive());
    let alpha_host = contiguous(alpha_ad.primitive());
    let alpha_value = f64::from(host_f32(&alpha_host)[0]);
    let src = host_f32(&src);
    let mut out = vec![0f32; bsz * m1 * n1];
    let items = out
        .par_chunks_mut(m1 * n1)
        .enumerate()
        .map(|(item, out)| {
            let src = &src[item * m * n..(item + 1) * m * n];
            let dims = [m, n, iters];
            let (mut k, mut a, mut b) =
                (vec![0f64; m1 * n1], vec![0f64; iters * m1], vec![0f64; (iters + 1) * n1]);
            if domain == Domain::ScaledFirst
                && forward_item(src, alpha_value, dims, &mut k, &mut a, &mut b, out)
            {
                return Some(ItemTape::Scaled { k, a, b });
            }
            // the same buffers hold the couplings and the potentials
            let (mut c, mut u, mut v) = (k, a, b);
            forward_item_log(src, alpha_value, dims, &mut c, &mut u, &mut v, out)
                .then_some(ItemTape::Log { c, u, v })
        })
        .collect::<Option<Vec<ItemTape>>>()?;
    let out = flex_from_vec(out, vec![bsz, m1, n1]);
    let tape = SinkhornTape { items, dims: [bsz, m, n, iters] };
    let tracked = match super::backward::LogOtBackward
        .prepare::<NoCheckpointing>([scores_ad.node(), alpha_ad.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(Arc::new(tape), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Some(from_ad(tracked))
}
