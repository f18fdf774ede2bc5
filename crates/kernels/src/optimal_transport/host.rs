//! The host kernel: the same alternating scalings in the exp domain, in f64 (~15× faster than
//! 200 tensor log-sum-exps at the coarse and fine sizes), and, for an item whose scores span
//! beyond that range, the log-domain iterations in f64 ([`forward_item_log`]).

use burn::prelude::*;
use multiversion::multiversion;
use rayon::prelude::*;

use crate::math::exp_f64;

/// The host (f64, exp-domain) version of [`super::log_optimal_transport`]: the same alternating
/// row/column scaling with `a = e^(u − ũ)`, `b = e^(v − ṽ)` on `K_ij = exp(C_ij + ũ_i + ṽ_j)`
/// ([`forward_item`]; `ũ`, `ṽ` the [`Frame`] the scalings are absorbed into whenever they grow
/// large), and the output formed from C as `C + u + v − norm` (so −1e6-masked entries stay
/// ≈ −1e6 as in the log-domain code). An item whose scalings still leave `[1e-150, 1e150]`
/// within one iteration runs the log-domain iterations instead ([`forward_item_log`]). Returns
/// `None` if that fails too (non-finite scores), in which case the caller uses the log-domain
/// tensor version, which propagates them. No gradient.
///
/// # Shapes
/// - `scores`: `[B, m, n]`, `alpha`: `[1]`
/// - output: `[B, m + 1, n + 1]`
pub fn log_optimal_transport_host(
    scores: Tensor<3>,
    alpha: Tensor<1>,
    iters: usize,
) -> Option<Tensor<3>> {
    let [b, m, n] = scores.dims();
    if iters == 0 {
        // no iteration: nothing for the scalings to do; the tensor version handles it
        return None;
    }
    let device = scores.device();
    let alpha = f64::from(alpha.into_data().convert::<f32>().try_to_vec::<f32>().ok()?[0]);
    let s = scores.into_data().convert::<f32>().try_to_vec::<f32>().ok()?;
    let (m1, n1) = (m + 1, n + 1);
    let mut out = vec![0f32; b * m1 * n1];
    let ok = out.par_chunks_mut(m1 * n1).enumerate().map(|(item, out)| {
        let src = &s[item * m * n..(item + 1) * m * n];
        // what the training kernel keeps for its backward
        let mut tape = ScaledItem::new([m, n, iters]);
        forward_item(src, alpha, [m, n, iters], &mut tape, out) || {
            super::count_log_domain_item();
            let ScaledItem { mut c, mut a, mut b, .. } = tape;
            forward_item_log(src, alpha, [m, n, iters], &mut c, &mut a, &mut b, out)
        }
    });
    if !ok.all(|x| x) {
        return None;
    }
    Some(Tensor::from_data(TensorData::new(out, [b, m1, n1]), &device))
}

/// Scalings outside `[1/LIMIT, LIMIT]` fall back to the log domain: an entry of `K` that
/// underflowed (below e^−708 of its frame) times two scalings stays below e^−18 of the plan's
/// scale, and the backward multiplies a row scaling by a column one, so both must stay far
/// from f64's range (1e308).
const SCALING_LIMIT: f64 = 1e150;

/// Scalings outside `[1/ABSORB, ABSORB]` after an iteration are absorbed into the frame of
/// `K` (the stabilised scaling of Schmitzer, SIAM J. Sci. Comput. 2019): 100 orders of
/// magnitude inside [`SCALING_LIMIT`], which one iteration does not cross unless the scores
/// are degenerate (such an item runs the log domain).
const ABSORB_LIMIT: f64 = 1e50;

/// A frame of the exp-domain iterations: `K_ij = exp(C_ij + u_i + v_j)` for the iterations
/// from `start` (1-based) on. The first has `u_i = −max_j C_ij` and `v = 0`, so that every row
/// of `K` holds a 1 and, through the dustbin row (all α), every column too.
#[derive(Debug, Clone)]
pub(super) struct Frame {
    pub start: usize,
    pub u: Vec<f64>,
    pub v: Vec<f64>,
}

/// One item of [`forward_item`]: the couplings `c` (`[m+1, n+1]`, the scores with the
/// dustbins), the frames, the row scalings `a^t` (t = 1..T, `[T, m+1]`) and the column
/// scalings `b^t` (t = 0..T, `[T+1, n+1]`, `b^0 = 1`), each in the frame of iteration t
/// (the first iteration of a frame reads `b^{t−1} = 1`: the absorbed one).
#[derive(Debug)]
pub(super) struct ScaledItem {
    pub c: Vec<f64>,
    pub frames: Vec<Frame>,
    pub a: Vec<f64>,
    pub b: Vec<f64>,
}

impl ScaledItem {
    /// Buffers for an item of `[m, n]` scores and `iters` iterations.
    pub(super) fn new([m, n, iters]: [usize; 3]) -> Self {
        let (m1, n1) = (m + 1, n + 1);
        ScaledItem {
            c: vec![0f64; m1 * n1],
            frames: Vec::new(),
            a: vec![0f64; iters * m1],
            b: vec![0f64; (iters + 1) * n1],
        }
    }
}

/// `K = exp(C + u + v)` of a frame (`[m+1, n+1]`), with the vectorised exp (0 below e^−708:
/// −1e6-masked entries carry no mass); the forward and the backward both form it here, so the
/// two agree bit for bit.
#[inline(always)]
pub(super) fn kernel_matrix(c: &[f64], frame: &Frame, k: &mut [f64]) {
    let n1 = frame.v.len();
    for ((k_row, c_row), &ui) in k.chunks_exact_mut(n1).zip(c.chunks_exact(n1)).zip(&frame.u) {
        for ((kv, &cv), &vj) in k_row.iter_mut().zip(c_row).zip(&frame.v) {
            *kv = exp_f64(cv + ui + vj);
        }
    }
}

/// The marginals `(μ, ν)` of the real rows and columns and of the dustbins.
pub(super) fn marginals(m: usize, n: usize) -> ([f64; 2], [f64; 2]) {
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

/// Entry `(i, j)` of the couplings `[m+1, n+1]`: the score, or the slack score `alpha` in
/// the dustbin row and column.
#[inline(always)]
fn coupling(src: &[f32], alpha: f64, [m, n]: [usize; 2], [i, j]: [usize; 2]) -> f64 {
    if i < m && j < n { f64::from(src[i * n + j]) } else { alpha }
}

/// One item's forward: fills `item` and `out` (`C + u^T + v^T + ln(m+n)`, the reference's
/// `log((m+n)·P)`, with `u^T = ũ + ln a^T`, `v^T = ṽ + ln b^T` of the last frame); false when
/// a scaling leaves `[1/LIMIT, LIMIT]` or is not finite.
#[multiversion(targets("x86_64+avx512f+avx2+fma", "x86_64+avx2+fma", "aarch64+neon"))]
pub(super) fn forward_item(
    src: &[f32],
    alpha: f64,
    [m, n, iters]: [usize; 3],
    item: &mut ScaledItem,
    out: &mut [f32],
) -> bool {
    let (m1, n1) = (m + 1, n + 1);
    let ([mu, mu_bin], [nu, nu_bin]) = marginals(m, n);
    let ScaledItem { c, frames, a, b } = item;
    for (r, cv) in c.iter_mut().enumerate() {
        *cv = coupling(src, alpha, [m, n], [r / n1, r % n1]);
    }
    // NaN is skipped by max and then poisons its scalings, which sends the call to the log
    // domain and then to the reference (which propagates it)
    let u0 = c.chunks_exact(n1).map(|row| -row.iter().copied().fold(f64::NEG_INFINITY, f64::max));
    frames.clear();
    frames.push(Frame { start: 1, u: u0.collect(), v: vec![0f64; n1] });
    let mut k = vec![0f64; m1 * n1];
    kernel_matrix(c, &frames[0], &mut k);
    b[..n1].fill(1.0);
    let (ones, mut kta) = (vec![1f64; n1], vec![0f64; n1]);
    let inside = |v: &f64| v.is_finite() && *v > 1.0 / SCALING_LIMIT && *v < SCALING_LIMIT;
    let small = |v: &f64| *v > 1.0 / ABSORB_LIMIT && *v < ABSORB_LIMIT;
    for t in 1..=iters {
        let frame_start = frames.last().expect("a frame").start;
        let (done, rest) = b.split_at_mut(t * n1);
        let b_prev = if t == frame_start { &ones[..] } else { &done[(t - 1) * n1..] };
        let a_t = &mut a[(t - 1) * m1..t * m1];
        for (i, ai) in a_t.iter_mut().enumerate() {
            *ai = if i < m { mu } else { mu_bin } / dot(&k[i * n1..(i + 1) * n1], b_prev);
        }
        kta.fill(0.0);
        for (i, &ai) in a_t.iter().enumerate() {
            for (acc, &kv) in kta.iter_mut().zip(&k[i * n1..(i + 1) * n1]) {
                *acc += kv * ai;
            }
        }
        let b_t = &mut rest[..n1];
        for (j, (bj, &s)) in b_t.iter_mut().zip(&kta).enumerate() {
            *bj = if j < n { nu } else { nu_bin } / s;
        }
        if !a_t.iter().chain(b_t.iter()).all(inside) {
            return false;
        }
        if t < iters && !a_t.iter().chain(b_t.iter()).all(small) {
            let last = frames.last().expect("a frame");
            let u = last.u.iter().zip(a_t.iter()).map(|(u, a)| u + a.ln()).collect();
            let v = last.v.iter().zip(b_t.iter()).map(|(v, b)| v + b.ln()).collect();
            frames.push(Frame { start: t + 1, u, v });
            kernel_matrix(c, frames.last().expect("a frame"), &mut k);
        }
    }
    let log_total = ((m + n) as f64).ln();
    let last = frames.last().expect("a frame");
    let lu: Vec<f64> = a[(iters - 1) * m1..].iter().zip(&last.u).map(|(a, u)| u + a.ln()).collect();
    let lv: Vec<f64> = b[iters * n1..].iter().zip(&last.v).map(|(b, v)| v + b.ln()).collect();
    for i in 0..m1 {
        for j in 0..n1 {
            out[i * n1 + j] = (c[i * n1 + j] + lu[i] + lv[j] + log_total) as f32;
        }
    }
    true
}

/// A log-domain sum `Σ_j e^(x_j)` computed as `e^h · Σ_j e^(x_j − h)` is trusted only while
/// `Σ_j e^(x_j − h)` stays in `[1/SUM_LIMIT, SUM_LIMIT]` (far from f64's underflow, where its
/// relative precision would go); outside, it is recomputed with `h` the exact maximum.
const SUM_LIMIT: f64 = 1e250;

/// `ln Σ_j e^(x_j)` of `x = row + shift` (`shift` per entry), with the guess `h` for the
/// result's scale: one exp per entry when the guess holds, the exact maximum otherwise.
#[inline(always)]
fn lse_row(row: &[f64], shift: &[f64], h: f64) -> f64 {
    let sum = lse_sum(row, shift, h);
    if sum > 1.0 / SUM_LIMIT && sum < SUM_LIMIT {
        return h + sum.ln();
    }
    let h = row.iter().zip(shift).map(|(c, s)| c + s).fold(f64::NEG_INFINITY, f64::max);
    h + lse_sum(row, shift, h).ln()
}

/// `Σ_j e^(row_j + shift_j − h)` in eight independent lanes (so it vectorises).
#[inline(always)]
fn lse_sum(row: &[f64], shift: &[f64], h: f64) -> f64 {
    const LANES: usize = 8;
    let mut acc = [0f64; LANES];
    let (cr, cs) = (row.chunks_exact(LANES), shift.chunks_exact(LANES));
    let tail: f64 =
        cr.remainder().iter().zip(cs.remainder()).map(|(c, s)| exp_f64(c + s - h)).sum();
    for (r, s) in cr.zip(cs) {
        for l in 0..LANES {
            acc[l] += exp_f64(r[l] + s[l] - h);
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// One item's forward in the log domain, for scores whose scalings leave the exp domain's
/// range: `c` (`[m+1, n+1]`, the couplings with the dustbins), `u` (`[T, m+1]`) and `v`
/// (`[T+1, n+1]`, `v^0 = 0`) the potentials of every iteration, `u^t_i = ln μ_i − LSE_j(C_ij +
/// v^{t−1}_j)`, `v^t_j = ln ν_j − LSE_i(C_ij + u^t_i)`, and `out = C + u^T + v^T + ln(m+n)`
/// (the same as [`forward_item`]'s, `u = ũ + ln a`, `v = ṽ + ln b`). Each log-sum-exp is
/// scaled by the previous iteration's potential, under which every entry is a plan entry
/// (≤ 1), so it costs one exp per entry. False when a potential is not finite (NaN or ±inf
/// scores).
#[multiversion(targets("x86_64+avx512f+avx2+fma", "x86_64+avx2+fma", "aarch64+neon"))]
pub(super) fn forward_item_log(
    src: &[f32],
    alpha: f64,
    [m, n, iters]: [usize; 3],
    c: &mut [f64],
    u: &mut [f64],
    v: &mut [f64],
    out: &mut [f32],
) -> bool {
    let (m1, n1) = (m + 1, n + 1);
    let ([mu, mu_bin], [nu, nu_bin]) = marginals(m, n);
    let (ln_mu, ln_nu) = (
        |i: usize| if i < m { mu } else { mu_bin }.ln(),
        |j: usize| if j < n { nu } else { nu_bin }.ln(),
    );
    for (r, cv) in c.iter_mut().enumerate() {
        *cv = coupling(src, alpha, [m, n], [r / n1, r % n1]);
    }
    v[..n1].fill(0.0);
    let mut col_sum = vec![0f64; n1];
    for t in 0..iters {
        let (done, rest) = u.split_at_mut(t * m1);
        let u_t = &mut rest[..m1];
        let v_prev = &v[t * n1..(t + 1) * n1];
        for (i, ui) in u_t.iter_mut().enumerate() {
            let row = &c[i * n1..(i + 1) * n1];
            // the previous potential scales the sum; none at the first iteration: the max
            let h = if t == 0 {
                row.iter().zip(v_prev).map(|(c, s)| c + s).fold(f64::NEG_INFINITY, f64::max)
            } else {
                -done[(t - 1) * m1 + i]
            };
            *ui = ln_mu(i) - lse_row(row, v_prev, h);
        }
        // columns: Σ_i e^(C_ij + u_i + v^{t−1}_j), every entry a plan entry of the row update
        col_sum.fill(0.0);
        for (i, &ui) in u_t.iter().enumerate() {
            let row = &c[i * n1..(i + 1) * n1];
            for ((s, &cv), &vj) in col_sum.iter_mut().zip(row).zip(v_prev) {
                *s += exp_f64(cv + ui + vj);
            }
        }
        let (prev, next) = v.split_at_mut((t + 1) * n1);
        let v_prev = &prev[t * n1..];
        for (j, vj) in next[..n1].iter_mut().enumerate() {
            let sum = col_sum[j];
            let lse = if sum > 1.0 / SUM_LIMIT && sum < SUM_LIMIT {
                sum.ln() - v_prev[j]
            } else {
                // a column whose mass the scaling lost: its exact maximum, strided
                let x = |i: usize| c[i * n1 + j] + u_t[i];
                let h = (0..m1).map(x).fold(f64::NEG_INFINITY, f64::max);
                h + (0..m1).map(|i| exp_f64(x(i) - h)).sum::<f64>().ln()
            };
            *vj = ln_nu(j) - lse;
        }
    }
    if !u.iter().chain(v.iter()).all(|p| p.is_finite()) {
        return false;
    }
    let log_total = ((m + n) as f64).ln();
    let (u_last, v_last) = (&u[(iters - 1) * m1..], &v[iters * n1..]);
    for i in 0..m1 {
        for j in 0..n1 {
            out[i * n1 + j] = (c[i * n1 + j] + u_last[i] + v_last[j] + log_total) as f32;
        }
    }
    true
}
