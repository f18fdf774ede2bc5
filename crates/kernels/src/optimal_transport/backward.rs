//! The backward pass of [`super::train`]: the unrolled iterations in reverse, every
//! log-sum-exp's softmax recomputed from `K` (formed again from the couplings, frame by
//! frame) and the kept scalings.
//!
//! With `u^t = ũ + ln a^t`, `v^t = ṽ + ln b^t` in the frame `(ũ, ṽ)` of iteration t (`K =
//! exp(C + ũ + ṽ)`), the column update `v^t_j = ln ν_j − LSE_i(C_ij + u^t_i)` has the softmax
//! `Q_ij = K_ij a^t_i b^t_j / ν_j`, the row update `u^t_i = ln μ_i − LSE_j(C_ij + v^{t−1}_j)`
//! has `R_ij = K_ij a^t_i b^{t−1}_j / μ_i`. Going back from `g_u = Σ_j G_ij`, `g_v = Σ_i G_ij`
//! (the output is `C + u^T + v^T − norm`), each iteration gives `g_u ← g_u − Q·g_v`, `g_v ←
//! −Rᵀ·g_u` and adds `−Q ⊙ g_v − R ⊙ g_u` to `dC = G`. Both products are written as `K ⊙ (a
//! βᵀ + α bᵀ)`, accumulated over a frame's iterations and applied once per frame: one pass
//! over `K` per iteration.

use std::sync::Arc;

use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops};
use multiversion::multiversion;
use rayon::prelude::*;

use super::host::{ScaledItem, dot, kernel_matrix, marginals};
use super::train::{ItemTape, SinkhornTape};
use crate::flex::{contiguous, flex_from_vec, host_f32};
use crate::math::exp_f64;

/// The autodiff op of [`super::train::log_optimal_transport_train`] (parents: the scores and
/// the slack score).
#[derive(Debug)]
pub(super) struct LogOtBackward;

impl Backward<Flex, 2> for LogOtBackward {
    type State = Arc<SinkhornTape>;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_scores, node_alpha] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let g = host_f32(&grad);
        let tape = ops.state;
        let [bsz, m, n, iters] = tape.dims;
        let (m1, n1) = (m + 1, n + 1);
        let marginals = marginals(m, n);
        let mut dscores = vec![0f32; bsz * m * n];
        // per item, then summed in item order (rayon's sum would depend on the scheduling)
        let dalpha: Vec<f64> = dscores
            .par_chunks_mut(m * n)
            .zip(&tape.items)
            .enumerate()
            .map(|(item, (ds, item_tape))| {
                let g = &g[item * m1 * n1..(item + 1) * m1 * n1];
                let dims = ([m, n, iters], marginals);
                match item_tape {
                    ItemTape::Scaled(scaled) => backward_item(g, scaled, dims, ds),
                    ItemTape::Log { c, u, v } => backward_item_log(g, c, u, v, dims, ds),
                }
            })
            .collect();
        let dalpha: f64 = dalpha.into_iter().sum();
        if let Some(node) = node_scores {
            grads.register::<Flex>(node.id, flex_from_vec(dscores, vec![bsz, m, n]));
        }
        if let Some(node) = node_alpha {
            grads.register::<Flex>(node.id, flex_from_vec(vec![dalpha as f32], vec![1]));
        }
    }
}

/// One item: writes `dC` of the real entries into `ds` (`[m, n]`) and returns the dustbin
/// entries' sum (the slack score's gradient). `K` is formed again for each frame, newest
/// first, and the products accumulated under it applied when the iterations leave it.
#[multiversion(targets("x86_64+avx512f+avx2+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn backward_item(
    g: &[f32],
    item: &ScaledItem,
    ([m, n, iters], ([mu, mu_bin], [nu, nu_bin])): ([usize; 3], ([f64; 2], [f64; 2])),
    ds: &mut [f32],
) -> f64 {
    let (m1, n1) = (m + 1, n + 1);
    let ScaledItem { c, frames, a, b } = item;
    let (mut gu, mut gv) = output_sums(g, [m1, n1]);
    // the last iteration runs in the newest frame
    let mut frame = frames.len() - 1;
    let mut k = vec![0f64; m1 * n1];
    kernel_matrix(c, &frames[frame], &mut k);
    // Σ_t (Q ⊙ g_v + R ⊙ g_u) of the frames left behind, and the current frame's without K
    let (mut dc, mut acc) = (vec![0f64; m1 * n1], vec![0f64; m1 * n1]);
    let mut beta = vec![0f64; n1];
    let (ones, mut kta) = (vec![1f64; n1], vec![0f64; n1]);
    for t in (1..=iters).rev() {
        if t < frames[frame].start {
            for ((d, x), &kv) in dc.iter_mut().zip(&mut acc).zip(&k) {
                *d += *x * kv;
                *x = 0.0;
            }
            frame -= 1;
            kernel_matrix(c, &frames[frame], &mut k);
        }
        let a_t = &a[(t - 1) * m1..t * m1];
        let b_prev = if t == frames[frame].start { &ones[..] } else { &b[(t - 1) * n1..t * n1] };
        let b_t = &b[t * n1..(t + 1) * n1];
        for (j, be) in beta.iter_mut().enumerate() {
            *be = gv[j] * b_t[j] / if j < n { nu } else { nu_bin };
        }
        kta.fill(0.0);
        for (i, &ai) in a_t.iter().enumerate() {
            let row = &k[i * n1..(i + 1) * n1];
            // g_u of u^t: the output's (last iteration only) minus Q·g_v
            let gu_i = gu[i] - ai * dot(row, &beta);
            let alpha_i = gu_i * ai / if i < m { mu } else { mu_bin };
            let acc_row = &mut acc[i * n1..(i + 1) * n1];
            for j in 0..n1 {
                kta[j] += row[j] * alpha_i;
                acc_row[j] += ai * beta[j] + alpha_i * b_prev[j];
            }
        }
        for (j, gvj) in gv.iter_mut().enumerate() {
            *gvj = -b_prev[j] * kta[j];
        }
        gu.fill(0.0);
    }
    // the products were accumulated without K: apply it once per frame
    for ((d, &x), &kv) in dc.iter_mut().zip(&acc).zip(&k) {
        *d += x * kv;
    }
    write_gradients(g, &dc, [m, n], ds)
}

/// [`backward_item`] for an item of [`super::host::forward_item_log`]: `Q_ij = e^(C_ij + u^t_i +
/// v^t_j) / ν_j` and `R_ij = e^(C_ij + u^t_i + v^{t−1}_j) / μ_i` from the couplings and the
/// potentials (both plan entries, ≤ 1, whatever the scores' span), accumulated into `dC`
/// every iteration.
#[multiversion(targets("x86_64+avx512f+avx2+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn backward_item_log(
    g: &[f32],
    c: &[f64],
    u: &[f64],
    v: &[f64],
    ([m, n, iters], ([mu, mu_bin], [nu, nu_bin])): ([usize; 3], ([f64; 2], [f64; 2])),
    ds: &mut [f32],
) -> f64 {
    let (m1, n1) = (m + 1, n + 1);
    let (mut gu, mut gv) = output_sums(g, [m1, n1]);
    let mut acc = vec![0f64; m1 * n1];
    let mut q = vec![0f64; n1];
    let mut rtg = vec![0f64; n1];
    // v^t_j − ln ν_j, so that `Q` is one exp
    let mut v_t_nu = vec![0f64; n1];
    for t in (1..=iters).rev() {
        let u_t = &u[(t - 1) * m1..t * m1];
        let (v_prev, v_t) = (&v[(t - 1) * n1..t * n1], &v[t * n1..(t + 1) * n1]);
        for (j, x) in v_t_nu.iter_mut().enumerate() {
            *x = v_t[j] - if j < n { nu } else { nu_bin }.ln();
        }
        rtg.fill(0.0);
        for (i, &ui) in u_t.iter().enumerate() {
            let row = &c[i * n1..(i + 1) * n1];
            let mut q_gv = 0f64;
            for j in 0..n1 {
                q[j] = exp_f64(row[j] + ui + v_t_nu[j]);
                q_gv += q[j] * gv[j];
            }
            // g_u of u^t: the output's (last iteration only) minus Q·g_v
            let gu_i = gu[i] - q_gv;
            let shift = ui - if i < m { mu } else { mu_bin }.ln();
            let acc_row = &mut acc[i * n1..(i + 1) * n1];
            for j in 0..n1 {
                let r = exp_f64(row[j] + shift + v_prev[j]) * gu_i;
                rtg[j] += r;
                acc_row[j] += q[j] * gv[j] + r;
            }
        }
        for (gvj, &x) in gv.iter_mut().zip(&rtg) {
            *gvj = -x;
        }
        gu.fill(0.0);
    }
    write_gradients(g, &acc, [m, n], ds)
}

/// `g_u = Σ_j G_ij` and `g_v = Σ_i G_ij` of the output's gradient `G` (`[m+1, n+1]`): where
/// both backward passes start.
#[inline(always)]
fn output_sums(g: &[f32], [m1, n1]: [usize; 2]) -> (Vec<f64>, Vec<f64>) {
    let mut gu = vec![0f64; m1];
    let mut gv = vec![0f64; n1];
    for (i, row) in g.chunks_exact(n1).enumerate() {
        for (j, &x) in row.iter().enumerate() {
            gu[i] += f64::from(x);
            gv[j] += f64::from(x);
        }
    }
    (gu, gv)
}

/// `dC = G − Σ_t (Q ⊙ g_v + R ⊙ g_u)` (`acc`: the sum): the real entries into `ds`
/// (`[m, n]`), and the dustbin entries' sum returned (the slack score's gradient).
#[inline(always)]
fn write_gradients(g: &[f32], acc: &[f64], [m, n]: [usize; 2], ds: &mut [f32]) -> f64 {
    let n1 = n + 1;
    let mut dalpha = 0f64;
    for (i, (g_row, acc_row)) in g.chunks_exact(n1).zip(acc.chunks_exact(n1)).enumerate() {
        for (j, (&gv, &a)) in g_row.iter().zip(acc_row).enumerate() {
            let d = f64::from(gv) - a;
            if i < m && j < n {
                ds[i * n + j] = d as f32;
            } else {
                dalpha += d;
            }
        }
    }
    dalpha
}
