//! Hand-written backward passes for flex under autodiff, where Burn's generic ones are slow,
//! and the fused host forward passes they pair with.
//!
//! Burn differentiates a convolution's weight through a convolution whose "kernel" is the whole
//! output map (225 of the 300 ms of one 64-channel 160 × 512 conv forward + backward on flex),
//! batch norm through swapped-and-reshaped copies and ~15 full-size passes, and a scattered
//! softmax through a dozen full-size gathers, scatters and elementwise ops. Here:
//! - [`conv2d`]: Burn's forward and input gradient; the weight gradient as a host im2col times
//!   one GEMM per sample;
//! - [`batch_norm_train`]: statistics, normalisation and the three gradients as host loops
//!   (two passes forward, two backward, f64 sums);
//! - [`group_softmax_sum`] / [`neighbour_softmax_sum`]: the softmax over a group's members (or
//!   the K neighbours) and its weighted sum as one op, two passes forward, one backward; these
//!   two also serve flex inference.
//!
//! The autodiff ops apply only to tensors on a flex autodiff device without gradient
//! checkpointing ([`is_flex_autodiff`]); callers keep Burn's path for every other device.

use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;
use burn::tensor::ops::ConvOptions;
use burn_backend::ops::ModuleOps;
use burn_backend::tensor::FloatTensor;
use burn_dispatch::backends::autodiff::NodeId;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;
use burn_dispatch::backends::{Autodiff, Flex};
use burn_dispatch::{DispatchDevice, GradientCheckpointingStrategy};
use rayon::prelude::*;
use std::sync::Arc;

type FlexAd = Autodiff<Flex>;
type AdTensor = FloatTensor<FlexAd>;

/// Whether `device` is flex with autodiff and no gradient checkpointing (the only autodiff
/// backend the ops here are written for).
pub fn is_flex_autodiff(device: &Device) -> bool {
    match device.as_dispatch() {
        DispatchDevice::Autodiff(ad) => {
            ad.gradient_checkpointing_strategy() == GradientCheckpointingStrategy::Disabled
                && matches!(**ad, DispatchDevice::Flex(_))
        }
        _ => false,
    }
}

fn into_ad<const D: usize>(t: Tensor<D>) -> AdTensor {
    t.try_into_primitive::<FlexAd>().expect("flex autodiff tensor (checked by is_flex_autodiff)")
}

fn from_ad<const D: usize>(t: AdTensor) -> Tensor<D> {
    Tensor::from_primitive::<FlexAd>(t)
}

/// An inner (non-autodiff) flex tensor as a `Tensor`, for tensor-API math inside a backward.
fn inner<const D: usize>(t: FlexTensor) -> Tensor<D> {
    Tensor::from_primitive::<Flex>(t)
}

fn flex<const D: usize>(t: Tensor<D>) -> FlexTensor {
    t.try_into_primitive::<Flex>().expect("inner flex tensor")
}

/// Contiguous f32 copy-free view where possible.
fn contiguous(t: &FlexTensor) -> FlexTensor {
    if t.as_slice::<f32>().is_some() { t.clone() } else { t.to_contiguous() }
}

fn host_f32(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("contiguous f32 flex tensor")
}

fn flex_from_vec(values: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// The two inputs of a fused flex op as contiguous host tensors, with their autodiff handles
/// when they are on flex autodiff; `None` when they are on any other device.
fn fused_inputs<const D: usize>(
    a: &Tensor<D>,
    b: &Tensor<D>,
) -> Option<(FlexTensor, FlexTensor, Option<(AdTensor, AdTensor)>)> {
    let device = a.device();
    if matches!(device.as_dispatch(), DispatchDevice::Flex(_)) {
        return Some((contiguous(&flex(a.clone())), contiguous(&flex(b.clone())), None));
    }
    if !is_flex_autodiff(&device) {
        return None;
    }
    let (a, b) = (into_ad(a.clone()), into_ad(b.clone()));
    let (ac, bc) = (contiguous(a.primitive()), contiguous(b.primitive()));
    Some((ac, bc, Some((a, b))))
}

// ---------------------------------------------------------------------------------------------
// conv2d

#[derive(Debug)]
struct Conv2dBackward;

impl Backward<Flex, 3> for Conv2dBackward {
    type State = (NodeId, NodeId, ConvOptions<2>);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight, node_bias] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x_state, weight_state, options) = ops.state;
        let x = checkpointer.retrieve_node_output::<FlexTensor>(x_state);
        let weight = checkpointer.retrieve_node_output::<FlexTensor>(weight_state);
        let grad_t = inner::<4>(grad);
        if let Some(node) = node_x {
            let gx = Flex::conv2d_x_backward(
                x.clone(),
                weight.clone(),
                flex(grad_t.clone()),
                options.clone(),
            );
            grads.register::<Flex>(node.id, gx);
        }
        if let Some(node) = node_weight {
            let weight_dims: [usize; 4] =
                weight.layout().shape().to_vec().try_into().expect("4-d conv weight");
            let gw = conv2d_weight_grad(&x, grad_t.clone(), weight_dims, &options);
            grads.register::<Flex>(node.id, flex(gw));
        }
        if let Some(node) = node_bias {
            let [_, cout, _, _] = grad_t.dims();
            let gb = grad_t.swap_dims(0, 1).reshape([cout as i32, -1]).sum_dim(1).reshape([cout]);
            grads.register::<Flex>(node.id, flex(gb));
        }
    }
}

/// The weight gradient `Σ_b grad[b] · im2col(x[b])ᵀ`, one sample at a time so the im2col
/// matrix (9·Cin × Ho·Wo, 189 MB for 64 channels at 160 × 512) exists once.
fn conv2d_weight_grad(
    x: &FlexTensor,
    grad: Tensor<4>,
    weight_dims: [usize; 4],
    options: &ConvOptions<2>,
) -> Tensor<4> {
    let [cout, cin, kh, kw] = weight_dims;
    let [b, _, ho, wo] = grad.dims();
    let x = contiguous(x);
    let dims = x.layout().shape().to_vec();
    let [h, w] = [dims[2], dims[3]];
    let xs = host_f32(&x);
    let geometry = Im2col {
        input: [h, w],
        kernel: [kh, kw],
        stride: options.stride,
        pad: options.padding_begin(),
        output: [ho, wo],
    };
    let mut acc: Option<Tensor<2>> = None;
    for bi in 0..b {
        let plane = &xs[bi * cin * h * w..(bi + 1) * cin * h * w];
        let cols =
            inner::<2>(flex_from_vec(geometry.cols(plane, cin), vec![cin * kh * kw, ho * wo]));
        let g = grad.clone().narrow(0, bi, 1).reshape([cout, ho * wo]);
        let part = g.matmul(cols.transpose());
        acc = Some(match acc {
            Some(a) => a + part,
            None => part,
        });
    }
    acc.expect("batch of at least one").reshape([cout, cin, kh, kw])
}

/// The window geometry of an undilated 2-D convolution.
struct Im2col {
    input: [usize; 2],
    kernel: [usize; 2],
    stride: [usize; 2],
    pad: [usize; 2],
    output: [usize; 2],
}

impl Im2col {
    /// `cols[(ci, ky, kx), (oy, ox)] = x[ci, oy·sh + ky − pt, ox·sw + kx − pl]` (0 outside), for
    /// one sample `x: [Cin, H, W]`; rows in the weight's `(cin, ky, kx)` order.
    fn cols(&self, x: &[f32], cin: usize) -> Vec<f32> {
        let ([h, w], [kh, kw], [sh, sw], [pt, pl], [ho, wo]) =
            (self.input, self.kernel, self.stride, self.pad, self.output);
        let mut cols = vec![0f32; cin * kh * kw * ho * wo];
        cols.par_chunks_mut((ho * wo).max(1)).enumerate().for_each(|(r, dst)| {
            let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
            let plane = &x[ci * h * w..(ci + 1) * h * w];
            // the output columns whose input column ox·sw + kx − pl lies in 0..w
            let ox_lo = pl.saturating_sub(kx).div_ceil(sw);
            let ox_hi = (w + pl).saturating_sub(kx).div_ceil(sw).min(wo);
            for oy in 0..ho {
                let Some(iy) = (oy * sh + ky).checked_sub(pt).filter(|&iy| iy < h) else {
                    continue; // a padding row: stays 0
                };
                let src = &plane[iy * w..(iy + 1) * w];
                let row = &mut dst[oy * wo..(oy + 1) * wo];
                if ox_lo >= ox_hi {
                    continue;
                }
                let ix_lo = ox_lo * sw + kx - pl;
                if sw == 1 {
                    row[ox_lo..ox_hi].copy_from_slice(&src[ix_lo..ix_lo + (ox_hi - ox_lo)]);
                } else {
                    for (o, v) in row[ox_lo..ox_hi].iter_mut().zip(src[ix_lo..].iter().step_by(sw))
                    {
                        *o = *v;
                    }
                }
            }
        });
        cols
    }
}

/// Whether [`conv2d`] takes the custom path for these options: ungrouped and undilated.
fn conv2d_supported(options: &ConvOptions<2>) -> bool {
    options.groups == 1 && options.dilation == [1, 1]
}

/// `conv2d(x, weight, bias)` with the GEMM weight gradient on flex autodiff (see the module
/// doc); `None` when the tensors are elsewhere or the options are not supported, so the caller
/// runs Burn's op.
///
/// # Shapes
/// - `x`: `[B, Cin, H, W]`, `weight`: `[Cout, Cin, kh, kw]`, `bias`: `[Cout]`
/// - output: `[B, Cout, Ho, Wo]`
pub fn conv2d(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    options: &ConvOptions<2>,
) -> Option<Tensor<4>> {
    if !is_flex_autodiff(&x.device()) || !conv2d_supported(options) {
        return None;
    }
    let (x, weight, bias) = (into_ad(x.clone()), into_ad(weight.clone()), into_ad(bias.clone()));
    let forward = |x: &AdTensor, w: &AdTensor, b: &AdTensor| {
        flex(burn::tensor::module::conv2d(
            inner::<4>(x.primitive().clone()),
            inner(w.primitive().clone()),
            Some(inner(b.primitive().clone())),
            options.clone(),
        ))
    };
    let out = match Conv2dBackward
        .prepare::<NoCheckpointing>([x.node(), weight.node(), bias.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let state = (prep.checkpoint(&x), prep.checkpoint(&weight), options.clone());
            let y = forward(&x, &weight, &bias);
            prep.finish(state, y)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(&x, &weight, &bias)),
    };
    Some(from_ad(out))
}

// ---------------------------------------------------------------------------------------------
// batch norm (training mode)

#[derive(Debug)]
struct BatchNormBackward;

/// Per-channel `(Σ a·b, Σ a)` style reductions over `[B, C, S]` data, channel-parallel.
fn per_channel<F>(dims: [usize; 3], f: F) -> Vec<(f64, f64)>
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
fn lane_sum(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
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
fn map_rows(dims: [usize; 3], f: impl Fn(usize, usize, &mut [f32]) + Sync) -> Vec<f32> {
    let [b, c, s] = dims;
    let mut out = vec![0f32; b * c * s];
    out.par_chunks_mut(s.max(1)).enumerate().for_each(|(row, dst)| f(row % c, row, dst));
    out
}

impl Backward<Flex, 3> for BatchNormBackward {
    /// x, γ, the per-channel mean and 1/√(σ² + ε), the `[B, C, S]` view of the shape.
    type State = (NodeId, NodeId, Vec<f32>, Vec<f32>, [usize; 3]);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let shape = grad.layout().shape().clone();
        let (x_state, gamma_state, mean, inv_std, dims) = ops.state;
        let [b, c, s] = dims;
        let x = contiguous(&checkpointer.retrieve_node_output::<FlexTensor>(x_state));
        let gamma = contiguous(&checkpointer.retrieve_node_output::<FlexTensor>(gamma_state));
        let grad = contiguous(&grad);
        let (xs, gs, gamma) = (host_f32(&x), host_f32(&grad), host_f32(&gamma));
        let row = |bi: usize, ch: usize| (bi * c + ch) * s..(bi * c + ch + 1) * s;
        // Σ g and Σ g·x̂ per channel (x̂ recomputed from x: no normalised copy is kept)
        let sums = per_channel(dims, |bi, ch| {
            let (m, r) = (mean[ch], inv_std[ch]);
            let (gs, xs) = (&gs[row(bi, ch)], &xs[row(bi, ch)]);
            (lane_sum(gs, xs, |g, x| g * (x - m) * r), lane_sum(gs, gs, |g, _| g))
        });
        let n = (b * s) as f64;
        if let Some(node) = node_x {
            let dx = map_rows(dims, |ch, r, dst| {
                let (m, rs) = (mean[ch], inv_std[ch]);
                let mean_g = (sums[ch].1 / n) as f32;
                let mean_gx = (sums[ch].0 / n) as f32;
                let scale = gamma[ch] * rs;
                let span = r * s..(r + 1) * s;
                for ((d, g), x) in dst.iter_mut().zip(&gs[span.clone()]).zip(&xs[span]) {
                    *d = scale * (g - mean_g - (x - m) * rs * mean_gx);
                }
            });
            grads.register::<Flex>(node.id, flex_from_vec(dx, shape.to_vec()));
        }
        if let Some(node) = node_gamma {
            let gg = sums.iter().map(|v| v.0 as f32).collect();
            grads.register::<Flex>(node.id, flex_from_vec(gg, vec![c]));
        }
        if let Some(node) = node_beta {
            let gb = sums.iter().map(|v| v.1 as f32).collect();
            grads.register::<Flex>(node.id, flex_from_vec(gb, vec![c]));
        }
    }
}

/// Training-mode batch norm over dim 1 (statistics over every other dim) with host-loop
/// forward and backward on flex autodiff; `None` elsewhere, so the caller runs Burn's
/// `batch_norm_train`. Statistics accumulate in f64 per (sample, channel) row.
///
/// # Shapes
/// - `x`: `[B, C, ...]`, `gamma`, `beta`: `[C]`
/// - output: like `x` (tracked); mean and biased variance `[C]` (untracked)
pub fn batch_norm_train<const D: usize>(
    x: &Tensor<D>,
    gamma: &Tensor<1>,
    beta: &Tensor<1>,
    epsilon: f64,
) -> Option<BatchNormTrainOutput<D>> {
    if !is_flex_autodiff(&x.device()) || D < 2 {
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
    let row = |bi: usize, ch: usize| (bi * c + ch) * s..(bi * c + ch + 1) * s;
    // two-pass statistics: the mean, then the centred sum of squares
    let sums = per_channel(dims, |bi, ch| {
        let xs = &xs[row(bi, ch)];
        (lane_sum(xs, xs, |x, _| x), 0.0)
    });
    let n = (b * s) as f64;
    let mean: Vec<f64> = sums.iter().map(|v| v.0 / n).collect();
    let sq = per_channel(dims, |bi, ch| {
        let (m, xs) = (mean[ch] as f32, &xs[row(bi, ch)]);
        (lane_sum(xs, xs, |x, _| (x - m) * (x - m)), 0.0)
    });
    let variance: Vec<f64> = sq.iter().map(|v| v.0 / n).collect();
    let mean_f: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
    let inv_std: Vec<f32> = variance.iter().map(|&v| (1.0 / (v + epsilon).sqrt()) as f32).collect();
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
    let output = match BatchNormBackward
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

// ---------------------------------------------------------------------------------------------
// softmax over variable-size groups, then the weighted sum per group

/// Host result of [`group_softmax_sum`]'s forward, per `(b, c)` row of `g` groups: the sums,
/// and the per-group max and 1/Σexp needed to recompute the weights in the backward.
struct GroupSoftmaxRows {
    res: Vec<f32>,
    max: Vec<f32>,
    inv_sum: Vec<f32>,
}

fn group_softmax_forward(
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
                *v = super::host_mlp::exp_non_positive(*v);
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

#[derive(Debug)]
struct GroupSoftmaxBackward;

/// a, u (contiguous), the indices, the output (per-group res), per-group max and 1/Σ,
/// `[B, C, N]` and G.
type GroupSoftmaxState = (
    FlexTensor,
    FlexTensor,
    Arc<Vec<usize>>,
    FlexTensor,
    Arc<Vec<f32>>,
    Arc<Vec<f32>>,
    [usize; 3],
    usize,
);

impl Backward<Flex, 2> for GroupSoftmaxBackward {
    type State = GroupSoftmaxState;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_a, node_u] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let (a, u, idx, res, max, inv_sum, dims, g) = ops.state;
        let [b, c, n] = dims;
        let (a, u, dres, res) = (host_f32(&a), host_f32(&u), host_f32(&grad), host_f32(&res));
        // w = e^(a − max)/Σ; du = w·dres[g]; da = w·dres[g]·(u − res[g])
        let mut da = vec![0f32; b * c * n];
        let mut du = vec![0f32; b * c * n];
        da.par_chunks_mut(n.max(1)).zip(du.par_chunks_mut(n.max(1))).enumerate().for_each(
            |(row, (da, du))| {
                let span = row * n..(row + 1) * n;
                let groups = row * g..(row + 1) * g;
                let (a, u) = (&a[span.clone()], &u[span]);
                let (res, max) = (&res[groups.clone()], &max[groups.clone()]);
                let (inv_sum, dres) = (&inv_sum[groups.clone()], &dres[groups]);
                let idx = &idx[(row / c) * n..(row / c + 1) * n];
                for (i, &gi) in idx.iter().enumerate() {
                    da[i] = a[i] - max[gi];
                }
                for v in da.iter_mut() {
                    *v = super::host_mlp::exp_non_positive(*v);
                }
                for (i, &gi) in idx.iter().enumerate() {
                    let wd = da[i] * inv_sum[gi] * dres[gi];
                    du[i] = wd;
                    da[i] = wd * (u[i] - res[gi]);
                }
            },
        );
        if let Some(node) = node_a {
            grads.register::<Flex>(node.id, flex_from_vec(da, dims.to_vec()));
        }
        if let Some(node) = node_u {
            grads.register::<Flex>(node.id, flex_from_vec(du, dims.to_vec()));
        }
    }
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
/// as host loops on flex (both with and without autodiff), `None` elsewhere so the caller
/// runs the tensor-op composition. Empty groups give 0.
///
/// Replaces the ~10 full-size tensor ops of the scattered softmax and its weighted sum
/// (gathers of the group max and sum, exp, divisions, scatter-adds) and their backward
/// passes with two passes forward and one backward.
///
/// # Shapes
/// - `attn`, `values`: `[B, C, N]`
/// - `idx`: `[B, N]`, entries in `0..num_groups`
/// - output: `[B, C, num_groups]`
pub fn group_softmax_sum(
    attn: &Tensor<3>,
    values: &Tensor<3>,
    idx: &Tensor<2, Int>,
    num_groups: usize,
) -> Option<Tensor<3>> {
    let dims = attn.dims();
    assert_eq!(values.dims(), dims, "group_softmax_sum: attn and values shapes differ");
    assert_eq!(idx.dims(), [dims[0], dims[2]], "group_softmax_sum: idx must be [B, N]");
    let (ac, uc, tracked) = fused_inputs(attn, values)?;
    let idx = host_indices(idx, num_groups);
    let rows = group_softmax_forward(host_f32(&ac), host_f32(&uc), &idx, dims, num_groups);
    let out = flex_from_vec(rows.res, vec![dims[0], dims[1], num_groups]);
    let Some((a, u)) = tracked else {
        return Some(inner(out));
    };
    let out = match GroupSoftmaxBackward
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

// ---------------------------------------------------------------------------------------------
// softmax over the K neighbours (dim 2 of [B, N, K, C]), then the weighted sum

/// `(res, max, 1/Σ)` per `(b, n)` and channel of [`neighbour_softmax_sum`]'s forward.
fn neighbour_softmax_forward(a: &[f32], u: &[f32], k: usize, c: usize) -> [Vec<f32>; 3] {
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
                    let e = super::host_mlp::exp_non_positive(av - m);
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

#[derive(Debug)]
struct NeighbourSoftmaxBackward;

impl Backward<Flex, 2> for NeighbourSoftmaxBackward {
    /// a, u (contiguous), the output (res), max and 1/Σ per (b, n, c), the input shape.
    type State = (FlexTensor, FlexTensor, FlexTensor, Arc<[Vec<f32>; 2]>, [usize; 4]);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_a, node_u] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let (a, u, res, stats, dims) = ops.state;
        let [_, _, k, c] = dims;
        let (a, u, dres, res) = (host_f32(&a), host_f32(&u), host_f32(&grad), host_f32(&res));
        let [max, inv_sum] = stats.as_ref();
        let mut da = vec![0f32; a.len()];
        let mut du = vec![0f32; a.len()];
        // w = e^(a − max)/Σ; du = w·dres; da = w·dres·(u − res)
        da.par_chunks_mut((k * c).max(1))
            .zip(du.par_chunks_mut((k * c).max(1)))
            .enumerate()
            .for_each(|(blk, (da, du))| {
                let span = blk * k * c..(blk + 1) * k * c;
                let chans = blk * c..(blk + 1) * c;
                let (a, u) = (&a[span.clone()], &u[span]);
                let (res, max) = (&res[chans.clone()], &max[chans.clone()]);
                let (inv_sum, dres) = (&inv_sum[chans.clone()], &dres[chans]);
                for (((dar, dur), ar), ur) in da
                    .chunks_exact_mut(c)
                    .zip(du.chunks_exact_mut(c))
                    .zip(a.chunks_exact(c))
                    .zip(u.chunks_exact(c))
                {
                    for j in 0..c {
                        let w = super::host_mlp::exp_non_positive(ar[j] - max[j]) * inv_sum[j];
                        let wd = w * dres[j];
                        dur[j] = wd;
                        dar[j] = wd * (ur[j] - res[j]);
                    }
                }
            });
        let shape = dims.to_vec();
        if let Some(node) = node_a {
            grads.register::<Flex>(node.id, flex_from_vec(da, shape.clone()));
        }
        if let Some(node) = node_u {
            grads.register::<Flex>(node.id, flex_from_vec(du, shape));
        }
    }
}

/// `res[b, n, c] = Σ_k softmax_k(attn[b, n, ·, c])_k · values[b, n, k, c]` as host loops on
/// flex (with and without autodiff), `None` elsewhere so the caller runs
/// `(softmax(attn, 2) · values).sum_dim(2)`. The kNN point transformer's vector attention.
///
/// # Shapes
/// - `attn`, `values`: `[B, N, K, C]`
/// - output: `[B, N, C]`
pub fn neighbour_softmax_sum(attn: &Tensor<4>, values: &Tensor<4>) -> Option<Tensor<3>> {
    let dims = attn.dims();
    assert_eq!(values.dims(), dims, "neighbour_softmax_sum: attn and values shapes differ");
    let [b, n, k, c] = dims;
    if k == 0 {
        return None;
    }
    let (ac, uc, tracked) = fused_inputs(attn, values)?;
    let [res, max, inv_sum] = neighbour_softmax_forward(host_f32(&ac), host_f32(&uc), k, c);
    let out = flex_from_vec(res, vec![b, n, c]);
    let Some((a, u)) = tracked else {
        return Some(inner(out));
    };
    let out = match NeighbourSoftmaxBackward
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::{BatchNormConfig, PaddingConfig2d};
    use burn::tensor::Distribution;

    /// f32 sums of a few thousand terms in a different order than Burn's kernels.
    const REL_TOL: f32 = 1e-5;

    fn rel_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-12);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    #[test]
    fn conv2d_matches_burn_values_and_gradients() {
        let device = Device::flex().autodiff();
        assert!(is_flex_autodiff(&device) && !is_flex_autodiff(&Device::flex()));
        // distinct sizes; an asymmetric kernel and padding cover the index order
        let [b, cin, cout, h, w] = [2, 3, 5, 7, 11];
        let cases = [
            ([3, 3], [1, 1], [1, 1]),
            ([3, 5], [1, 2], [1, 1]),
            ([1, 3], [0, 0], [1, 1]),
            ([1, 1], [0, 0], [1, 1]),
            ([3, 3], [1, 1], [2, 2]),
            ([3, 3], [0, 1], [2, 3]),
        ];
        for (kernel, pad, stride) in cases {
            let conv = Conv2dConfig::new([cin, cout], kernel)
                .with_stride(stride)
                .with_padding(PaddingConfig2d::Explicit(pad[0], pad[1], pad[0], pad[1]))
                .init(&device);
            let x =
                Tensor::<4>::random([b, cin, h, w], Distribution::Default, &device).require_grad();
            let options = ConvOptions::new(stride, pad, [1, 1], 1);
            let bias = conv.bias.as_ref().unwrap().val();
            let ours = conv2d(&x, &conv.weight.val(), &bias, &options).expect("custom path");
            let reference = conv.forward(x.clone());
            assert_eq!(ours.dims(), reference.dims());
            assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL);
            let weights = Tensor::<4>::random(ours.dims(), Distribution::Default, &device);
            let g_ours = (ours * weights.clone()).sum().backward();
            let g_ref = (reference * weights).sum().backward();
            let gx = |g: &burn::tensor::Gradients| x.grad(g).unwrap();
            assert!(rel_diff(gx(&g_ours), gx(&g_ref)) < REL_TOL, "x grad {kernel:?} {stride:?}");
            let gw = |g: &burn::tensor::Gradients| conv.weight.grad(g).unwrap();
            assert!(
                rel_diff(gw(&g_ours), gw(&g_ref)) < REL_TOL,
                "weight grad {kernel:?} {stride:?}"
            );
            let gb = |g: &burn::tensor::Gradients| conv.bias.as_ref().unwrap().grad(g).unwrap();
            assert!(rel_diff(gb(&g_ours), gb(&g_ref)) < REL_TOL, "bias grad {kernel:?} {stride:?}");
        }
    }

    #[test]
    fn conv2d_declines_what_it_does_not_cover() {
        let device = Device::flex().autodiff();
        let x = Tensor::<4>::zeros([1, 2, 5, 6], &device);
        let w = Tensor::<4>::zeros([3, 2, 3, 3], &device);
        let bias = Tensor::<1>::zeros([3], &device);
        let dilated = ConvOptions::new([1, 1], [1, 1], [2, 2], 1);
        assert!(conv2d(&x, &w, &bias, &dilated).is_none());
        let plain = ConvOptions::new([1, 1], [1, 1], [1, 1], 1);
        let flex = Device::flex();
        let on_flex = |t: Tensor<4>| Tensor::<4>::from_data(t.into_data(), &flex);
        let b_flex = Tensor::<1>::zeros([3], &flex);
        assert!(conv2d(&on_flex(x), &on_flex(w), &b_flex, &plain).is_none());
    }

    #[test]
    fn batch_norm_matches_burn_values_statistics_and_gradients() {
        let device = Device::flex().autodiff();
        let [b, c, h, w] = [3, 4, 5, 6];
        let bn = BatchNormConfig::new(c).init(&device);
        let x = Tensor::<4>::random([b, c, h, w], Distribution::Normal(2.0, 3.0), &device)
            .require_grad();
        let gamma = Tensor::<1>::random([c], Distribution::Default, &device).require_grad();
        let beta = Tensor::<1>::random([c], Distribution::Default, &device).require_grad();
        let ours = batch_norm_train(&x, &gamma, &beta, bn.epsilon).expect("custom path");
        let reference = burn::tensor::module::batch_norm_train(
            x.clone(),
            gamma.clone(),
            beta.clone(),
            bn.epsilon,
        );
        assert!(rel_diff(ours.output.clone(), reference.output.clone()) < REL_TOL);
        assert!(rel_diff(ours.mean.clone(), reference.mean.clone().detach()) < REL_TOL);
        assert!(rel_diff(ours.variance.clone(), reference.variance.clone().detach()) < REL_TOL);
        let weights = Tensor::<4>::random([b, c, h, w], Distribution::Default, &device);
        let g_ours = (ours.output * weights.clone()).sum().backward();
        let g_ref = (reference.output * weights).sum().backward();
        assert!(rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap()) < 1e-4);
        assert!(rel_diff(gamma.grad(&g_ours).unwrap(), gamma.grad(&g_ref).unwrap()) < REL_TOL);
        assert!(rel_diff(beta.grad(&g_ours).unwrap(), beta.grad(&g_ref).unwrap()) < REL_TOL);
    }

    #[test]
    fn batch_norm_on_a_rank_3_input_and_a_non_contiguous_one() {
        let device = Device::flex().autodiff();
        let [b, c, n] = [2, 3, 7];
        let x = Tensor::<3>::random([b, n, c], Distribution::Default, &device)
            .require_grad()
            .swap_dims(1, 2); // [B, C, N], strided
        let gamma = Tensor::<1>::ones([c], &device);
        let beta = Tensor::<1>::zeros([c], &device);
        let ours = batch_norm_train(&x, &gamma, &beta, 1e-5).unwrap();
        let reference =
            burn::tensor::module::batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5);
        assert_eq!(ours.output.dims(), [b, c, n]);
        assert!(rel_diff(ours.output, reference.output) < REL_TOL);
    }

    #[test]
    fn group_softmax_sum_matches_the_composition_with_and_without_autodiff() {
        use crate::ops::group_softmax_sum_composed;
        let [b, c, n, g] = [2, 3, 37, 6];
        // group 5 of sample 0 and group 0 of sample 1 stay empty
        let idx: Vec<i64> = (0..b * n)
            .map(|k| if k < n { (k * 7 % 5) as i64 } else { 1 + (k * 3 % 5) as i64 })
            .collect();
        for device in [Device::flex().autodiff(), Device::flex()] {
            let idx = Tensor::<2, Int>::from_data(TensorData::new(idx.clone(), [b, n]), &device);
            let a = Tensor::<3>::random([b, c, n], Distribution::Normal(0.0, 4.0), &device);
            let u = Tensor::<3>::random([b, c, n], Distribution::Default, &device);
            let (a, u) =
                if device.is_autodiff() { (a.require_grad(), u.require_grad()) } else { (a, u) };
            let ours = group_softmax_sum(&a, &u, &idx, g).expect("flex path");
            let reference = group_softmax_sum_composed(a.clone(), u.clone(), idx.clone(), g);
            assert_eq!(ours.dims(), [b, c, g]);
            assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL);
            let empty = ours.clone().slice([0..1, 0..c, 5..6]).abs().max().into_scalar::<f32>();
            assert_eq!(empty, 0.0, "an empty group sums to 0");
            if device.is_autodiff() {
                let w = Tensor::<3>::random([b, c, g], Distribution::Default, &device);
                let g_ours = (ours * w.clone()).sum().backward();
                let g_ref = (reference * w).sum().backward();
                assert!(rel_diff(a.grad(&g_ours).unwrap(), a.grad(&g_ref).unwrap()) < REL_TOL);
                assert!(rel_diff(u.grad(&g_ours).unwrap(), u.grad(&g_ref).unwrap()) < REL_TOL);
            }
        }
    }

    #[test]
    fn neighbour_softmax_sum_matches_the_composition_with_and_without_autodiff() {
        let [b, n, k, c] = [2, 5, 3, 7];
        for device in [Device::flex().autodiff(), Device::flex()] {
            let a = Tensor::<4>::random([b, n, k, c], Distribution::Normal(0.0, 4.0), &device);
            let u = Tensor::<4>::random([b, n, k, c], Distribution::Default, &device);
            let (a, u) =
                if device.is_autodiff() { (a.require_grad(), u.require_grad()) } else { (a, u) };
            let ours = neighbour_softmax_sum(&a, &u).expect("flex path");
            let reference = (burn::tensor::activation::softmax(a.clone(), 2) * u.clone())
                .sum_dim(2)
                .reshape([b, n, c]);
            assert_eq!(ours.dims(), [b, n, c]);
            assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL);
            if device.is_autodiff() {
                let w = Tensor::<3>::random([b, n, c], Distribution::Default, &device);
                let g_ours = (ours * w.clone()).sum().backward();
                let g_ref = (reference * w).sum().backward();
                assert!(rel_diff(a.grad(&g_ours).unwrap(), a.grad(&g_ref).unwrap()) < REL_TOL);
                assert!(rel_diff(u.grad(&g_ours).unwrap(), u.grad(&g_ref).unwrap()) < REL_TOL);
            }
        }
    }

    #[test]
    fn a_nan_logit_poisons_its_group_as_in_the_composition() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let a = Tensor::<3>::from_floats([[[0.0, f32::NAN, 1.0, 2.0]]], &device);
            let u = Tensor::<3>::ones([1, 1, 4], &device);
            let idx = Tensor::<2, Int>::from_ints([[0, 0, 1, 1]], &device);
            let res = group_softmax_sum(&a, &u, &idx, 2).expect("flex path");
            let v = res.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
            assert!(v[0].is_nan(), "group 0 holds the NaN: {v:?}");
            assert!((v[1] - 1.0).abs() < 1e-6, "group 1 is a proper average of ones: {v:?}");
        }
    }
}
