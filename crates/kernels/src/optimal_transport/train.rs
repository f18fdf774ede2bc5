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

use super::host::{ScaledItem, forward_item, forward_item_log};
use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff};

/// What the backward pass needs of one item, in the domain its forward ran in.
#[derive(Debug)]
pub(super) enum ItemTape {
    /// [`forward_item`]: the couplings, the frames of `K` and every iteration's scalings.
    Scaled(ScaledItem),
    /// [`forward_item_log`] (scalings beyond their range even when absorbed): the couplings
    /// `c` (`[m+1, n+1]`) and the potentials `u^t` (`[T, m+1]`), `v^t` (`[T+1, n+1]`, `v^0 = 0`).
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
            let mut item = ScaledItem::new(dims);
            if domain == Domain::ScaledFirst && forward_item(src, alpha_value, dims, &mut item, out)
            {
                return Some(ItemTape::Scaled(item));
            }
            // the same buffers hold the couplings and the potentials
            super::count_log_domain_item();
            let ScaledItem { mut c, a: mut u, b: mut v, .. } = item;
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
