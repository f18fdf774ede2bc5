use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;

use cfi2p_kernels::index::gather_rows;
use cfi2p_kernels::{linear_relu_linear, neighbour_softmax_sum};

use crate::ops::knn_indices;

/// The reference `KnnPointTransformer(d, d, k)` (Point Transformer, ICCV'21) on node tokens:
/// `x = fc1(f)`; for neighbour j of i (k nearest by squared distance, itself included)
/// `e_ij = fc_gamma(w_qs x_i − w_ks x_j + fc_delta(p_i − p_j)) / √d`, softmax over j per
/// channel, `f'_i = fc2(Σ_j w_ij ⊙ (w_vs x_j + δ_ij)) + f_i`.
#[derive(Config, Debug)]
pub struct KnnPointTransformerConfig {
    /// Feature width d.
    #[config(default = 64)]
    pub d_model: usize,
    /// Number of neighbours.
    #[config(default = 16)]
    pub k: usize,
}

/// `Sequential(Linear, ReLU, Linear)` (members 0 and 2).
#[derive(Module, Debug)]
pub struct LinearReluLinear {
    /// First layer.
    pub m0: Linear,
    /// Second layer.
    pub m2: Linear,
}

impl LinearReluLinear {
    /// # Shapes
    /// - `x`: `[..., Cin]`
    /// - output: `[..., Cout]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        linear_relu_linear(&self.m0, &self.m2, x)
    }
}

/// See [`KnnPointTransformerConfig`].
#[derive(Module, Debug)]
pub struct KnnPointTransformer {
    /// Input projection.
    pub fc1: Linear,
    /// Output projection.
    pub fc2: Linear,
    /// Relative-position MLP.
    pub fc_delta: LinearReluLinear,
    /// Attention MLP.
    pub fc_gamma: LinearReluLinear,
    /// Query (no bias).
    pub w_qs: Linear,
    /// Key (no bias).
    pub w_ks: Linear,
    /// Value (no bias).
    pub w_vs: Linear,
    /// Number of neighbours.
    pub k: usize,
}

impl KnnPointTransformerConfig {
    /// Builds the layer.
    pub fn init(&self, device: &Device) -> KnnPointTransformer {
        let d = self.d_model;
        let lin = |i, o, bias| LinearConfig::new(i, o).with_bias(bias).init(device);
        KnnPointTransformer {
            fc1: lin(d, d, true),
            fc2: lin(d, d, true),
            fc_delta: LinearReluLinear { m0: lin(3, d, true), m2: lin(d, d, true) },
            fc_gamma: LinearReluLinear { m0: lin(d, d, true), m2: lin(d, d, true) },
            w_qs: lin(d, d, false),
            w_ks: lin(d, d, false),
            w_vs: lin(d, d, false),
            k: self.k,
        }
    }
}

impl KnnPointTransformer {
    /// The neighbour indices the layer uses.
    ///
    /// # Shapes
    /// - `xyz`: `[B, 3, N]`
    /// - output: `[B, N, K]`
    pub fn neighbours(&self, xyz: Tensor<3>) -> Tensor<3, Int> {
        knn_indices(xyz.swap_dims(1, 2), self.k)
    }

    /// # Shapes
    /// - `xyz`: `[B, 3, N]`
    /// - `features`: `[B, d, N]`
    /// - output: `[B, d, N]`
    pub fn forward(&self, xyz: Tensor<3>, features: Tensor<3>) -> Tensor<3> {
        let knn = self.neighbours(xyz.clone());
        self.forward_with_neighbours(xyz, features, knn)
    }

    /// [`KnnPointTransformer::forward`] with given neighbours (computed once for a stack of
    /// layers on the same points).
    ///
    /// # Shapes
    /// - `xyz`: `[B, 3, N]`
    /// - `features`: `[B, d, N]`
    /// - `knn`: `[B, N, K]`
    /// - output: `[B, d, N]`
    pub fn forward_with_neighbours(
        &self,
        xyz: Tensor<3>,
        features: Tensor<3>,
        knn: Tensor<3, Int>,
    ) -> Tensor<3> {
        let [b, n, k] = knn.dims();
        let xyz = xyz.swap_dims(1, 2); // [B, N, 3]
        let f = features.swap_dims(1, 2); // [B, N, d]
        let d = f.dims()[2];
        let knn = knn.reshape([b, n * k]);
        let knn_xyz = gather_rows(xyz.clone(), knn.clone()).reshape([b, n, k, 3]);
        let x = self.fc1.forward(f.clone());
        let q = self.w_qs.forward(x.clone()); // [B, N, d]
        let kk = gather_rows(self.w_ks.forward(x.clone()), knn.clone()).reshape([b, n, k, d]);
        let v = gather_rows(self.w_vs.forward(x), knn).reshape([b, n, k, d]);
        let pos_enc = self.fc_delta.forward(xyz.unsqueeze_dim::<4>(2) - knn_xyz); // [B, N, K, d]
        let attn = self.fc_gamma.forward(q.unsqueeze_dim::<4>(2) - kk + pos_enc.clone());
        let res = neighbour_softmax_sum(attn.div_scalar((d as f64).sqrt()), v + pos_enc);
        (self.fc2.forward(res) + f).swap_dims(1, 2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn shapes() {
        let device = Device::flex();
        let [b, d, n, k] = [2, 8, 11, 4];
        let layer = KnnPointTransformerConfig::new().with_d_model(d).with_k(k).init(&device);
        let xyz = Tensor::<3>::random([b, 3, n], Distribution::Default, &device);
        let f = Tensor::<3>::random([b, d, n], Distribution::Default, &device);
        assert_eq!(layer.neighbours(xyz.clone()).dims(), [b, n, k]);
        assert_eq!(layer.forward(xyz, f).dims(), [b, d, n]);
    }
}
