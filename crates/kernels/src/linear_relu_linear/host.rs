//! The fused op (flex autodiff) and its backward over chunks of [`ROWS`] tokens: each
//! chunk's hidden activation is formed, used and dropped, in the forward and again in the
//! backward.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;
use rayon::prelude::*;

use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad};
use crate::gemm::gemm;
use crate::math::relu_passes;

/// Tokens per work item.
const ROWS: usize = 4096;

/// What the backward keeps: the input (shared with whoever else holds it) and the weights,
/// row-major `[in, out]` as Burn's `Linear` holds them.
#[derive(Debug)]
struct Tape {
    x: FlexTensor,
    w0: Vec<f32>,
    b0: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
    /// `[R, Cin, H, Cout]`.
    sizes: [usize; 4],
}

/// `relu(x_c · W0 + b0)` of a chunk of `rows` tokens, `[rows, H]` (flex's relu: NaN kept).
fn hidden(t: &Tape, xc: &[f32], rows: usize) -> Vec<f32> {
    let [_, cin, h, _] = t.sizes;
    let mut hc = vec![0f32; rows * h];
    gemm([rows, cin, h], xc, (cin, 1), &t.w0, (h, 1), 0.0, &mut hc);
    for r in hc.chunks_mut(h) {
        for (v, b) in r.iter_mut().zip(&t.b0) {
            let z = *v + b;
            *v = if relu_passes(z) { z } else { 0.0 };
        }
    }
    hc
}

/// Column sums of a `[rows, w]` chunk, in f64.
fn column_sums(m: &[f32], w: usize) -> Vec<f64> {
    let mut s = vec![0f64; w];
    for r in m.chunks(w) {
        s.iter_mut().zip(r).for_each(|(a, &v)| *a += f64::from(v));
    }
    s
}

/// The autodiff op: parents x, W0, b0, W2, b2.
#[derive(Debug)]
struct LinearReluLinearBackward;

/// One chunk's share of the parameter gradients.
struct Partial {
    dw0: Vec<f32>,
    db0: Vec<f64>,
    dw2: Vec<f32>,
    db2: Vec<f64>,
}

impl Backward<Flex, 5> for LinearReluLinearBackward {
    type State = Arc<Tape>;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w0, node_b0, node_w2, node_b2] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let t = &*ops.state;
        let [r, cin, h, cout] = t.sizes;
        let (xs, gs) = (host_f32(&t.x), host_f32(&grad));
        let mut dx = vec![0f32; if node_x.is_some() { r * cin } else { 0 }];
        let chunks = r.div_ceil(ROWS);
        let work = |c: usize, dx: Option<&mut [f32]>| {
            let (r0, rows) = (c * ROWS, ROWS.min(r - c * ROWS));
            let xc = &xs[r0 * cin..(r0 + rows) * cin];
            let gc = &gs[r0 * cout..(r0 + rows) * cout];
            let hc = hidden(t, xc, rows);
            let mut dw2 = vec![0f32; h * cout];
            gemm([h, rows, cout], &hc, (1, h), gc, (cout, 1), 0.0, &mut dw2);
            // dZ0 = dY · W2ᵀ where the ReLU passed (flex's relu_backward on its output)
            let mut dz = vec![0f32; rows * h];
            gemm([rows, cout, h], gc, (cout, 1), &t.w2, (1, cout), 0.0, &mut dz);
            dz.iter_mut().zip(&hc).for_each(|(d, &v)| {
                if !relu_passes(v) {
                    *d = 0.0;
                }
            });
            let mut dw0 = vec![0f32; cin * h];
            gemm([cin, rows, h], xc, (1, cin), &dz, (h, 1), 0.0, &mut dw0);
            if let Some(dx) = dx {
                gemm([rows, h, cin], &dz, (h, 1), &t.w0, (1, h), 0.0, dx);
            }
            Partial { db0: column_sums(&dz, h), dw0, db2: column_sums(gc, cout), dw2 }
        };
        let partials: Vec<Partial> = if node_x.is_some() {
            dx.par_chunks_mut(ROWS * cin).enumerate().map(|(c, d)| work(c, Some(d))).collect()
        } else {
            (0..chunks).into_par_iter().map(|c| work(c, None)).collect()
        };
        let (mut dw0, mut dw2) = (vec![0f32; cin * h], vec![0f32; h * cout]);
        let (mut db0, mut db2) = (vec![0f64; h], vec![0f64; cout]);
        for p in partials {
            dw0.iter_mut().zip(p.dw0).for_each(|(a, v)| *a += v);
            dw2.iter_mut().zip(p.dw2).for_each(|(a, v)| *a += v);
            db0.iter_mut().zip(p.db0).for_each(|(a, v)| *a += v);
            db2.iter_mut().zip(p.db2).for_each(|(a, v)| *a += v);
        }
        let f32s = |v: Vec<f64>| v.into_iter().map(|s| s as f32).collect::<Vec<f32>>();
        let sized = [(dw0, cin * h), (f32s(db0), h), (dw2, h * cout), (f32s(db2), cout)];
        for (node, (v, len)) in [node_w0, node_b0, node_w2, node_b2].into_iter().zip(sized) {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, flex_from_vec(v, vec![len]));
            }
        }
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex_from_vec(dx, vec![r, cin]));
        }
    }
}

/// [`super::linear_relu_linear`] on flex autodiff (the caller checks the device).
///
/// # Shapes
/// - `x`: `[R, Cin]`; `w0`: `[Cin · H]`, `b0`: `[H]`, `w2`: `[H · Cout]`, `b2`: `[Cout]`
/// - output: `[R, Cout]`
pub(super) fn linear_relu_linear_train(
    x: &Tensor<2>,
    params: [&Tensor<1>; 4],
    [cin, h, cout]: [usize; 3],
) -> Tensor<2> {
    let [r, _] = x.dims();
    let x = into_ad(x.clone());
    let params = params.map(|t| into_ad(t.clone()));
    let [w0, b0, w2, b2] = params.each_ref().map(|t| host_f32(&contiguous(t.primitive())).to_vec());
    let tape = Tape { x: contiguous(x.primitive()), w0, b0, w2, b2, sizes: [r, cin, h, cout] };
    let xs = host_f32(&tape.x);
    let mut out = vec![0f32; r * cout];
    out.par_chunks_mut(ROWS * cout).enumerate().for_each(|(c, dst)| {
        let rows = dst.len() / cout;
        let hc = hidden(&tape, &xs[c * ROWS * cin..(c * ROWS + rows) * cin], rows);
        gemm([rows, h, cout], &hc, (h, 1), &tape.w2, (cout, 1), 0.0, dst);
        for row in dst.chunks_mut(cout) {
            row.iter_mut().zip(&tape.b2).for_each(|(v, b)| *v += b);
        }
    });
    let out = flex_from_vec(out, vec![r, cout]);
    let nodes = [x.node(), params[0].node(), params[1].node(), params[2].node(), params[3].node()];
    let out =
        match LinearReluLinearBackward.prepare::<NoCheckpointing>(nodes).compute_bound().stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(Arc::new(tape), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
    from_ad(out)
}
