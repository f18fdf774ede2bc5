//! The host kernel: every query row one pass over the keys stored transposed.

use burn::prelude::*;
use multiversion::multiversion;
use rayon::prelude::*;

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
    let scale = scale as f32;
    let mut out = vec![0f32; b * l * d];
    out.par_chunks_mut((l * d).max(1)).enumerate().for_each(|(bi, out)| {
        let qb = &qs[bi * l * d..(bi + 1) * l * d];
        let (kb, vb) = (&ks[bi * s * d..(bi + 1) * s * d], &vs[bi * s * d..(bi + 1) * s * d]);
        attend_sample(qb, kb, vb, out, [l, s, d, num_head], scale);
    });
    Tensor::<3>::from_data(TensorData::new(out, [b, l, d]), &device)
}

/// One sample's attention, all heads (see [`attention_host`]); compiled for AVX-512 and AVX2
/// besides the baseline, picked at run time. Keys and values are transposed per head
/// (`[hd, S]`) so the scores, the exp and the weighted sums run along contiguous rows.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn attend_sample(q: &[f32], k: &[f32], v: &[f32], out: &mut [f32], dims: [usize; 4], scale: f32) {
    let [l, s, d, num_head] = dims;
    let hd = d / num_head;
    let mut kt = vec![0f32; hd * s];
    let mut vt = vec![0f32; hd * s];
    let mut scores = vec![0f32; s];
    for h in 0..num_head {
        for j in 0..s {
            for c in 0..hd {
                kt[c * s + j] = k[j * d + h * hd + c];
                vt[c * s + j] = v[j * d + h * hd + c];
            }
        }
        for i in 0..l {
            let qi = &q[i * d + h * hd..i * d + (h + 1) * hd];
            scores.fill(0.0);
            for (c, &qc) in qi.iter().enumerate() {
                let qc = qc * scale;
                for (sc, &kv) in scores.iter_mut().zip(&kt[c * s..(c + 1) * s]) {
                    *sc += qc * kv;
                }
            }
            let max = lanes(&scores, &scores, f32::NEG_INFINITY, |m, x, _| m.max(x), f32::max);
            for sc in scores.iter_mut() {
                *sc = exp_non_positive(*sc - max);
            }
            let inv = 1.0 / lanes(&scores, &scores, 0.0, |a, x, _| a + x, |a, b| a + b);
            let oi = &mut out[i * d + h * hd..i * d + (h + 1) * hd];
            for (c, o) in oi.iter_mut().enumerate() {
                let vc = &vt[c * s..(c + 1) * s];
                *o = inv * lanes(&scores, vc, 0.0, |a, p, v| a + p * v, |a, b| a + b);
            }
        }
    }
}
