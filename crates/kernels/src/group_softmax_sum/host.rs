//! The host kernel (flex, with or without autodiff): the group max, the exp and the
//! weighted sum in two passes over each `(b, c)` row.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use rayon::prelude::*;

use crate::flex::{FusedInputs, flex_from_vec, from_ad, fused_inputs, host_f32, inner};
use crate::math::exp_non_positive;

/// Host result of [`group_softmax_sum`]'s forward, per `(b, c)` row of `g` groups: the sums,
/// and the per-group max and 1/Σexp needed to recompute the weights in the backward.
pub(super) struct GroupSoftmaxRows {
    pub(super) res: Vec<f32>,
    pub(super) max: Vec<f32>,
    pub(super) inv_sum: Vec<f32>,
}

pub(super) fn group_softmax_forward(
    a: &[f32],
    u: &[f32],
    idx: &[usize],
    [b, c, n]: [usize; 3],
    g: usize,
) -> GroupSoftmaxRows {
    let rows = b * c;
    let (mut res, mut max, mut inv_sum) =
        (vec![0f32; rows * g], vec![0f32; rows * g], vec![0f32; rows * g]);
    res.par_chunks_mut(g.max(1))
        .zip(max.par_chunks_mut(g.max(1)))
        .zip(inv_sum.par_chunks_mut(g.max(1)))
        .enumerate()
        .for_each(|(row, ((res, max), inv_sum))| {
            let (a, u) = (&a[row * n..(row + 1) * n], &u[row * n..(row + 1) * n]);
            let idx = &idx[(row / c) * n..(row / c + 1) * n];
            max.fill(f32::NEG_INFINITY);
            for (&gi, &v) in idx.iter().zip(a) {
                max[gi] = max[gi].max(v);
            }
            // shifted logits, then a vectorised exp (every shifted value is ≤ 0)
            let mut e: Vec<f32> = idx.iter().zip(a).map(|(&gi, &v)| v - max[gi]).collect();
            for v in &mut e {
                *v = exp_non_positive(*v);
            }
            let sum = inv_sum; // Σe first, inverted in place below
            sum.fill(0.0);
            for ((&gi, &ev), &uv) in idx.iter().zip(&e).zip(u) {
                sum[gi] += ev;
                res[gi] += ev * uv;
            }
            for (r, s) in res.iter_mut().zip(sum.iter_mut()) {
                // an empty group has no members: its sum stays 0, as scatter-add gives
                *s = if *s > 0.0 { 1.0 / *s } else { 0.0 };
                *r *= *s;
            }
        });
    GroupSoftmaxRows { res, max, inv_sum }
}

fn host_indices(idx: &Tensor<2, Int>, num_groups: usize) -> Vec<usize> {
    let values = idx.to_data().convert::<i64>().try_into_vec::<i64>().expect("i64 indices");
    values
        .into_iter()
        .map(|v| {
            assert!(
                (0..num_groups as i64).contains(&v),
                "group_softmax_sum: index {v} outside 0..{num_groups}"
            );
            v as usize
        })
        .collect()
}

/// `res[b, c, g] = Σ_{n: idx[b, n] = g} softmax(attn[b, c, members of g])_n · values[b, c, n]`
/// as host loops on flex (both with and without autodiff, tracked through
/// [`super::backward::GroupSoftmaxBackward`]); `None` on any other device. Empty groups give 0.
///
/// Replaces the ~10 full-size tensor ops of the scattered softmax and its weighted sum
/// (gathers of the group max and sum, exp, divisions, scatter-adds) and their backward
/// passes with two passes forward and one backward.
///
/// # Shapes
/// - `attn`, `values`: `[B, C, N]`
/// - `idx`: `[B, N]`, entries in `0..num_groups`
/// - output: `[B, C, num_groups]`
pub(super) fn group_softmax_sum(
    attn: &Tensor<3>,
    values: &Tensor<3>,
    idx: &Tensor<2, Int>,
    num_groups: usize,
) -> Option<Tensor<3>> {
    let dims = attn.dims();
    assert_eq!(values.dims(), dims, "group_softmax_sum: attn and values shapes differ");
    assert_eq!(idx.dims(), [dims[0], dims[2]], "group_softmax_sum: idx must be [B, N]");
    let FusedInputs { a: ac, b: uc, tracked } = fused_inputs(attn, values)?;
    let idx = host_indices(idx, num_groups);
    let rows = group_softmax_forward(host_f32(&ac), host_f32(&uc), &idx, dims, num_groups);
    let out = flex_from_vec(rows.res, vec![dims[0], dims[1], num_groups]);
    let Some((a, u)) = tracked else {
        return Some(inner(out));
    };
    let out = match super::backward::GroupSoftmaxBackward
        .prepare::<NoCheckpointing>([a.node(), u.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let state = (
                ac,
                uc,
                Arc::new(idx),
                out.clone(),
                Arc::new(rows.max),
                Arc::new(rows.inv_sum),
                dims,
                num_groups,
            );
            prep.finish(state, out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Some(from_ad(out))
}
