//! The host kernel: every query row one pass over the keys stored transposed, with an
//! optional dropout of the probabilities (the training kernel's forward, `super::train`).

use burn::prelude::*;
use multiversion::multiversion;
use rayon::prelude::*;

use crate::dropout::DropMask;
use crate::math::{exp_non_positive, lanes};

/// Multi-head softmax attention `softmax(q_h k_hᵀ · scale) v_h` on the host, for inference on
/// a CPU device, taking and returning the heads packed in the last dim (`[B, L, H·hd]`).
///
/// The fine stage's blocks have 8 heads of width 8: Burn's fused attention then runs 808 tiny
/// GEMMs per block (the gain is in `crates/kernels/README.md`). Here each
/// query row is one pass over the keys stored transposed (`[hd, S]`, so every step is a
/// vectorised row operation), with the exp evaluated after the max shift.
///
/// # Shapes
/// - `q`: `[B, L, H·hd]`, `k`, `v`: `[B, S, H·hd]`
/// - output: `[B, L, H·hd]`
pub(crate) fn attention_host(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    num_head: usize,
    scale: f64,
) -> Tensor<3> {
    let [b, l, d] = q.dims();
    let [_, s, _] = k.dims();
    assert_eq!(k.dims(), [b, s, d], "attention_host: key shape {:?}", k.dims());
    assert_eq!(v.dims(), [b, s, d], "attention_host: value shape {:?}", v.dims());
    assert!(num_head > 0 && d % num_head == 0, "attention_host: width {d} over {num_head} heads");
    let device = q.device();
    let host = |t: Tensor<3>| t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
    let (qs, ks, vs) = (host(q), host(k), host(v));
    let dims = Dims { b, l, s, d, h: num_head };
    let none = DropMask::new(0.0, 0);
    let (out, _, _) = forward_host((&qs, &ks, &vs), dims, scale as f32, none, None);
    Tensor::<3>::from_data(TensorData::new(out, [b, l, d]), &device)
}

/// Sizes of one call: batch, query rows, key rows, width, heads.
#[derive(Debug, Clone, Copy)]
pub(super) struct Dims {
    pub b: usize,
    pub l: usize,
    pub s: usize,
    pub d: usize,
    pub h: usize,
}

impl Dims {
    pub(super) fn hd(&self) -> usize {
        self.d / self.h
    }
}

/// The rows of a masked call (the fine stage's `MaskAttention` in training): the valid query
/// rows (`[B·L]`) and each sample's valid keys, ascending. A masked key's logit is exactly 0
/// and its value 0 (the layer zeroes K and V there), so it enters only the softmax's
/// denominator, as `exp(0 − max)` each, and is never read; a masked query row is not
/// computed (output 0, no gradient).
#[derive(Debug, Clone)]
pub(super) struct Valid {
    pub queries: Vec<bool>,
    pub keys: Vec<Vec<u32>>,
}

/// One head of one sample as the row passes see it: its valid query rows (`None`: all) and
/// valid keys (`None`: all of the `s`), with the count of masked keys.
#[derive(Debug, Clone, Copy)]
pub(super) struct HeadRows<'a> {
    pub queries: Option<&'a [bool]>,
    pub keys: Option<&'a [u32]>,
    pub masked_keys: usize,
}

impl<'a> HeadRows<'a> {
    /// Sample `bi`'s rows of a call with `s` keys.
    pub(super) fn of(valid: Option<&'a Valid>, bi: usize, l: usize, s: usize) -> Self {
        match valid {
            None => HeadRows { queries: None, keys: None, masked_keys: 0 },
            Some(v) => {
                let keys = &v.keys[bi];
                HeadRows {
                    queries: Some(&v.queries[bi * l..(bi + 1) * l]),
                    keys: Some(keys),
                    masked_keys: s - keys.len(),
                }
            }
        }
    }

    /// Whether query row `i` is computed.
    #[inline(always)]
    pub(super) fn query(&self, i: usize) -> bool {
        self.queries.is_none_or(|q| q[i])
    }

    /// The keys read (all `s`, or the valid ones).
    pub(super) fn key_count(&self, s: usize) -> usize {
        self.keys.map_or(s, <[u32]>::len)
    }

    /// Row `row`'s dropout multipliers of the keys read, drawn over all `full.len()` keys so
    /// that a key gets the same multiplier whether or not others are masked.
    #[inline(always)]
    pub(super) fn keep(&self, mask: DropMask, row: u64, full: &mut [f32], keep: &mut [f32]) {
        match self.keys {
            None => mask.row(row, keep),
            Some(keys) => {
                mask.row(row, full);
                for (k, &j) in keep.iter_mut().zip(keys) {
                    *k = full[j as usize];
                }
            }
        }
    }
}

/// Head `h` of sample `bi`: the queries times `scale` (`[L, hd]`), the keys and the values
/// read (all, or `keys`) transposed (`[hd, S']`).
pub(super) fn head_inputs(
    (q, k, v): (&[f32], &[f32], &[f32]),
    dims: Dims,
    (bi, h): (usize, usize),
    scale: f32,
    keys: Option<&[u32]>,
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
    let n = keys.map_or(s, <[u32]>::len);
    let (mut kt, mut vt) = (vec![0f32; hd * n], vec![0f32; hd * n]);
    for jj in 0..n {
        let j = keys.map_or(jj, |keys| keys[jj] as usize);
        let row = (bi * s + j) * d + h * hd;
        for c in 0..hd {
            kt[c * n + jj] = k[row + c];
            vt[c * n + jj] = v[row + c];
        }
    }
    (qh, kt, vt)
}

/// Row `i`'s probabilities of the keys read into `p` from the scaled query and the
/// transposed keys, shifted by `max` and scaled by `inv` when given, else computing and
/// returning them; `masked` more keys of logit 0 count in the max and the sum.
#[inline(always)]
pub(super) fn probabilities(
    qi: &[f32],
    kt: &[f32],
    p: &mut [f32],
    saved: Option<(f32, f32)>,
    masked: usize,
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
            let max = if masked > 0 { max.max(0.0) } else { max };
            for pj in p.iter_mut() {
                *pj = exp_non_positive(*pj - max);
            }
            let sum = lanes(p, p, 0.0, |a, x, _| a + x, |a, b| a + b);
            let sum = if masked > 0 { sum + masked as f32 * exp_non_positive(-max) } else { sum };
            (max, 1.0 / sum)
        }
    };
    for pj in p.iter_mut() {
        *pj *= inv;
    }
    (max, inv)
}

/// One head's forward: `out` (`[L, hd]`), and each row's max and 1/Σ (0 for rows not
/// computed).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn head_forward(
    (qh, kt, vt): (&[f32], &[f32], &[f32]),
    [l, s, hd]: [usize; 3],
    (mask, row0): (DropMask, u64),
    rows: HeadRows,
    out: &mut [f32],
    (max, inv): (&mut [f32], &mut [f32]),
) {
    let n = rows.key_count(s);
    let (mut p, mut keep, mut full) = (vec![0f32; n], vec![0f32; n], vec![0f32; s]);
    for i in 0..l {
        if !rows.query(i) {
            continue;
        }
        let saved = probabilities(&qh[i * hd..(i + 1) * hd], kt, &mut p, None, rows.masked_keys);
        (max[i], inv[i]) = saved;
        // inference passes a mask that keeps everything: no row of ones to draw and multiply
        if !mask.keeps_all() {
            rows.keep(mask, row0 + i as u64, &mut full, &mut keep);
            for (pj, &kj) in p.iter_mut().zip(&keep) {
                *pj *= kj;
            }
        }
        for (c, o) in out[i * hd..(i + 1) * hd].iter_mut().enumerate() {
            *o = lanes(&p, &vt[c * n..(c + 1) * n], 0.0, |a, x, y| a + x * y, |a, b| a + b);
        }
    }
}

/// The forward on host slices: the output `[B, L, D]` and each row's max and 1/Σ
/// (`[B, H, L]`); with `valid`, only its rows (see [`Valid`]).
pub(super) fn forward_host(
    (q, k, v): (&[f32], &[f32], &[f32]),
    dims: Dims,
    scale: f32,
    mask: DropMask,
    valid: Option<&Valid>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Dims { b, l, s, d, h } = dims;
    let hd = dims.hd();
    let heads: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = (0..b * h)
        .into_par_iter()
        .map(|bh| {
            let (bi, hi) = (bh / h, bh % h);
            let rows = HeadRows::of(valid, bi, l, s);
            let (qh, kt, vt) = head_inputs((q, k, v), dims, (bi, hi), scale, rows.keys);
            let (mut out, mut max, mut inv) = (vec![0f32; l * hd], vec![0f32; l], vec![0f32; l]);
            let row0 = (bh * l) as u64;
            let inputs = (&qh[..], &kt[..], &vt[..]);
            head_forward(inputs, [l, s, hd], (mask, row0), rows, &mut out, (&mut max, &mut inv));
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
