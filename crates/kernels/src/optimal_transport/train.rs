//! The training kernel (flex autodiff): [`super::host`]'s exp-domain f64 iterations
//! ([`forward_item`]), keeping every iteration's scalings so that the backward pass ([`super::backward`]) replays them in
//! reverse. The reference composition records ~12 full-size tensors per iteration for its
//! backward (1200 at 100 iterations: 7.8 GiB for one KITTI sample's fine OT); this keeps
//! `exp(C − max C)` once and two vectors per iteration.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use rayon::prelude::*;

use super::host::forward_item;
use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff};

/// What the backward pass needs, per item: `K = exp(C − max C)`, the row scalings `a^t`
/// (t = 1..T) and the column scalings `b^t` (t = 0..T, `b^0 = 1`).
#[derive(Debug)]
pub(super) struct SinkhornTape {
    /// `[B, m+1, n+1]`.
    pub(super) k: Vec<f64>,
    /// `[B, T, m+1]`.
    pub(super) a: Vec<f64>,
    /// `[B, T+1, n+1]`.
    pub(super) b: Vec<f64>,
    /// `[B, m, n, T]`.
    pub(super) dims: [usize; 4],
}

/// [`super::log_optimal_transport`] on flex autodiff, tracked through
/// [`super::backward::LogOtBackward`]; `None` on any other device, or when a scaling leaves
/// the range the backward pass can replay, or for 0 iterations (the caller then runs the
/// reference).
///
/// # Shapes
/// - `scores`: `[B, m, n]`, `alpha`: `[1]`
/// - output: `[B, m + 1, n + 1]`
pub(super) fn log_optimal_transport_train(
    scores: &Tensor<3>,
    alpha: &Tensor<1>,
    iters: usize,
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
    let mut k = vec![0f64; bsz * m1 * n1];
    let mut a = vec![0f64; bsz * iters * m1];
    let mut b = vec![0f64; bsz * (iters + 1) * n1];
    let mut out = vec![0f32; bsz * m1 * n1];
    let ok = k
        .par_chunks_mut(m1 * n1)
        .zip(a.par_chunks_mut(iters * m1))
        .zip(b.par_chunks_mut((iters + 1) * n1))
        .zip(out.par_chunks_mut(m1 * n1))
        .enumerate()
        .map(|(item, (((k, a), b), out))| {
            let src = &src[item * m * n..(item + 1) * m * n];
            forward_item(src, alpha_value, [m, n, iters], k, a, b, out)
        })
        .collect::<Vec<bool>>();
    if !ok.into_iter().all(|v| v) {
        return None;
    }
    let out = flex_from_vec(out, vec![bsz, m1, n1]);
    let tape = SinkhornTape { k, a, b, dims: [bsz, m, n, iters] };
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
