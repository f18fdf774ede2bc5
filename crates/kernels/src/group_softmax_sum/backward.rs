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

/// The autodiff op of [`super::host::group_softmax_sum`].
#[derive(Debug)]
pub(super) struct GroupSoftmaxBackward;

/// a, u (contiguous), the indices, the output (per-group res), per-group max and 1/Σ,
/// `[B, C, N]` and G.
pub(super) type GroupSoftmaxState = (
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
                    *v = exp_non_positive(*v);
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
