//! The autodiff op of the flex convolution: the forward, the input gradient and the weight
//! gradient all run on the tiled im2col + GEMM kernel of `host` (Burn runs the forward as
//! im2col in another layout, the input gradient as a transposed convolution and the weight
//! gradient as a convolution whose "kernel" is the whole output map).

use burn::prelude::*;
use burn::tensor::ops::ConvOptions;
use burn_dispatch::backends::Flex;
use burn_dispatch::backends::autodiff::NodeId;
use burn_dispatch::backends::autodiff::checkpoint::base::Checkpointer;
use burn_dispatch::backends::autodiff::checkpoint::strategy::NoCheckpointing;
use burn_dispatch::backends::autodiff::grads::Gradients;
use burn_dispatch::backends::autodiff::ops::{Backward, Ops, OpsKind};
use burn_dispatch::backends::flex::FlexTensor;

use super::host::{self, Geometry};
use crate::target::Target;
use burn_backend::AutodiffBackend;

use crate::flex::{
    AdTensor, FlexAd, contiguous, flex, flex_from_vec, from_ad, host_f32, inner, into_ad,
};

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
        let x = contiguous(&checkpointer.retrieve_node_output::<FlexTensor>(x_state));
        let weight = contiguous(&checkpointer.retrieve_node_output::<FlexTensor>(weight_state));
        let grad_t = inner::<4>(grad);
        let [batch, cout, ho, wo] = grad_t.dims();
        let geometry = geometry(&x, &weight, &options);
        debug_assert_eq!([cout, ho, wo], [geometry.cout, geometry.output[0], geometry.output[1]]);
        if node_x.is_some() || node_weight.is_some() {
            let w_rows = host::weight_rows(host_f32(&weight), &geometry);
            let (dx, dw) = host::backward(
                host_f32(&x),
                grad_t.clone().reshape([batch * cout, ho * wo]),
                batch,
                &w_rows,
                &geometry,
                [node_x.is_some(), node_weight.is_some()],
            );
            if let (Some(node), Some(dx)) = (node_x, dx) {
                let [ih, iw] = geometry.input;
                grads.register::<Flex>(
                    node.id,
                    flex_from_vec(dx, vec![batch, geometry.cin, ih, iw]),
                );
            }
            if let (Some(node), Some(dw)) = (node_weight, dw) {
                let [kh, kw] = geometry.kernel;
                grads
                    .register::<Flex>(node.id, flex_from_vec(dw, vec![cout, geometry.cin, kh, kw]));
            }
        }
        if let Some(node) = node_bias {
            let gb = grad_t.swap_dims(0, 1).reshape([cout as i32, -1]).sum_dim(1).reshape([cout]);
            grads.register::<Flex>(node.id, flex(gb));
        }
    }
}

/// The shapes of `conv2d(x, weight)` with `options` (contiguous flex tensors).
fn geometry(x: &FlexTensor, weight: &FlexTensor, options: &ConvOptions<2>) -> Geometry {
    let xd: [usize; 4] = x.layout().shape().to_vec().try_into().expect("4-d conv input");
    let wd: [usize; 4] = weight.layout().shape().to_vec().try_into().expect("4-d conv weight");
    let ([_, cin, h, w], [cout, _, kh, kw]) = (xd, wd);
    let ([pt, pl], [pb, pr], [sh, sw]) =
        (options.padding_begin(), options.padding_end(), options.stride);
    Geometry {
        cin,
        cout,
        input: [h, w],
        kernel: [kh, kw],
        stride: [sh, sw],
        pad: [pt, pl],
        output: [(h + pt + pb - kh) / sh + 1, (w + pl + pr - kw) / sw + 1],
    }
}

/// The host forward on flex tensors: `[B, Cin, H, W]` → `[B, Cout, Ho, Wo]`.
pub(super) fn forward_host(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    options: &ConvOptions<2>,
) -> FlexTensor {
    let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
    let g = geometry(&x, &weight, options);
    let batch = x.layout().shape()[0];
    let w_rows = host::weight_rows(host_f32(&weight), &g);
    let y = host::forward(host_f32(&x), batch, &w_rows, host_f32(&bias), &g);
    flex_from_vec(y, vec![batch, g.cout, g.output[0], g.output[1]])
}

/// Whether [`conv2d`] takes the custom path: ungrouped, undilated, and a kernel that fits in
/// the padded input (anything else is left to Burn, and its errors).
fn conv2d_supported(x: &Tensor<4>, weight: &Tensor<4>, options: &ConvOptions<2>) -> bool {
    let ([_, _, h, w], [_, _, kh, kw]) = (x.dims(), weight.dims());
    let ([pt, pl], [pb, pr]) = (options.padding_begin(), options.padding_end());
    options.groups == 1 && options.dilation == [1, 1] && h + pt + pb >= kh && w + pl + pr >= kw
}

/// `conv2d(x, weight, bias)` on the host kernel: under flex autodiff (where the weight is) with
/// [`Conv2dBackward`], or the plain forward on a flex device; `None` when the options or the
/// device are not supported (ndarray, a GPU).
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
    if !conv2d_supported(x, weight, options) {
        return None;
    }
    // a trainable layer on a frozen network's output: the weight decides (Burn's own conv
    // lifts the input to the weight's autodiff backend the same way)
    match Target::of(&weight.device()) {
        Target::FlexAutodiff => Some(conv2d_autodiff(x, weight, bias, options)),
        Target::HostInference => conv2d_inference(x, weight, bias, options),
        Target::Elsewhere => None,
    }
}

fn conv2d_autodiff(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    options: &ConvOptions<2>,
) -> Tensor<4> {
    // an input without autodiff (a frozen network's output) becomes an untracked leaf
    let x = match x.clone().try_into_primitive::<FlexAd>() {
        Ok(x) => x,
        Err(_) => FlexAd::from_inner(flex(x.clone())),
    };
    let (weight, bias) = (into_ad(weight.clone()), into_ad(bias.clone()));
    let forward = |x: &AdTensor, w: &AdTensor, b: &AdTensor| {
        forward_host(x.primitive(), w.primitive(), b.primitive(), options)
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
    from_ad(out)
}

/// The plain forward on flex tensors; `None` for another CPU backend's (ndarray).
fn conv2d_inference(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    options: &ConvOptions<2>,
) -> Option<Tensor<4>> {
    let x = x.clone().try_into_primitive::<Flex>().ok()?;
    let w = weight.clone().try_into_primitive::<Flex>().ok()?;
    let b = bias.clone().try_into_primitive::<Flex>().ok()?;
    Some(inner(forward_host(&x, &w, &b, options)))
}
