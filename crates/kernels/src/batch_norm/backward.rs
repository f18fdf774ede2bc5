//! The backward pass of the host batch norm: two host passes (the per-channel sums, then the
//! three gradients).

use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::NodeId;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops};
use burn_dispatch::backends::flex::FlexTensor;

use super::host::{lane_sum, map_rows, per_channel};
use crate::flex::{contiguous, flex_from_vec, host_f32};

/// The autodiff op of [`super::host::batch_norm_train`].
#[derive(Debug)]
pub(super) struct BatchNormBackward;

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
