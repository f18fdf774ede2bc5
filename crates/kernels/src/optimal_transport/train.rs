//! The training kernel (flex autodiff): [`super::host`]'s exp-domain f64 iterations, keeping
//! every iteration's scalings so that the backward pass ([`super::backward`]) replays them in
//! reverse. The reference composition records ~12 full-size tensors per iteration for its
//! backward (1200 at 100 iterations: 7.8 GiB for one KITTI sample's fine OT); this keeps
//! `exp(C − max C)` once and two vectors per iteration.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use multiversion::multiversion;
use rayon::prelude::*;

use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff};

/// Scalings outside `[1/LIMIT, LIMIT]` fall back to the reference: the backward multiplies a
/// row scaling by a column one before the kernel entry that would make the product small, so
/// both must stay far from f64's range (1e308). Scores spanning less than ~300 stay inside.
const SCALING_LIMIT: f64 = 1e150;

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

impl SinkhornTape {
    /// The marginals `(μ, ν)` of the real rows and columns and of the dustbins.
    pub(super) fn marginals(&self) -> ([f64; 2], [f64; 2]) {
        let [_, m, n, _] = self.dims;
        marginals(m, n)
    }
}

fn marginals(m: usize, n: usize) -> ([f64; 2], [f64; 2]) {
    let total = (m + n) as f64;
    ([1.0 / total, n as f64 / total], [1.0 / total, m as f64 / total])
}

/// `Σ x_i y_i` in four independent lanes (so it vectorises).
#[inline(always)]
pub(super) fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0f64; 4];
    let (cx, cy) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail: f64 = cx.remainder().iter().zip(cy.remainder()).map(|(a, b)| a * b).sum();
    for (a, b) in cx.zip(cy) {
        for l in 0..4 {
            acc[l] += a[l] * b[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// One item's forward: fills `k`, `a` (`[T, m+1]`), `b` (`[T+1, n+1]`) and `out`
/// (`C − s + ln a^T + ln b^T + ln(m+n)`, the reference's `log((m+n)·P)`); false when a
/// scaling leaves `[1/LIMIT, LIMIT]` or is not finite.
#[multiversion(targets("x86_64+avx512f+avx2+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn forward_item(
    src: &[f32],
    alpha: f64,
    [m, n, iters]: [usize; 3],
    k: &mut [f64],
    a: &mut [f64],
    b: &mut [f64],
    out: &mut [f32],
) -> bool {
    let (m1, n1) = (m + 1, n + 1);
    let ([mu, mu_bin], [nu, nu_bin]) = marginals(m, n);
    let c = |i: usize, j: usize| if i < m && j < n { f64::from(src[i * n + j]) } else { alpha };
    // NaN is skipped by max and then poisons its scalings, which sends the call to the
    // reference (which propagates it)
    let shift = src.iter().map(|&v| f64::from(v)).fold(alpha, f64::max);
    for (r, kv) in k.iter_mut().enumerate() {
        *kv = (c(r / n1, r % n1) - shift).exp();
    }
    b[..n1].fill(1.0);
    let mut kta = vec![0f64; n1];
    for t in 0..iters {
        let (a_t, b_prev) = (&mut a[t * m1..(t + 1) * m1], &b[t * n1..(t + 1) * n1]);
        for (i, ai) in a_t.iter_mut().enumerate() {
            *ai = if i < m { mu } else { mu_bin } / dot(&k[i * n1..(i + 1) * n1], b_prev);
        }
        kta.fill(0.0);
        for (i, &ai) in a_t.iter().enumerate() {
            for (acc, &kv) in kta.iter_mut().zip(&k[i * n1..(i + 1) * n1]) {
                *acc += kv * ai;
            }
        }
        let b_t = &mut b[(t + 1) * n1..(t + 2) * n1];
        for (j, (bj, &s)) in b_t.iter_mut().zip(&kta).enumerate() {
            *bj = if j < n { nu } else { nu_bin } / s;
        }
    }
    let inside = |v: &f64| v.is_finite() && *v > 1.0 / SCALING_LIMIT && *v < SCALING_LIMIT;
    if !a.iter().chain(b.iter()).all(inside) {
        return false;
    }
    let log_total = ((m + n) as f64).ln();
    let la: Vec<f64> = a[(iters - 1) * m1..].iter().map(|v| v.ln()).collect();
    let lb: Vec<f64> = b[iters * n1..].iter().map(|v| v.ln()).collect();
    for i in 0..m1 {
        for j in 0..n1 {
            out[i * n1 + j] = (c(i, j) - shift + la[i] + lb[j] + log_total) as f32;
        }
    }
    true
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
