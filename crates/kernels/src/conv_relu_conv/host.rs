//! The fused op (flex autodiff) and its backward, one sample at a time so the hidden
//! activation computed again is one sample's (10 MiB at 64 × 40960), not the batch's.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;
use rayon::prelude::*;

use crate::batch_norm::host::lane_sum;
use crate::conv_bn_leaky::backward::{input_gradient, weight_gradient};
use crate::conv_bn_leaky::host::product;
use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad};
use crate::math::relu_passes;

/// flex's `relu`: NaN kept, everything not above 0 to 0.
fn relu_in_place(h: &mut [f32]) {
    h.par_chunks_mut(1 << 14)
        .for_each(|c| c.iter_mut().for_each(|v| *v = if relu_passes(*v) { *v } else { 0.0 }));
}

/// `relu(W0 · x_b + b0)` of one sample, `[H, N]`.
fn hidden(t: &Tape, xb: &[f32]) -> Vec<f32> {
    let [_, cin, h, _, n] = t.sizes;
    let mut hb = product(&t.w0, &t.b0, xb, [1, cin, h, n]);
    relu_in_place(&mut hb);
    hb
}

/// What the backward keeps: the input (shared with whoever else holds it) and the weights.
#[derive(Debug)]
struct Tape {
    x: FlexTensor,
    w0: Vec<f32>,
    b0: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
    /// `[B, Cin, H, Cout, N]`.
    sizes: [usize; 5],
}

/// The autodiff op: parents x, W0, b0, W2, b2.
#[derive(Debug)]
struct ConvReluConvBackward;

impl Backward<Flex, 5> for ConvReluConvBackward {
    type State = Arc<Tape>;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w0, node_b0, node_w2, node_b2] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let t = &*ops.state;
        let [b, cin, h, cout, n] = t.sizes;
        let (xs, gs) = (host_f32(&t.x), host_f32(&grad));
        let (mut dw0, mut dw2) = (vec![0f32; h * cin], vec![0f32; cout * h]);
        let (mut db0, mut db2) = (vec![0f64; h], vec![0f64; cout]);
        let mut dx = node_x.is_some().then(|| vec![0f32; b * cin * n]);
        let row_sums = |m: &[f32], acc: &mut [f64]| {
            if n > 0 {
                let sums: Vec<f64> = m.par_chunks(n).map(|r| lane_sum(r, r, |v, _| v)).collect();
                acc.iter_mut().zip(sums).for_each(|(a, s)| *a += s);
            }
        };
        let add = |acc: &mut [f32], part: Vec<f32>| {
            acc.iter_mut().zip(part).for_each(|(a, p)| *a += p);
        };
        for bi in 0..b {
            let xb = &xs[bi * cin * n..(bi + 1) * cin * n];
            let gb = &gs[bi * cout * n..(bi + 1) * cout * n];
            let hb = hidden(t, xb);
            add(&mut dw2, weight_gradient(gb, &hb, [1, h, cout, n]));
            row_sums(gb, &mut db2);
            // dZ0 = (W2ᵀ · dY) where the ReLU passed (flex's relu_backward on its output)
            let mut dz = vec![0f32; h * n];
            input_gradient(&t.w2, gb, [1, h, cout, n], &mut dz);
            dz.par_chunks_mut(1 << 14).zip(hb.par_chunks(1 << 14)).for_each(|(d, hv)| {
                for (d, &v) in d.iter_mut().zip(hv) {
                    if !relu_passes(v) {
                        *d = 0.0;
                    }
                }
            });
            drop(hb);
            add(&mut dw0, weight_gradient(&dz, xb, [1, cin, h, n]));
            row_sums(&dz, &mut db0);
            if let Some(dx) = dx.as_mut() {
                let dxb = &mut dx[bi * cin * n..(bi + 1) * cin * n];
                input_gradient(&t.w0, &dz, [1, cin, h, n], dxb);
            }
        }
        let f32s = |v: Vec<f64>| v.into_iter().map(|s| s as f32).collect::<Vec<f32>>();
        let sized = [(dw0, h * cin), (f32s(db0), h), (dw2, cout * h), (f32s(db2), cout)];
        for (node, (v, len)) in [node_w0, node_b0, node_w2, node_b2].into_iter().zip(sized) {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, flex_from_vec(v, vec![len]));
            }
        }
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<Flex>(node.id, flex_from_vec(dx, vec![b, cin, n]));
        }
    }
}

/// [`super::conv_relu_conv`] on flex autodiff (the caller checks the device).
///
/// # Shapes
/// - `x`: `[B, Cin, N]`; `w0`: `[H · Cin]`, `b0`: `[H]`, `w2`: `[Cout · H]`, `b2`: `[Cout]`
///   (weights row-major `[out, in]`)
/// - output: `[B, Cout, N]`
pub(super) fn conv_relu_conv_train(x: &Tensor<3>, params: [&Tensor<1>; 4]) -> Tensor<3> {
    let [b, cin, n] = x.dims();
    let (h, cout) = (params[1].dims()[0], params[3].dims()[0]);
    let x = into_ad(x.clone());
    let params = params.map(|t| into_ad(t.clone()));
    let [w0, b0, w2, b2] = params.each_ref().map(|t| host_f32(&contiguous(t.primitive())).to_vec());
    let xc = contiguous(x.primitive());
    let tape = Tape { x: xc, w0, b0, w2, b2, sizes: [b, cin, h, cout, n] };
    let mut hidden_all = product(&tape.w0, &tape.b0, host_f32(&tape.x), [b, cin, h, n]);
    relu_in_place(&mut hidden_all);
    let out = product(&tape.w2, &tape.b2, &hidden_all, [b, h, cout, n]);
    drop(hidden_all);
    let out = flex_from_vec(out, vec![b, cout, n]);
    let nodes = [x.node(), params[0].node(), params[1].node(), params[2].node(), params[3].node()];
    let out =
        match ConvReluConvBackward.prepare::<NoCheckpointing>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Arc::new(tape), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
    from_ad(out)
}
