//! The backward pass: the product computed again from the kept input, then LeakyReLU, batch
//! norm and the product's gradients (two GEMMs) — each stage's arithmetic as its own kernel's.

use std::sync::Arc;

use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops};
use burn_dispatch::backends::flex::FlexTensor;
use rayon::prelude::*;

use super::host::product;
use crate::batch_norm::host::{lane_sum, per_channel};
use crate::flex::{contiguous, flex_from_vec, host_f32};
use crate::gemm::gemm;

/// Input columns per weight-gradient task (its partial sums are added in task order).
const COLUMNS: usize = 4096;

/// What the backward keeps: the input (shared with whoever else holds it), the small
/// parameters and statistics, and one bit an output element.
#[derive(Debug)]
pub(super) struct ConvBnLeakyTape {
    pub x: FlexTensor,
    pub w: Vec<f32>,
    pub bias: Vec<f32>,
    pub gamma: Vec<f32>,
    pub mean: Vec<f32>,
    pub inv_std: Vec<f32>,
    /// Per output row (`(b, c)`), `N.div_ceil(64)` words: where relu(−v) passed.
    pub mask: Vec<u64>,
    /// 1 − a.
    pub scale: f32,
    /// `[B, Cin, Cout, N]`.
    pub sizes: [usize; 4],
}

/// The autodiff op of [`super::host::conv_bn_leaky_train`]: parents x, weight, bias, γ, β.
#[derive(Debug)]
pub(super) struct ConvBnLeakyBackward;

impl Backward<Flex, 5> for ConvBnLeakyBackward {
    type State = Arc<ConvBnLeakyTape>;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w, node_bias, node_gamma, node_beta] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let t = &*ops.state;
        let [b, cin, cout, n] = t.sizes;
        let xs = host_f32(&t.x);
        let z = product(&t.w, &t.bias, xs, t.sizes);
        let words = n.div_ceil(64);
        // LeakyReLU: g + (−(g·s)) where relu(−v) passed (the leaky_relu kernel's backward)
        let mut g = host_f32(&grad).to_vec();
        if n > 0 {
            g.par_chunks_mut(n).zip(t.mask.par_chunks(words)).for_each(|(row, bits)| {
                for (i, v) in row.iter_mut().enumerate() {
                    if (bits[i / 64] >> (i % 64)) & 1 == 1 {
                        *v += -(*v * t.scale);
                    }
                }
            });
        }
        // batch norm (the batch_norm_train kernel's backward, x̂ from the recomputed input)
        let dims = [b, cout, n];
        let row = |bi: usize, ch: usize| (bi * cout + ch) * n..(bi * cout + ch + 1) * n;
        let sums = per_channel(dims, |bi, ch| {
            let (m, r) = (t.mean[ch], t.inv_std[ch]);
            let (gs, zs) = (&g[row(bi, ch)], &z[row(bi, ch)]);
            (lane_sum(gs, zs, |g, x| g * (x - m) * r), lane_sum(gs, gs, |g, _| g))
        });
        if let Some(node) = node_gamma {
            let gg = sums.iter().map(|v| v.0 as f32).collect();
            grads.register::<Flex>(node.id, flex_from_vec(gg, vec![cout]));
        }
        if let Some(node) = node_beta {
            let gb = sums.iter().map(|v| v.1 as f32).collect();
            grads.register::<Flex>(node.id, flex_from_vec(gb, vec![cout]));
        }
        if node_x.is_none() && node_w.is_none() && node_bias.is_none() {
            return;
        }
        let count = (b * n) as f64;
        let mut dz = g;
        if n > 0 {
            dz.par_chunks_mut(n).zip(z.par_chunks(n)).enumerate().for_each(|(r, (dst, zs))| {
                let ch = r % cout;
                let (m, rs) = (t.mean[ch], t.inv_std[ch]);
                let mean_g = (sums[ch].1 / count) as f32;
                let mean_gx = (sums[ch].0 / count) as f32;
                let scale = t.gamma[ch] * rs;
                for (d, x) in dst.iter_mut().zip(zs) {
                    *d = scale * (*d - mean_g - (x - m) * rs * mean_gx);
                }
            });
        }
        drop(z);
        if let Some(node) = node_bias {
            let db = per_channel(dims, |bi, ch| {
                let gs = &dz[row(bi, ch)];
                (lane_sum(gs, gs, |g, _| g), 0.0)
            });
            let db = db.iter().map(|v| v.0 as f32).collect();
            grads.register::<Flex>(node.id, flex_from_vec(db, vec![cout]));
        }
        if let Some(node) = node_w {
            let dw = weight_gradient(&dz, xs, t.sizes);
            grads.register::<Flex>(node.id, flex_from_vec(dw, vec![cout * cin]));
        }
        if let Some(node) = node_x {
            let mut dx = vec![0f32; b * cin * n];
            input_gradient(&t.w, &dz, t.sizes, &mut dx);
            grads.register::<Flex>(node.id, flex_from_vec(dx, vec![b, cin, n]));
        }
    }
}

/// `Σ_b dz[b] · x[b]ᵀ` (`[Cout, Cin]`), partial products over column blocks summed in order.
pub(crate) fn weight_gradient(dz: &[f32], x: &[f32], [b, cin, cout, n]: [usize; 4]) -> Vec<f32> {
    let tasks: Vec<(usize, usize)> =
        (0..b).flat_map(|bi| (0..n.div_ceil(COLUMNS)).map(move |c| (bi, c * COLUMNS))).collect();
    let partials: Vec<Vec<f32>> = tasks
        .par_iter()
        .map(|&(bi, c0)| {
            let w = COLUMNS.min(n - c0);
            let a = &dz[bi * cout * n + c0..];
            let xt = &x[bi * cin * n + c0..];
            let mut part = vec![0f32; cout * cin];
            gemm([cout, w, cin], a, (n, 1), xt, (1, n), 0.0, &mut part);
            part
        })
        .collect();
    let mut dw = vec![0f32; cout * cin];
    for part in partials {
        dw.iter_mut().zip(part).for_each(|(d, p)| *d += p);
    }
    dw
}

/// `dx[b] = Wᵀ · dz[b]` into `dx` (`[B, Cin, N]`, overwritten), in row blocks of input
/// channels.
pub(crate) fn input_gradient(w: &[f32], dz: &[f32], [_, cin, cout, n]: [usize; 4], dx: &mut [f32]) {
    const ROWS: usize = 16;
    if n == 0 {
        return;
    }
    dx.par_chunks_mut(cin * n).enumerate().for_each(|(bi, dxb)| {
        let dzb = &dz[bi * cout * n..(bi + 1) * cout * n];
        dxb.par_chunks_mut(ROWS * n).enumerate().for_each(|(blk, dst)| {
            let rows = dst.len() / n;
            gemm([rows, cout, n], &w[blk * ROWS..], (1, cin), dzb, (n, 1), 0.0, dst);
        });
    });
}
