//! The training kernel (flex autodiff): the host kernel's row passes with the dropout of the
//! probabilities fused in, tracked through [`super::backward::AttentionBackward`].
//!
//! The reference composition materialises the scores, the softmax's intermediates, a
//! Bernoulli tensor from Burn's ChaCha generator and the dropped probabilities, each
//! `[B, H, L, S]` (for one KITTI sample's fine pixel self-attention, 101 × 8 × 192 × 192, i.e.
//! 119 MB each), and its matmuls run 8-wide heads as hundreds of tiny GEMMs. Here only each
//! row's max and 1/Σ are kept; the backward recomputes the probabilities, and the dropout mask
//! comes from a counter-based generator keyed by the row, so both passes draw the same mask
//! without storing it.

use std::sync::Arc;

use burn::nn::Dropout;
use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;
use multiversion::multiversion;
use rayon::prelude::*;

use crate::dropout::DropMask;
use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff};
use crate::math::{exp_non_positive, lanes};

/// Sizes of one call: batch, query rows, key rows, width, heads.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dims {
    pub b: usize,
    pub l: usize,
    pub s: usize,
    pub d: usize,
    pub h: usize,
}

impl Dims {
    pub(crate) fn hd(&self) -> usize {
        self.d / self.h
    }
}

/// What the backward pass needs: the inputs, each row's max and 1/Σ (`[B, H, L]`), the mask.
#[derive(Debug)]
pub(super) struct AttentionTape {
    pub(super) q: FlexTensor,
    pub(super) k: FlexTensor,
    pub(super) v: FlexTensor,
    pub(super) max: Vec<f32>,
    pub(super) inv: Vec<f32>,
    pub(super) mask: DropMask,
    pub(super) dims: Dims,
    pub(super) scale: f32,
}

/// Head `h` of sample `bi`: the queries times `scale` (`[L, hd]`), the keys and the values
/// transposed (`[hd, S]`).
pub(crate) fn head_inputs(
    (q, k, v): (&[f32], &[f32], &[f32]),
    dims: Dims,
    bi: usize,
    h: usize,
    scale: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Dims { l, s, d, .. } = dims;
    let hd = dims.hd();
    let mut qh = vec![0f32; l * hd];
    for i in 0..l {
        let src = &q[(bi * l + i) * d + h * hd..(bi * l + i) * d + (h + 1) * hd];
        for (dst, &x) in qh[i * hd..(i + 1) * hd].iter_mut().zip(src) {
            *dst = x * scale;
        }
    }
    let (mut kt, mut vt) = (vec![0f32; hd * s], vec![0f32; hd * s]);
    for j in 0..s {
        let row = (bi * s + j) * d + h * hd;
        for c in 0..hd {
            kt[c * s + j] = k[row + c];
            vt[c * s + j] = v[row + c];
        }
    }
    (qh, kt, vt)
}

/// Row `i`'s probabilities into `p` from the scaled query and the transposed keys, shifted
/// by `max` and scaled by `inv` when given, else computing and returning them.
#[inline(always)]
pub(crate) fn probabilities(
    qi: &[f32],
    kt: &[f32],
    p: &mut [f32],
    saved: Option<(f32, f32)>,
) -> (f32, f32) {
    let s = p.len();
    p.fill(0.0);
    for (c, &qc) in qi.iter().enumerate() {
        for (pj, &kv) in p.iter_mut().zip(&kt[c * s..(c + 1) * s]) {
            *pj += qc * kv;
        }
    }
    let (max, inv) = match saved {
        Some(mi) => {
            for pj in p.iter_mut() {
                *pj = exp_non_positive(*pj - mi.0);
            }
            mi
        }
        None => {
            let max = lanes(p, p, f32::NEG_INFINITY, |m, x, _| m.max(x), f32::max);
            for pj in p.iter_mut() {
                *pj = exp_non_positive(*pj - max);
            }
            (max, 1.0 / lanes(p, p, 0.0, |a, x, _| a + x, |a, b| a + b))
        }
    };
    for pj in p.iter_mut() {
        *pj *= inv;
    }
    (max, inv)
}

/// One head's forward: `out` (`[L, hd]`), and each row's max and 1/Σ.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn head_forward(
    (qh, kt, vt): (&[f32], &[f32], &[f32]),
    [l, s, hd]: [usize; 3],
    (mask, row0): (DropMask, u64),
    out: &mut [f32],
    max: &mut [f32],
    inv: &mut [f32],
) {
    let (mut p, mut keep) = (vec![0f32; s], vec![0f32; s]);
    for i in 0..l {
        (max[i], inv[i]) = probabilities(&qh[i * hd..(i + 1) * hd], kt, &mut p, None);
        mask.row(row0 + i as u64, &mut keep);
        for (pj, &kj) in p.iter_mut().zip(&keep) {
            *pj *= kj;
        }
        for (c, o) in out[i * hd..(i + 1) * hd].iter_mut().enumerate() {
            *o = lanes(&p, &vt[c * s..(c + 1) * s], 0.0, |a, x, y| a + x * y, |a, b| a + b);
        }
    }
}

/// The forward on host slices: the output `[B, L, D]` and each row's max and 1/Σ
/// (`[B, H, L]`).
pub(crate) fn forward_host(
    (q, k, v): (&[f32], &[f32], &[f32]),
    dims: Dims,
    scale: f32,
    mask: DropMask,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Dims { b, l, s, d, h } = dims;
    let hd = dims.hd();
    let heads: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = (0..b * h)
        .into_par_iter()
        .map(|bh| {
            let (bi, hi) = (bh / h, bh % h);
            let (qh, kt, vt) = head_inputs((q, k, v), dims, bi, hi, scale);
            let (mut out, mut max, mut inv) = (vec![0f32; l * hd], vec![0f32; l], vec![0f32; l]);
            let row0 = (bh * l) as u64;
            head_forward((&qh, &kt, &vt), [l, s, hd], (mask, row0), &mut out, &mut max, &mut inv);
            (out, max, inv)
        })
        .collect();
    let mut out = vec![0f32; b * l * d];
    let (mut max, mut inv) = (Vec::with_capacity(b * h * l), Vec::with_capacity(b * h * l));
    for (bh, (oh, mh, ih)) in heads.into_iter().enumerate() {
        let (bi, hi) = (bh / h, bh % h);
        for i in 0..l {
            out[(bi * l + i) * d + hi * hd..(bi * l + i) * d + (hi + 1) * hd]
                .copy_from_slice(&oh[i * hd..(i + 1) * hd]);
        }
        max.extend(mh);
        inv.extend(ih);
    }
    (out, max, inv)
}

/// [`super::attention`] on flex autodiff with the dropout of `dropout` (when it is in
/// training mode) fused in; `None` on any other device or for empty inputs. The mask's seed
/// is drawn from the device's generator, so `device.seed` makes it reproducible as it does
/// Burn's dropout.
///
/// # Shapes
/// - `q`: `[B, L, H·hd]`, `k`, `v`: `[B, S, H·hd]`
/// - output: `[B, L, H·hd]`
pub(super) fn attention_train(
    (q, k, v): (&Tensor<3>, &Tensor<3>, &Tensor<3>),
    num_head: usize,
    scale: f64,
    dropout: &Dropout,
) -> Option<Tensor<3>> {
    let device = q.device();
    let [b, l, d] = q.dims();
    let [_, s, _] = k.dims();
    if b * l * s * d == 0 || !is_flex_autodiff(&device) {
        return None;
    }
    assert_eq!(k.dims(), [b, s, d], "attention: key shape {:?}", k.dims());
    assert_eq!(v.dims(), [b, s, d], "attention: value shape {:?}", v.dims());
    assert!(num_head > 0 && d % num_head == 0, "attention: width {d} over {num_head} heads");
    let mask = DropMask::of(dropout, &device);
    Some(attention_train_masked((q, k, v), num_head, scale, mask))
}

/// [`attention_train`] with a given mask (flex autodiff tensors, non-empty).
pub(super) fn attention_train_masked(
    (q, k, v): (&Tensor<3>, &Tensor<3>, &Tensor<3>),
    num_head: usize,
    scale: f64,
    mask: DropMask,
) -> Tensor<3> {
    let [b, l, d] = q.dims();
    let [_, s, _] = k.dims();
    let dims = Dims { b, l, s, d, h: num_head };
    let (q_ad, k_ad, v_ad) = (into_ad(q.clone()), into_ad(k.clone()), into_ad(v.clone()));
    let (qc, kc, vc) =
        (contiguous(q_ad.primitive()), contiguous(k_ad.primitive()), contiguous(v_ad.primitive()));
    let scale = scale as f32;
    let (out, max, inv) =
        forward_host((host_f32(&qc), host_f32(&kc), host_f32(&vc)), dims, scale, mask);
    let out = flex_from_vec(out, vec![b, l, d]);
    let tracked = match super::backward::AttentionBackward
        .prepare::<NoCheckpointing>([q_ad.node(), k_ad.node(), v_ad.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let tape = AttentionTape { q: qc, k: kc, v: vc, max, inv, mask, dims, scale };
            prep.finish(Arc::new(tape), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    from_ad(tracked)
}
