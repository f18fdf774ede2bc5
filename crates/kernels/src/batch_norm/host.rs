//! The host kernel (flex autodiff): two passes forward (f64 statistics, then the normalised
//! output) and the per-channel reductions the backward shares.

use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::ops::{Backward, OpsKind};
use rayon::prelude::*;

use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad};

/// Per-channel `(Σ a·b, Σ a)` style reductions over `[B, C, S]` data, channel-parallel.
pub(crate) fn per_channel<F>(dims: [usize; 3], f: F) -> Vec<(f64, f64)>
where
    F: Fn(usize, usize) -> (f64, f64) + Sync,
{
    let [b, c, _] = dims;
    (0..c)
        .into_par_iter()
        .map(|ch| {
            (0..b).fold((0.0, 0.0), |acc, bi| {
                let (u, v) = f(bi, ch);
                (acc.0 + u, acc.1 + v)
            })
        })
        .collect()
}

/// `Σ_i f(a_i, b_i)` with the terms in f32 and 8 independent f64 accumulators (so it
/// vectorises; f64 because BN's sums over ~10⁵ terms per channel nearly cancel).
#[inline(always)]
pub(crate) fn lane_sum(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
    const LANES: usize = 8;
    let mut acc = [0f64; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f64 =
        ca.remainder().iter().zip(cb.remainder()).map(|(&x, &y)| f64::from(f(x, y))).sum();
    for (x, y) in ca.zip(cb) {
        let (x, y): (&[f32; LANES], &[f32; LANES]) =
            (x.try_into().expect("exact chunk"), y.try_into().expect("exact chunk"));
        for l in 0..LANES {
            acc[l] += f64::from(f(x[l], y[l]));
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `out[b, c, s] = f(c, x[b, c, s])` (and a second input), parallel over `(b, c)` rows.
pub(super) fn map_rows(dims: [usize; 3], f: impl Fn(usize, usize, &mut [f32]) + Sync) -> Vec<f32> {
    let [b, c, s] = dims;
    let mut out = vec![0f32; b * c * s];
    out.par_chunks_mut(s.max(1)).enumerate().for_each(|(row, dst)| f(row % c, row, dst));
    out
}

/// The batch statistics over `[B, C, S]` data: the per-channel mean and biased variance (f64),
/// and the mean and 1/√(σ² + ε) in f32 for the normalisation. Two passes (the mean, then the
/// centred sum of squares), f64 sums per (sample, channel) row.
pub(crate) fn statistics(
    z: &[f32],
    dims: [usize; 3],
    epsilon: f64,
) -> (Vec<f64>, Vec<f64>, Vec<f32>, Vec<f32>) {
    let [b, c, s] = dims;
    let row = |bi: usize, ch: usize| (bi * c + ch) * s..(bi * c + ch + 1) * s;
    let sums = per_channel(dims, |bi, ch| {
        let zs = &z[row(bi, ch)];
        (lane_sum(zs, zs, |v, _| v), 0.0)
    });
    let count = (b * s) as f64;
    let mean: Vec<f64> = sums.iter().map(|v| v.0 / count).collect();
    let sq = per_channel(dims, |bi, ch| {
        let (m, zs) = (mean[ch] as f32, &z[row(bi, ch)]);
        (lane_sum(zs, zs, |v, _| (v - m) * (v - m)), 0.0)
    });
    let variance: Vec<f64> = sq.iter().map(|v| v.0 / count).collect();
    let mean_f = mean.iter().map(|&m| m as f32).collect();
    let inv_std = variance.iter().map(|&v| (1.0 / (v + epsilon).sqrt()) as f32).collect();
    (mean, variance, mean_f, inv_std)
}

/// Training-mode batch norm over dim 1 (statistics over every other dim) as host loops on flex
/// autodiff, its backward [`super::backward::BatchNormBackward`]; `None` for a rank below 2.
/// Statistics accumulate in f64 per (sample, channel) row.
///
/// # Shapes
/// - `x`: `[B, C, ...]`, `gamma`, `beta`: `[C]`
/// - output: like `x` (tracked); mean and biased variance `[C]` (untracked)
pub(super) fn batch_norm_train<const D: usize>(
    x: &Tensor<D>,
    gamma: &Tensor<1>,
    beta: &Tensor<1>,
    epsilon: f64,
) -> Option<BatchNormTrainOutput<D>> {
    if D < 2 {
        return None;
    }
    let shape = x.dims();
    let (b, c) = (shape[0], shape[1]);
    let s = shape[2..].iter().product::<usize>();
    let dims = [b, c, s];
    let device = x.device();
    let (x, gamma, beta) = (into_ad(x.clone()), into_ad(gamma.clone()), into_ad(beta.clone()));
    let xc = contiguous(x.primitive());
    let xs = host_f32(&xc);
    let (mean, variance, mean_f, inv_std) = statistics(xs, dims, epsilon);
    let gc = contiguous(gamma.primitive());
    let bc = contiguous(beta.primitive());
    let (gs, bs) = (host_f32(&gc), host_f32(&bc));
    let out = map_rows(dims, |ch, r, dst| {
        let (scale, m, beta) = (gs[ch] * inv_std[ch], mean_f[ch], bs[ch]);
        for (d, &v) in dst.iter_mut().zip(&xs[r * s..(r + 1) * s]) {
            *d = (v - m) * scale + beta;
        }
    });
    let out = flex_from_vec(out, shape.to_vec());
    let stats = |v: &[f64]| {
        Tensor::<1>::from_data(TensorData::new(v.iter().map(|&u| u as f32).collect(), [c]), &device)
    };
    let (mean_t, var_t) = (stats(&mean), stats(&variance));
    let output = match super::backward::BatchNormBackward
        .prepare::<NoCheckpointing>([x.node(), gamma.node(), beta.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let state = (prep.checkpoint(&x), prep.checkpoint(&gamma), mean_f, inv_std, dims);
            prep.finish(state, out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Some(BatchNormTrainOutput { output: from_ad(output), mean: mean_t, variance: var_t })
}
