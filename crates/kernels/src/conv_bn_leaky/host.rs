//! The fused forward (flex autodiff): the product, the batch statistics, normalisation and
//! LeakyReLU, with the product's output — the batch norm's input, the largest thing the
//! composition keeps — not kept: the backward computes it again from the input.

use std::sync::Arc;

use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use rayon::prelude::*;

use super::backward::{ConvBnLeakyBackward, ConvBnLeakyTape};
use crate::batch_norm::host::statistics;
use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad};
use crate::gemm::gemm;
use crate::math::relu_passes;

/// Output rows (channels) per product task: a sample's product splits into `Cout / ROWS`
/// independent GEMMs, enough work items for two cores at B = 1.
const ROWS: usize = 16;

/// `z[b] = W · x[b] + bias` into `z` (`[B, Cout, N]`), in row blocks of [`ROWS`] channels.
/// Deterministic: the forward and the backward's recomputation give the same bits.
pub(crate) fn product(
    w: &[f32],
    bias: &[f32],
    x: &[f32],
    [b, cin, cout, n]: [usize; 4],
) -> Vec<f32> {
    let mut z = vec![0f32; b * cout * n];
    if n == 0 {
        return z;
    }
    z.par_chunks_mut(cout * n).enumerate().for_each(|(bi, zb)| {
        let xb = &x[bi * cin * n..(bi + 1) * cin * n];
        zb.par_chunks_mut(ROWS * n).enumerate().for_each(|(blk, dst)| {
            let rows = dst.len() / n;
            let r0 = blk * ROWS;
            gemm([rows, cin, n], &w[r0 * cin..], (cin, 1), xb, (n, 1), 0.0, dst);
            for (row, out) in dst.chunks_mut(n).enumerate() {
                let v = bias[r0 + row];
                out.iter_mut().for_each(|o| *o += v);
            }
        });
    });
    z
}

/// The fused op on flex autodiff (the caller checks the device).
///
/// # Shapes
/// - `x`: `[B, Cin, N]`; `weight`: `[Cout · Cin]` (row-major `[Cout, Cin]`); `bias`, `gamma`,
///   `beta`: `[Cout]`
/// - output: `[B, Cout, N]` (tracked); mean and biased variance `[Cout]` (untracked)
pub(super) fn conv_bn_leaky_train(
    x: &Tensor<3>,
    [weight, bias, gamma, beta]: [&Tensor<1>; 4],
    epsilon: f64,
    slope: f64,
) -> BatchNormTrainOutput<3> {
    let [b, cin, n] = x.dims();
    let cout = bias.dims()[0];
    let device = x.device();
    let x = into_ad(x.clone());
    let params = [weight, bias, gamma, beta].map(|t| into_ad(t.clone()));
    let [w, bias_v, gs, bs] =
        params.each_ref().map(|t| host_f32(&contiguous(t.primitive())).to_vec());
    let xc = contiguous(x.primitive());
    let sizes = [b, cin, cout, n];
    let mut out = product(&w, &bias_v, host_f32(&xc), sizes);
    let dims = [b, cout, n];
    let (mean, variance, mean_f, inv_std) = statistics(&out, dims, epsilon);
    // normalise and LeakyReLU in place, bit for bit `batch_norm_train`'s host kernel then
    // `leaky_relu`'s (`v + relu(−v)·s`, s = 1 − a in f32; a bit where relu(−v) passed)
    let s = (1.0 - slope) as f32;
    let words = n.div_ceil(64);
    let mut mask = vec![0u64; b * cout * words];
    if n > 0 {
        out.par_chunks_mut(n).zip(mask.par_chunks_mut(words)).enumerate().for_each(
            |(r, (dst, bits))| {
                let ch = r % cout;
                let (scale, m, beta) = (gs[ch] * inv_std[ch], mean_f[ch], bs[ch]);
                for (i, d) in dst.iter_mut().enumerate() {
                    let v = (*d - m) * scale + beta;
                    let neg = -v;
                    let passed = relu_passes(neg);
                    let r = if passed { neg } else { 0.0 };
                    *d = v + r * s;
                    bits[i / 64] |= u64::from(passed) << (i % 64);
                }
            },
        );
    }
    let output = flex_from_vec(out, dims.to_vec());
    let stats = |v: &[f64]| {
        let v = v.iter().map(|&u| u as f32).collect();
        Tensor::<1>::from_data(TensorData::new(v, [cout]), &device)
    };
    let (mean_t, var_t) = (stats(&mean), stats(&variance));
    let nodes = [x.node(), params[0].node(), params[1].node(), params[2].node(), params[3].node()];
    let output =
        match ConvBnLeakyBackward.prepare::<NoCheckpointing>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let tape = ConvBnLeakyTape {
                    x: xc,
                    w,
                    bias: bias_v,
                    gamma: gs,
                    mean: mean_f,
                    inv_std,
                    mask,
                    scale: s,
                    sizes,
                };
                prep.finish(Arc::new(tape), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(output),
        };
    BatchNormTrainOutput { output: from_ad(output), mean: mean_t, variance: var_t }
}
