//! The backward pass of [`super::train`], per token chunk: the hidden activation recomputed
//! (`z = x W1 + b1`, `g = GELU(z) ⊙ M1`), then with `dŷ = dy ⊙ M2`:
//! `dW2 = gᵀ dŷ`, `db2 = Σ dŷ`, `dz = (dŷ W2ᵀ) ⊙ M1 ⊙ GELU'(z)`, `dW1 = xᵀ dz`, `db1 = Σ dz`,
//! `dx = dz W1ᵀ`.
//!
//! The weight gradients are summed per fixed group of chunks and the groups in order, so the
//! result does not depend on how rayon schedules the work (training runs replay exactly).

use std::sync::Arc;

use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops};
use multiversion::multiversion;
use rayon::prelude::*;

use super::host::erf;
use super::train::{CHUNK_ROWS, MlpTape, Rows, activation};
use crate::dropout::DropMask;
use crate::flex::{contiguous, flex_from_vec, host_f32};
use crate::gemm::gemm;
use crate::math::exp_non_positive;

/// Work groups of the weight gradients (a fixed count: the summation order must not depend
/// on the thread count).
const GROUPS: usize = 16;

/// The autodiff op of [`super::train::mlp_gelu_train`] (parents: x, fc1's weight and bias,
/// fc2's weight and bias).
#[derive(Debug)]
pub(super) struct MlpBackward;

impl Backward<Flex, 5> for MlpBackward {
    type State = Arc<MlpTape>;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w1, node_b1, node_w2, node_b2] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let tape = ops.state;
        let [_, d, hidden] = tape.dims;
        let (dx, [dw1, db1, dw2, db2]) = backward_host(&tape, host_f32(&grad));
        let x_shape = tape.x_shape.to_vec();
        let parts = [
            (node_x, dx, x_shape),
            (node_w1, dw1, vec![d, hidden]),
            (node_b1, db1, vec![hidden]),
            (node_w2, dw2, vec![hidden, d]),
            (node_b2, db2, vec![d]),
        ];
        for (node, g, shape) in parts {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, flex_from_vec(g, shape));
            }
        }
    }
}

/// `dx` and `[dW1, db1, dW2, db2]` for the output's gradient `dy` (`[tokens, D]`); `dx` is 0
/// on the rows the forward did not compute.
pub(super) fn backward_host(tape: &MlpTape, dy: &[f32]) -> (Vec<f32>, [Vec<f32>; 4]) {
    let [n, d, hidden] = tape.dims;
    let (x, w1, b1, w2) =
        (host_f32(&tape.x), host_f32(&tape.w1), host_f32(&tape.b1), host_f32(&tape.w2));
    let rows = &tape.rows;
    let dy = rows.gather(dy, d);
    let chunks = n.div_ceil(CHUNK_ROWS);
    let per_group = chunks.div_ceil(GROUPS).max(1);
    let mut dx = vec![0f32; n * d];
    let groups: Vec<[Vec<f32>; 4]> = dx
        .par_chunks_mut(per_group * CHUNK_ROWS * d)
        .enumerate()
        .map(|(group, dxg)| {
            let mut acc =
                [vec![0f32; d * hidden], vec![0f32; hidden], vec![0f32; hidden * d], vec![0f32; d]];
            for (c, dxc) in dxg.chunks_mut(CHUNK_ROWS * d).enumerate() {
                let row0 = (group * per_group + c) * CHUNK_ROWS;
                let span = row0 * d..row0 * d + dxc.len();
                let chunk = Chunk { x: &x[span.clone()], dy: &dy[span], rows, row0 };
                chunk_backward(chunk, (w1, b1, w2), [d, hidden], tape.masks, dxc, &mut acc);
            }
            acc
        })
        .collect();
    let mut total =
        [vec![0f32; d * hidden], vec![0f32; hidden], vec![0f32; hidden * d], vec![0f32; d]];
    for group in groups {
        for (t, g) in total.iter_mut().zip(group) {
            for (a, b) in t.iter_mut().zip(g) {
                *a += b;
            }
        }
    }
    let [b, l, _] = tape.x_shape;
    (rows.scatter(dx, b * l, d), total)
}

/// One chunk's computed rows of the input and of the output's gradient, from computed row
/// `row0` on.
struct Chunk<'a> {
    x: &'a [f32],
    dy: &'a [f32],
    rows: &'a Rows,
    row0: usize,
}

/// One chunk: writes `dx`, adds to `[dW1, db1, dW2, db2]`.
fn chunk_backward(
    Chunk { x, dy, rows, row0 }: Chunk,
    (w1, b1, w2): (&[f32], &[f32], &[f32]),
    [d, hidden]: [usize; 2],
    [mask_h, mask_y]: [DropMask; 2],
    dx: &mut [f32],
    [dw1, db1, dw2, db2]: &mut [Vec<f32>; 4],
) {
    let n = x.len() / d;
    // dŷ = dy ⊙ M2
    let mut dyp = dy.to_vec();
    let mut keep = vec![0f32; d.max(hidden)];
    for (r, row) in dyp.chunks_exact_mut(d).enumerate() {
        mask_y.row(rows.token(row0 + r), &mut keep[..d]);
        for ((v, &k), acc) in row.iter_mut().zip(&keep[..d]).zip(db2.iter_mut()) {
            *v *= k;
            *acc += *v;
        }
    }
    // z = x W1 + b1 and g = GELU(z) ⊙ M1
    let mut z = vec![0f32; n * hidden];
    gemm([n, d, hidden], x, (d, 1), w1, (hidden, 1), 0.0, &mut z);
    let mut g = vec![0f32; n * hidden];
    activation(&mut z, &mut g, b1, mask_h, rows, row0);
    // dW2 += gᵀ dŷ, then dg = dŷ W2ᵀ
    gemm([hidden, n, d], &g, (1, hidden), &dyp, (d, 1), 1.0, dw2);
    gemm([n, d, hidden], &dyp, (d, 1), w2, (1, d), 0.0, &mut g);
    // dz = dg ⊙ M1 ⊙ GELU'(z), into g
    gelu_backward(&z, &mut g, db1, mask_h, rows, row0);
    // dW1 += xᵀ dz, dx = dz W1ᵀ
    gemm([d, n, hidden], x, (1, d), &g, (hidden, 1), 1.0, dw1);
    gemm([n, hidden, d], &g, (hidden, 1), w1, (1, hidden), 0.0, dx);
}

/// `dg ← dg ⊙ M1 ⊙ GELU'(z)` with `GELU'(z) = Φ(z) + z·φ(z)`, and `db1 += Σ_rows dg`.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn gelu_backward(
    z: &[f32],
    dg: &mut [f32],
    db1: &mut [f32],
    mask: DropMask,
    rows: &Rows,
    row0: usize,
) {
    let hidden = db1.len();
    let inv_sqrt_2pi = 0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2;
    let mut keep = vec![0f32; hidden];
    for (r, (zr, gr)) in z.chunks_exact(hidden).zip(dg.chunks_exact_mut(hidden)).enumerate() {
        mask.row(rows.token(row0 + r), &mut keep);
        for (((&zv, gv), &k), acc) in zr.iter().zip(gr.iter_mut()).zip(&keep).zip(db1.iter_mut()) {
            let cdf = 0.5 * (1.0 + erf(zv * std::f32::consts::FRAC_1_SQRT_2));
            let pdf = inv_sqrt_2pi * exp_non_positive(-0.5 * zv * zv);
            *gv *= k * (cdf + zv * pdf);
            *acc += *gv;
        }
    }
}
