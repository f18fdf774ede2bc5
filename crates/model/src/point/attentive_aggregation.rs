use burn::nn::conv::Conv1d;
use burn::prelude::*;

use super::conv_bn_relu_res1d::conv1;
use cfi2p_kernels::index::gather_columns;
use cfi2p_kernels::{conv_relu_conv, folded_projections, group_softmax_sum, pointwise_conv1d};

/// Attentive aggregation, the reference `GroupPointTransformer(d, d)` (`PointNN.py`): pools
/// variable-size groups of members (points) into their centres (nodes) with vector attention
/// and a per-group, per-channel softmax: the paper's Eq. 7.
///
/// For member i of centre g(i): `q = w_qs(fc1_1(h_g))`, `k = w_ks(fc1_0(f_i))`,
/// `v = w_vs(fc1_0(f_i))`, `δ = fc_delta(p_i − c_g)`, `e = fc_gamma(q − k + δ) / √d`;
/// `w = softmax_group(e)`; `h'_g = fc2(Σ_i w_i ⊙ (v_i + δ_i)) + h_g`.
#[derive(Config, Debug)]
pub struct GroupPointTransformerConfig {
    /// Feature width d.
    #[config(default = 64)]
    pub d_model: usize,
}

/// `Sequential(Conv1d, ReLU, Conv1d)` (members 0 and 2).
#[derive(Module, Debug)]
pub struct ConvReluConv1d {
    /// First conv.
    pub m0: Conv1d,
    /// Second conv.
    pub m2: Conv1d,
}

impl ConvReluConv1d {
    /// # Shapes
    /// - `x`: `[B, Cin, N]`
    /// - output: `[B, Cout, N]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        conv_relu_conv(&self.m0, &self.m2, x)
    }
}

/// See [`GroupPointTransformerConfig`].
#[derive(Module, Debug)]
pub struct GroupPointTransformer {
    /// Member feature projection.
    pub fc1_0: Conv1d,
    /// Centre feature projection.
    pub fc1_1: Conv1d,
    /// Output projection.
    pub fc2: Conv1d,
    /// Relative-position MLP (3 → d → d).
    pub fc_delta: ConvReluConv1d,
    /// Attention MLP.
    pub fc_gamma: ConvReluConv1d,
    /// Query (no bias).
    pub w_qs: Conv1d,
    /// Key (no bias).
    pub w_ks: Conv1d,
    /// Value (no bias).
    pub w_vs: Conv1d,
}

impl GroupPointTransformerConfig {
    /// Builds the layer.
    pub fn init(&self, device: &Device) -> GroupPointTransformer {
        let d = self.d_model;
        GroupPointTransformer {
            fc1_0: conv1(d, d, true, device),
            fc1_1: conv1(d, d, true, device),
            fc2: conv1(d, d, true, device),
            fc_delta: ConvReluConv1d {
                m0: conv1(3, d, true, device),
                m2: conv1(d, d, true, device),
            },
            fc_gamma: ConvReluConv1d {
                m0: conv1(d, d, true, device),
                m2: conv1(d, d, true, device),
            },
            w_qs: conv1(d, d, false, device),
            w_ks: conv1(d, d, false, device),
            w_vs: conv1(d, d, false, device),
        }
    }
}

impl GroupPointTransformer {
    /// The number of centres is `node.dims()[2]` (passed explicitly; empty centres get
    /// `fc2(0) + h_g`).
    ///
    /// # Shapes
    /// - `xyz`: `[B, 3, N]` member positions
    /// - `xyz_features`: `[B, d, N]`
    /// - `node`: `[B, 3, G]` centre positions
    /// - `node_features`: `[B, d, G]`
    /// - `idx`: `[B, N]` member → centre, values in `0..G`
    /// - output: `[B, d, G]`
    pub fn forward(
        &self,
        xyz: Tensor<3>,
        xyz_features: Tensor<3>,
        node: Tensor<3>,
        node_features: Tensor<3>,
        idx: Tensor<2, Int>,
    ) -> Tensor<3> {
        let [_, d, _] = xyz_features.dims();
        let num_groups = node.dims()[2];
        // k = w_ks(fc1_0(f)), v = w_vs(fc1_0(f)), each [B, d, N]
        let [k, v] = folded_projections(&self.fc1_0, [&self.w_ks, &self.w_vs], xyz_features);
        let xx = pointwise_conv1d(&self.fc1_1, node_features.clone()); // [B, d, G]
        let q = gather_columns(pointwise_conv1d(&self.w_qs, xx), idx.clone()); // [B, d, N]
        let centers = gather_columns(node, idx.clone()); // [B, 3, N]
        let pos_enc = self.fc_delta.forward(xyz - centers); // [B, d, N]
        // both sums before fc_gamma, so its two [B, d, N] activations are not live beside v
        // and pos_enc as well (the eval's memory peak is in these layers)
        let logits_in = q - k + pos_enc.clone();
        let values = v + pos_enc;
        let attn = self.fc_gamma.forward(logits_in).div_scalar((d as f64).sqrt());
        // per-group, per-channel softmax and weighted sum
        let res = group_softmax_sum(attn, values, idx, num_groups); // [B, d, G]
        pointwise_conv1d(&self.fc2, res) + node_features
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Tolerance};

    #[test]
    fn shapes_and_member_permutation_invariance() {
        let device = Device::flex();
        let [b, d, n, g] = [2, 8, 9, 4];
        let aa = GroupPointTransformerConfig::new().with_d_model(d).init(&device);
        let xyz = Tensor::<3>::random([b, 3, n], Distribution::Default, &device);
        let feats = Tensor::<3>::random([b, d, n], Distribution::Default, &device);
        let node = Tensor::<3>::random([b, 3, g], Distribution::Default, &device);
        let node_feats = Tensor::<3>::random([b, d, g], Distribution::Default, &device);
        let idx = Tensor::<2, Int>::from_ints(
            [[0, 1, 2, 3, 0, 1, 2, 3, 0], [3, 3, 2, 2, 1, 1, 0, 0, 0]],
            &device,
        );
        let out =
            aa.forward(xyz.clone(), feats.clone(), node.clone(), node_feats.clone(), idx.clone());
        assert_eq!(out.dims(), [b, d, g]);
        // reversing the member order must not change the pooled result
        let rev = Tensor::<1, Int>::from_ints([8, 7, 6, 5, 4, 3, 2, 1, 0], &device);
        let out_rev = aa.forward(
            xyz.select(2, rev.clone()),
            feats.select(2, rev.clone()),
            node,
            node_feats,
            idx.select(1, rev),
        );
        out.into_data().assert_approx_eq::<f32>(&out_rev.into_data(), Tolerance::absolute(1e-5));
    }
}
