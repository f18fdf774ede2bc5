//! The training kernel (flex autodiff): `Drop(fc2(Drop(GELU(fc1(x)))))` in token chunks, the
//! two dropouts fused in, tracked through [`super::backward::MlpBackward`].
//!
//! The reference composition keeps four `[tokens, hidden]` tensors for its backward (the fine
//! pixel tokens of one KITTI sample: 19392 × 1024, 79 MB each, per block), draws one of them
//! from Burn's ChaCha generator for the dropout, and runs GELU as a scalar `erff`. Here only
//! the input is kept: the backward recomputes each chunk's hidden activation.

use std::sync::Arc;

use burn::nn::{Dropout, Linear};
use burn::prelude::*;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;
use multiversion::multiversion;
use nalgebra::{DMatrixView, DMatrixViewMut};
use rayon::prelude::*;

use super::host::gelu;
use crate::dropout::DropMask;
use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff};

/// Tokens per work item, as in the inference kernel: the `[rows, hidden]` activation stays
/// in L2 between the GEMMs.
pub(super) const CHUNK_ROWS: usize = 128;

/// What the backward pass needs: the input, the weights and fc1's bias (contiguous), the two masks
/// (hidden, output), `[tokens, width, hidden]` and the input's shape.
#[derive(Debug)]
pub(super) struct MlpTape {
    pub(super) x: FlexTensor,
    pub(super) w1: FlexTensor,
    pub(super) b1: FlexTensor,
    pub(super) w2: FlexTensor,
    pub(super) masks: [DropMask; 2],
    pub(super) dims: [usize; 3],
    /// `[B, L, D]`.
    pub(super) x_shape: [usize; 3],
}

/// `C[m, n] = A[m, k] · B[k, n] + beta · C` with element strides `(row, column)` for A and B
/// (C row-major), so transposed operands are read in place (nalgebra hands strided views to
/// `matrixmultiply`).
pub(super) fn gemm(
    [m, k, n]: [usize; 3],
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    let a = DMatrixView::from_slice_with_strides(a, m, k, rsa, csa);
    let b = DMatrixView::from_slice_with_strides(b, k, n, rsb, csb);
    let mut c = DMatrixViewMut::from_slice_with_strides_mut(&mut c[..m * n], m, n, n, 1);
    c.gemm(1.0, &a, &b, beta);
}

/// `z ← z + b1` and `g = GELU(z) ⊙ M1` row by row for one chunk's `[rows, hidden]`
/// pre-activations (the mask drawn per token from `row0`); the forward and the backward's
/// recomputation both run it, so the two agree bit for bit.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn activation(z: &mut [f32], g: &mut [f32], b1: &[f32], mask: DropMask, row0: usize) {
    let hidden = b1.len();
    let mut keep = vec![0f32; hidden];
    for (r, (zr, gr)) in z.chunks_exact_mut(hidden).zip(g.chunks_exact_mut(hidden)).enumerate() {
        mask.row((row0 + r) as u64, &mut keep);
        for (((zv, gv), &b), &k) in zr.iter_mut().zip(gr.iter_mut()).zip(b1).zip(&keep) {
            *zv += b;
            *gv = gelu(*zv) * k;
        }
    }
}

/// The forward on host slices (`x`: `[tokens, D]`, `w1`: `[D, H]`, `w2`: `[H, D]`).
pub(super) fn forward_host(
    x: &[f32],
    [(w1, b1), (w2, b2)]: [(&[f32], &[f32]); 2],
    [tokens, d, hidden]: [usize; 3],
    [mask_h, mask_y]: [DropMask; 2],
) -> Vec<f32> {
    let mut out = vec![0f32; tokens * d];
    out.par_chunks_mut(CHUNK_ROWS * d).enumerate().for_each(|(chunk, y)| {
        let rows = y.len() / d;
        let row0 = chunk * CHUNK_ROWS;
        let x = &x[row0 * d..(row0 + rows) * d];
        let (mut z, mut g) = (vec![0f32; rows * hidden], vec![0f32; rows * hidden]);
        gemm([rows, d, hidden], x, (d, 1), w1, (hidden, 1), 0.0, &mut z);
        activation(&mut z, &mut g, b1, mask_h, row0);
        gemm([rows, hidden, d], &g, (hidden, 1), w2, (d, 1), 0.0, y);
        let mut keep = vec![0f32; d];
        for (r, yr) in y.chunks_exact_mut(d).enumerate() {
            mask_y.row((row0 + r) as u64, &mut keep);
            for ((v, &b), &k) in yr.iter_mut().zip(b2).zip(&keep) {
                *v = (*v + b) * k;
            }
        }
    });
    out
}

/// [`super::mlp_gelu`] on flex autodiff; `None` on any other device, for empty inputs or
/// linears without a bias.
///
/// # Shapes
/// - `x`: `[B, L, D]`
/// - output: `[B, L, D]`
pub(super) fn mlp_gelu_train(
    x: &Tensor<3>,
    fc1: &Linear,
    fc2: &Linear,
    dropout: &Dropout,
) -> Option<Tensor<3>> {
    let device = x.device();
    let [b, l, d] = x.dims();
    let [d_in, hidden] = fc1.weight.dims();
    if b * l * d * hidden == 0 || !is_flex_autodiff(&device) {
        return None;
    }
    let (b1, b2) = (fc1.bias.as_ref()?, fc2.bias.as_ref()?);
    assert_eq!(d_in, d, "mlp_gelu: fc1 expects width {d_in}, input has {d}");
    assert_eq!(fc2.weight.dims(), [hidden, d], "mlp_gelu: fc2 must map {hidden} → {d}");
    let mask = DropMask::of(dropout, &device);
    let linears = [(fc1.weight.val(), b1.val()), (fc2.weight.val(), b2.val())];
    Some(mlp_gelu_train_masked(x, linears, [mask, mask.next()]))
}

/// [`mlp_gelu_train`] with given masks (hidden, output) and the linears' `(weight, bias)`.
pub(super) fn mlp_gelu_train_masked(
    x: &Tensor<3>,
    [(w1, b1), (w2, b2)]: [(Tensor<2>, Tensor<1>); 2],
    masks: [DropMask; 2],
) -> Tensor<3> {
    let [b, l, d] = x.dims();
    let [_, hidden] = w1.dims();
    let x_ad = into_ad(x.clone());
    let (w1_ad, b1_ad, w2_ad, b2_ad) = (into_ad(w1), into_ad(b1), into_ad(w2), into_ad(b2));
    let host = |t: &crate::flex::AdTensor| contiguous(t.primitive());
    let (xc, w1c, b1c, w2c, b2c) =
        (host(&x_ad), host(&w1_ad), host(&b1_ad), host(&w2_ad), host(&b2_ad));
    let dims = [b * l, d, hidden];
    let out = forward_host(
        host_f32(&xc),
        [(host_f32(&w1c), host_f32(&b1c)), (host_f32(&w2c), host_f32(&b2c))],
        dims,
        masks,
    );
    let out = flex_from_vec(out, vec![b, l, d]);
    let parents = [x_ad.node(), w1_ad.node(), b1_ad.node(), w2_ad.node(), b2_ad.node()];
    let tracked = match super::backward::MlpBackward
        .prepare::<NoCheckpointing>(parents)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (x_shape, x) = ([b, l, d], xc);
            let tape = MlpTape { x, w1: w1c, b1: b1c, w2: w2c, masks, dims, x_shape };
            prep.finish(Arc::new(tape), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    from_ad(tracked)
}
