//! The flex autodiff op: Burn's relu values, the output kept for the backward.

use burn::prelude::*;
use burn_backend::ops::ActivationOps;
use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;

use crate::flex::{from_ad, into_ad};

/// The autodiff op of [`relu_train`].
#[derive(Debug)]
struct ReluBackward;

impl Backward<Flex, 1> for ReluBackward {
    /// The output.
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, Flex::relu_backward(ops.state, grad));
        }
    }
}

/// [`super::relu`] on flex autodiff (the caller checks the device).
pub(super) fn relu_train<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let x_ad = into_ad(x);
    let out = Flex::relu(x_ad.primitive().clone());
    let tracked =
        match ReluBackward.prepare::<NoCheckpointing>([x_ad.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(out.clone(), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
    from_ad(tracked)
}
