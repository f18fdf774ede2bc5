//! The backward pass of [`super::train`]: per head and query row, the probabilities `P`
//! recomputed from the kept max and 1/Σ, the same dropout multipliers `M` drawn again, and
//! with `P' = P ⊙ M`, `O = P' V`:
//! `dV = P'ᵀ dO`, `dP = (dO Vᵀ) ⊙ M`, `dS = P ⊙ (dP − rowsum(P ⊙ dP))`,
//! `dQ = scale · dS K`, `dK = scale · dSᵀ Q`.

use std::sync::Arc;

use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops};
use multiversion::multiversion;
use rayon::prelude::*;

use super::host::{Dims, HeadRows, head_inputs, probabilities};
use super::train::AttentionTape;
use crate::dropout::DropMask;
use crate::flex::{contiguous, flex_from_vec, host_f32};
use crate::math::lanes;

/// The autodiff op of [`super::train::attention_train`] (parents: q, k, v).
#[derive(Debug)]
pub(super) struct AttentionBackward;

impl Backward<Flex, 3> for AttentionBackward {
    type State = Arc<AttentionTape>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_q, node_k, node_v] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let tape = ops.state;
        let (dq, dk, dv) = backward_host(&tape, host_f32(&grad));
        let Dims { b, l, s, d, .. } = tape.dims;
        for (node, g, rows) in [(node_q, dq, l), (node_k, dk, s), (node_v, dv, s)] {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, flex_from_vec(g, vec![b, rows, d]));
            }
        }
    }
}

/// The gradients of q, k and v (`[B, L, D]`, `[B, S, D]`, `[B, S, D]`) for the output's `dout`;
/// 0 on the rows a masked call did not compute or read.
pub(crate) fn backward_host(tape: &AttentionTape, dout: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let dims = tape.dims;
    let Dims { b, l, s, d, h } = dims;
    let hd = dims.hd();
    let (q, k, v) = (host_f32(&tape.q), host_f32(&tape.k), host_f32(&tape.v));
    let heads: Vec<[Vec<f32>; 3]> = (0..b * h)
        .into_par_iter()
        .map(|bh| {
            let (bi, hi) = (bh / h, bh % h);
            let rows = HeadRows::of(tape.valid.as_ref(), bi, l, s);
            let (qh, kt, vt) = head_inputs((q, k, v), dims, (bi, hi), tape.scale, rows.keys);
            let mut doh = vec![0f32; l * hd];
            for i in 0..l {
                let src = (bi * l + i) * d + hi * hd;
                doh[i * hd..(i + 1) * hd].copy_from_slice(&dout[src..src + hd]);
            }
            let n = rows.key_count(s);
            let (mut dq, mut dkt, mut dvt) =
                (vec![0f32; l * hd], vec![0f32; hd * n], vec![0f32; hd * n]);
            let saved = (&tape.max[bh * l..(bh + 1) * l], &tape.inv[bh * l..(bh + 1) * l]);
            head_backward(
                (&qh, &kt, &vt, &doh),
                saved,
                ([l, s, hd], tape.scale),
                (tape.mask, (bh * l) as u64, rows),
                (&mut dq, &mut dkt, &mut dvt),
            );
            [dq, dkt, dvt]
        })
        .collect();
    let mut dq = vec![0f32; b * l * d];
    let (mut dk, mut dv) = (vec![0f32; b * s * d], vec![0f32; b * s * d]);
    for (bh, [dqh, dkt, dvt]) in heads.into_iter().enumerate() {
        let (bi, hi) = (bh / h, bh % h);
        for i in 0..l {
            let dst = (bi * l + i) * d + hi * hd;
            dq[dst..dst + hd].copy_from_slice(&dqh[i * hd..(i + 1) * hd]);
        }
        let rows = HeadRows::of(tape.valid.as_ref(), bi, l, s);
        let n = rows.key_count(s);
        for jj in 0..n {
            let j = rows.keys.map_or(jj, |keys| keys[jj] as usize);
            let dst = (bi * s + j) * d + hi * hd;
            for c in 0..hd {
                dk[dst + c] = dkt[c * n + jj];
                dv[dst + c] = dvt[c * n + jj];
            }
        }
    }
    (dq, dk, dv)
}

/// One head: `dq` (`[L, hd]`, unscaled queries' gradient), `dkt`, `dvt` (`[hd, S']`,
/// transposed, the keys read) from the scaled queries, the transposed keys and values and
/// `dO` (`[L, hd]`). A masked key's `dP` is 0 (its value is), so the softmax's row sum runs
/// over the keys read alone.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn head_backward(
    (qh, kt, vt, dout): (&[f32], &[f32], &[f32], &[f32]),
    (max, inv): (&[f32], &[f32]),
    ([l, s, hd], scale): ([usize; 3], f32),
    (mask, row0, rows): (DropMask, u64, HeadRows),
    (dq, dkt, dvt): (&mut [f32], &mut [f32], &mut [f32]),
) {
    let n = rows.key_count(s);
    let (mut p, mut keep, mut dp) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    let mut full = vec![0f32; s];
    for i in 0..l {
        if !rows.query(i) {
            continue;
        }
        let qi = &qh[i * hd..(i + 1) * hd];
        let doi = &dout[i * hd..(i + 1) * hd];
        probabilities(qi, kt, &mut p, Some((max[i], inv[i])), rows.masked_keys);
        rows.keep(mask, row0 + i as u64, &mut full, &mut keep);
        // dP' = dO Vᵀ, and dV += P'ᵀ dO
        dp.fill(0.0);
        for (c, &g) in doi.iter().enumerate() {
            let (vc, dvc) = (&vt[c * n..(c + 1) * n], &mut dvt[c * n..(c + 1) * n]);
            for j in 0..n {
                dp[j] += g * vc[j];
                dvc[j] += g * p[j] * keep[j];
            }
        }
        // through the dropout, then the softmax
        for (dpj, &kj) in dp.iter_mut().zip(&keep) {
            *dpj *= kj;
        }
        let row = lanes(&p, &dp, 0.0, |a, x, y| a + x * y, |a, b| a + b);
        for (dpj, &pj) in dp.iter_mut().zip(&p) {
            *dpj = pj * (*dpj - row);
        }
        // dQ = scale·dS K, dK += dSᵀ (scale·Q)
        for (c, &qc) in qi.iter().enumerate() {
            let (kc, dkc) = (&kt[c * n..(c + 1) * n], &mut dkt[c * n..(c + 1) * n]);
            dq[i * hd + c] = scale * lanes(&dp, kc, 0.0, |a, x, y| a + x * y, |a, b| a + b);
            for (dk, &ds) in dkc.iter_mut().zip(&dp) {
                *dk += qc * ds;
            }
        }
    }
}
