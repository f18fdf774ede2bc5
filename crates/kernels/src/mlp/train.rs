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
use rayon::prelude::*;

use super::host::gelu;
use crate::dropout::DropMask;
use crate::flex::{
    contiguous, flex_from_vec, from_ad, host_f32, into_ad, is_flex_autodiff, true_indices,
};
use crate::gemm::gemm;

/// Tokens per work item, as in the inference kernel: the `[rows, hidden]` activation stays
/// in L2 between the GEMMs.
pub(super) const CHUNK_ROWS: usize = 128;

/// The tokens a call computes: every one in order, or the listed ones (the others' outputs
/// are 0 and get no gradient). Computed row `i` is token [`Rows::token`]`(i)`, whose index also
/// keys its dropout masks, so a token gets the same multipliers whether or not others are
/// skipped.
#[derive(Debug, Clone)]
pub(super) enum Rows {
    /// All `n` tokens.
    All(usize),
    /// These tokens, ascending.
    Listed(Vec<u32>),
}

impl Rows {
    /// The number of computed rows.
    pub(super) fn len(&self) -> usize {
        match self {
            Rows::All(n) => *n,
            Rows::Listed(rows) => rows.len(),
        }
    }

    /// The token of computed row `i`.
    #[inline(always)]
    pub(super) fn token(&self, i: usize) -> u64 {
        match self {
            Rows::All(_) => i as u64,
            Rows::Listed(rows) => u64::from(rows[i]),
        }
    }

    /// The computed rows of a `[tokens, width]` slice, or the slice itself for [`Rows::All`].
    pub(super) fn gather<'a>(
        &self,
        values: &'a [f32],
        width: usize,
    ) -> std::borrow::Cow<'a, [f32]> {
        match self {
            Rows::All(_) => values.into(),
            Rows::Listed(rows) => rows
                .iter()
                .flat_map(|&r| &values[r as usize * width..(r as usize + 1) * width])
                .copied()
                .collect::<Vec<f32>>()
                .into(),
        }
    }

    /// `[tokens, width]` with the computed rows' `values` in place and zeros elsewhere.
    pub(super) fn scatter(&self, values: Vec<f32>, tokens: usize, width: usize) -> Vec<f32> {
        match self {
            Rows::All(_) => values,
            Rows::Listed(rows) => {
                let mut out = vec![0f32; tokens * width];
                for (&r, v) in rows.iter().zip(values.chunks_exact(width)) {
                    out[r as usize * width..(r as usize + 1) * width].copy_from_slice(v);
                }
                out
            }
        }
    }
}

/// What the backward pass needs: the computed rows of the input, the weights and fc1's bias
/// (contiguous), the two masks (hidden, output), `[computed rows, width, hidden]`, which rows
/// those are and the input's shape.
#[derive(Debug)]
pub(super) struct MlpTape {
    pub(super) x: FlexTensor,
    pub(super) w1: FlexTensor,
    pub(super) b1: FlexTensor,
    pub(super) w2: FlexTensor,
    pub(super) masks: [DropMask; 2],
    pub(super) dims: [usize; 3],
    pub(super) rows: Rows,
    /// `[B, L, D]`.
    pub(super) x_shape: [usize; 3],
}

/// `z ← z + b1` and `g = GELU(z) ⊙ M1` row by row for one chunk's `[rows, hidden]`
/// pre-activations (computed rows from `row0` on, each mask drawn by its token); the forward
/// and the backward's recomputation both run it, so the two agree bit for bit.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn activation(
    z: &mut [f32],
    g: &mut [f32],
    b1: &[f32],
    mask: DropMask,
    rows: &Rows,
    row0: usize,
) {
    let hidden = b1.len();
    let mut keep = vec![0f32; hidden];
    for (r, (zr, gr)) in z.chunks_exact_mut(hidden).zip(g.chunks_exact_mut(hidden)).enumerate() {
        mask.row(rows.token(row0 + r), &mut keep);
        for (((zv, gv), &b), &k) in zr.iter_mut().zip(gr.iter_mut()).zip(b1).zip(&keep) {
            *zv += b;
            *gv = gelu(*zv) * k;
        }
    }
}

/// The forward on host slices (`x`: the computed rows, `[rows.len(), D]`; `w1`: `[D, H]`,
/// `w2`: `[H, D]`), returning the computed rows' outputs.
pub(super) fn forward_host(
    x: &[f32],
    [(w1, b1), (w2, b2)]: [(&[f32], &[f32]); 2],
    [_, d, hidden]: [usize; 3],
    [mask_h, mask_y]: [DropMask; 2],
    rows: &Rows,
) -> Vec<f32> {
    let mut out = vec![0f32; rows.len() * d];
    out.par_chunks_mut(CHUNK_ROWS * d).enumerate().for_each(|(chunk, y)| {
        let n = y.len() / d;
        let row0 = chunk * CHUNK_ROWS;
        let x = &x[row0 * d..(row0 + n) * d];
        let (mut z, mut g) = (vec![0f32; n * hidden], vec![0f32; n * hidden]);
        gemm([n, d, hidden], x, (d, 1), w1, (hidden, 1), 0.0, &mut z);
        activation(&mut z, &mut g, b1, mask_h, rows, row0);
        gemm([n, hidden, d], &g, (hidden, 1), w2, (d, 1), 0.0, y);
        let mut keep = vec![0f32; d];
        for (r, yr) in y.chunks_exact_mut(d).enumerate() {
            mask_y.row(rows.token(row0 + r), &mut keep);
            for ((v, &b), &k) in yr.iter_mut().zip(b2).zip(&keep) {
                *v = (*v + b) * k;
            }
        }
    });
    out
}

/// [`super::mlp_gelu`] on flex autodiff, every token or those of `valid` (`[B, L]`) only;
/// `None` on any other device, for empty inputs or linears without a bias.
///
/// # Shapes
/// - `x`: `[B, L, D]`
/// - output: `[B, L, D]`
pub(super) fn mlp_gelu_train(
    x: &Tensor<3>,
    fc1: &Linear,
    fc2: &Linear,
    dropout: &Dropout,
    valid: Option<&Tensor<2, Bool>>,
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
    let rows = match valid {
        None => Rows::All(b * l),
        Some(valid) => {
            assert_eq!(valid.dims(), [b, l], "mlp_gelu: a [{b}, {l}] token mask");
            Rows::Listed(true_indices(valid))
        }
    };
    let mask = DropMask::of(dropout, &device);
    let linears = [(fc1.weight.val(), b1.val()), (fc2.weight.val(), b2.val())];
    Some(mlp_gelu_train_masked(x, linears, [mask, mask.next()], rows))
}

/// [`mlp_gelu_train`] with given masks (hidden, output), the linears' `(weight, bias)` and the
/// rows to compute.
pub(super) fn mlp_gelu_train_masked(
    x: &Tensor<3>,
    [(w1, b1), (w2, b2)]: [(Tensor<2>, Tensor<1>); 2],
    masks: [DropMask; 2],
    rows: Rows,
) -> Tensor<3> {
    let [b, l, d] = x.dims();
    let [_, hidden] = w1.dims();
    let x_ad = into_ad(x.clone());
    let (w1_ad, b1_ad, w2_ad, b2_ad) = (into_ad(w1), into_ad(b1), into_ad(w2), into_ad(b2));
    let host = |t: &crate::flex::AdTensor| contiguous(t.primitive());
    let (xc, w1c, b1c, w2c, b2c) =
        (host(&x_ad), host(&w1_ad), host(&b1_ad), host(&w2_ad), host(&b2_ad));
    let dims = [rows.len(), d, hidden];
    // the tape keeps the computed rows only
    let x_rows = match &rows {
        Rows::All(_) => xc,
        Rows::Listed(_) => {
            let gathered = rows.gather(host_f32(&xc), d).into_owned();
            flex_from_vec(gathered, vec![rows.len(), d])
        }
    };
    let out = forward_host(
        host_f32(&x_rows),
        [(host_f32(&w1c), host_f32(&b1c)), (host_f32(&w2c), host_f32(&b2c))],
        dims,
        masks,
        &rows,
    );
    let out = flex_from_vec(rows.scatter(out, b * l, d), vec![b, l, d]);
    let parents = [x_ad.node(), w1_ad.node(), b1_ad.node(), w2_ad.node(), b2_ad.node()];
    let tracked = match super::backward::MlpBackward
        .prepare::<NoCheckpointing>(parents)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let x_shape = [b, l, d];
            let tape = MlpTape { x: x_rows, w1: w1c, b1: b1c, w2: w2c, masks, dims, rows, x_shape };
            prep.finish(Arc::new(tape), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    from_ad(tracked)
}
