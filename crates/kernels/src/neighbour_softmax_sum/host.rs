//! The host kernel (flex, with or without autodiff): per `(b, n)` block the channel maxima,
//! the exp and the weighted sum over the K neighbours.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use rayon::prelude::*;

use crate::flex::{FusedInputs, flex_from_vec, from_ad, fused_inputs, host_f32, inner};
use crate::math::exp_non_positive;

/// `(res, max, 1/Σ)` per `(b, n)` and channel of [`neighbour_softmax_sum`]'s forward.
pub(super) fn neighbour_softmax_forward(a: &[f32], u: &[f32], k: usize, c: usize) -> [Vec<f32>; 3] {
    let blocks = a.len() / (k * c).max(1);
    let (mut res, mut max, mut inv_sum) =
        (vec![0f32; blocks * c], vec![0f32; blocks * c], vec![0f32; blocks * c]);
    res.par_chunks_mut(c.max(1))
        .zip(max.par_chunks_mut(c.max(1)))
        .zip(inv_sum.par_chunks_mut(c.max(1)))
        .enumerate()
        .for_each(|(blk, ((res, max), inv_sum))| {
            let (a, u) = (&a[blk * k * c..(blk + 1) * k * c], &u[blk * k * c..(blk + 1) * k * c]);
            max.fill(f32::NEG_INFINITY);
            for row in a.chunks_exact(c) {
                for (m, &v) in max.iter_mut().zip(row) {
                    *m = m.max(v);
                }
            }
            inv_sum.fill(0.0);
            res.fill(0.0);
            for (ar, ur) in a.chunks_exact(c).zip(u.chunks_exact(c)) {
                for ((((s, r), &m), &av), &uv) in
                    inv_sum.iter_mut().zip(res.iter_mut()).zip(max.iter()).zip(ar).zip(ur)
                {
                    let e = exp_non_positive(av - m);
                    *s += e;
                    *r += e * uv;
                }
            }
            for (r, s) in res.iter_mut().zip(inv_sum.iter_mut()) {
                *s = 1.0 / *s; // ≥ 1: the max term contributes e^0
                *r *= *s;
            }
        });
    [res, max, inv_sum]
}

/// `res[b, n, c] = Σ_k softmax_k(attn[b, n, ·, c])_k · values[b, n, k, c]` as host loops on
/// flex (with and without autodiff, tracked through
/// [`super::backward::NeighbourSoftmaxBackward`]); `None` on any other device or for K = 0.
///
/// # Shapes
/// - `attn`, `values`: `[B, N, K, C]`
/// - output: `[B, N, C]`
pub(super) fn neighbour_softmax_sum(attn: &Tensor<4>, values: &Tensor<4>) -> Option<Tensor<3>> {
    let dims = attn.dims();
    assert_eq!(values.dims(), dims, "neighbour_softmax_sum: attn and values shapes differ");
    let [b, n, k, c] = dims;
    if k == 0 {
        return None;
    }
    let FusedInputs { a: ac, b: uc, tracked } = fused_inputs(attn, values)?;
    let [res, max, inv_sum] = neighbour_softmax_forward(host_f32(&ac), host_f32(&uc), k, c);
    let out = flex_from_vec(res, vec![b, n, c]);
    let Some((a, u)) = tracked else {
        return Some(inner(out));
    };
    let out = match super::backward::NeighbourSoftmaxBackward
        .prepare::<NoCheckpointing>([a.node(), u.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            prep.finish((ac, uc, out.clone(), Arc::new([max, inv_sum]), dims), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Some(from_ad(out))
}
