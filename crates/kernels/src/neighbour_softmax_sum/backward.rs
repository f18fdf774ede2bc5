//! The backward pass: one host pass, the weights recomputed from the saved max and 1/Σ.

use std::sync::Arc;

use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops};
use burn_dispatch::backends::flex::FlexTensor;
use rayon::prelude::*;

use crate::flex::{contiguous, flex_from_vec, host_f32};
use crate::math::exp_non_positive;

/// The autodiff op of [`super::host::neighbour_softmax_sum`].
#[derive(Debug)]
pub(super) struct NeighbourSoftmaxBackward;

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
                        let w = exp_non_positive(ar[j] - max[j]) * inv_sum[j];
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
