//! The flex autodiff kernel: [`super::reference::leaky_relu_composed`]'s values in one host
//! pass, and a backward that keeps one bit an element (which inputs were negative) where the
//! composition keeps `relu(−x)`, a full tensor, and runs four passes each way.
//!
//! Bit for bit the composition's arithmetic: forward `x + relu(−x)·s` with `s = (1 − a)` in
//! f32 and flex's `relu` (NaN kept); backward `g + (−(g·s))` where `relu(−x)` is positive or
//! NaN (flex's `relu_backward`), `g + (−0)` = `g` elsewhere.

use std::sync::Arc;

use burn::prelude::*;
use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops, OpsKind};
use rayon::prelude::*;

use crate::flex::{contiguous, flex_from_vec, from_ad, host_f32, into_ad};
use crate::math::relu_passes;

/// Elements per work item (a multiple of the mask's 64-bit words).
const CHUNK: usize = 1 << 14;

/// What the backward keeps: bit `i` of the mask is set where `relu(−x_i)` passed the
/// gradient (x < 0 or NaN), and `s`.
#[derive(Debug)]
pub(super) struct LeakyTape {
    mask: Vec<u64>,
    scale: f32,
}

/// The autodiff op of [`leaky_relu_train`].
#[derive(Debug)]
pub(super) struct LeakyReluBackward;

impl Backward<Flex, 1> for LeakyReluBackward {
    type State = Arc<LeakyTape>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad = contiguous(&grads.consume::<Flex>(&ops.node));
        let Some(node) = node_x else { return };
        let shape = grad.layout().shape().to_vec();
        let (g, tape) = (host_f32(&grad), &ops.state);
        let s = tape.scale;
        let mut dx = vec![0f32; g.len()];
        dx.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)).enumerate().for_each(
            |(c, (dst, src))| {
                let words = &tape.mask[c * CHUNK / 64..];
                for (i, (d, &gv)) in dst.iter_mut().zip(src).enumerate() {
                    let passed = (words[i / 64] >> (i % 64)) & 1 == 1;
                    *d = if passed { gv + -(gv * s) } else { gv };
                }
            },
        );
        grads.register::<Flex>(node.id, flex_from_vec(dx, shape));
    }
}

/// [`super::leaky_relu`] on flex autodiff (the caller checks the device).
///
/// # Shapes
/// - `x`: any
/// - output: same as `x`
pub(super) fn leaky_relu_train<const D: usize>(x: &Tensor<D>, slope: f64) -> Tensor<D> {
    // mul_scalar's f64 → f32 cast of `1 − a`
    let s = (1.0 - slope) as f32;
    let x_ad = into_ad(x.clone());
    let xc = contiguous(x_ad.primitive());
    let xs = host_f32(&xc);
    let shape = x.dims().to_vec();
    let mut out = vec![0f32; xs.len()];
    let mut mask = vec![0u64; xs.len().div_ceil(64)];
    out.par_chunks_mut(CHUNK)
        .zip(mask.par_chunks_mut(CHUNK / 64))
        .zip(xs.par_chunks(CHUNK))
        .for_each(|((dst, words), src)| {
            for (w, (dst, src)) in words.iter_mut().zip(dst.chunks_mut(64).zip(src.chunks(64))) {
                let mut bits = 0u64;
                for (i, (d, &v)) in dst.iter_mut().zip(src).enumerate() {
                    // flex's relu(−x): NaN kept, non-positive to 0
                    let neg = -v;
                    let passed = relu_passes(neg);
                    let r = if passed { neg } else { 0.0 };
                    *d = v + r * s;
                    bits |= u64::from(passed) << i;
                }
                *w = bits;
            }
        });
    let out = flex_from_vec(out, shape);
    let tracked = match LeakyReluBackward
        .prepare::<NoCheckpointing>([x_ad.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(Arc::new(LeakyTape { mask, scale: s }), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    from_ad(tracked)
}
