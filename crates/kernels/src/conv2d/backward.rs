//! The autodiff op of the flex convolution: Burn's forward and input gradient, the weight
//! gradient as im2col times one GEMM per sample (Burn differentiates the weight through a
//! convolution whose "kernel" is the whole output map, most of a full-resolution conv's
//! forward + backward).

use burn::prelude::*;
use burn::tensor::ops::ConvOptions;
use burn_backend::ops::ModuleOps;
use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::NodeId;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;

use super::im2col::Im2col;
use crate::flex::{AdTensor, contiguous, flex, flex_from_vec, from_ad, host_f32, inner, into_ad};

/// See the module doc.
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

/// Whether [`conv2d`] takes the custom path for these options: ungrouped and undilated.
fn conv2d_supported(options: &ConvOptions<2>) -> bool {
    options.groups == 1 && options.dilation == [1, 1]
}

/// `conv2d(x, weight, bias)` on flex autodiff with the GEMM weight gradient of
/// [`Conv2dBackward`]; `None` when the options are not supported.
///
/// # Shapes
/// - `x`: `[B, Cin, H, W]`, `weight`: `[Cout, Cin, kh, kw]`, `bias`: `[Cout]`
/// - output: `[B, Cout, Ho, Wo]`
pub(super) fn conv2d(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    options: &ConvOptions<2>,
) -> Option<Tensor<4>> {
    if !conv2d_supported(options) {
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
