use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::prelude::*;

/// The attention blocks' feed-forward network: `Drop(fc2(Drop(GELU(fc1(x)))))`, exact GELU.
#[derive(Config, Debug)]
pub struct MlpConfig {
    /// Model width D.
    #[config(default = 64)]
    pub embed_dim: usize,
    /// Hidden width.
    #[config(default = 1024)]
    pub mlp_dim: usize,
    /// Dropout (applied twice, as the reference).
    #[config(default = 0.1)]
    pub dropout: f64,
}

/// See [`MlpConfig`].
#[derive(Module, Debug)]
pub struct Mlp {
    /// D → hidden.
    pub fc1: Linear,
    /// hidden → D.
    pub fc2: Linear,
    /// Shared dropout.
    pub dropout: Dropout,
}

impl MlpConfig {
    /// Builds the layer (xavier-uniform weights as the reference; the N(0, 1e−6) biases are
    /// replaced by zeros, which only matters for training from scratch).
    pub fn init(&self, device: &Device) -> Mlp {
        let xavier = nn::Initializer::XavierUniform { gain: 1.0 };
        Mlp {
            fc1: LinearConfig::new(self.embed_dim, self.mlp_dim)
                .with_initializer(xavier.clone())
                .init(device),
            fc2: LinearConfig::new(self.mlp_dim, self.embed_dim)
                .with_initializer(xavier)
                .init(device),
            dropout: DropoutConfig::new(self.dropout).init(),
        }
    }
}

impl Mlp {
    /// # Shapes
    /// - `x`: `[B, L, D]`
    /// - output: `[B, L, D]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        cfi2p_kernels::mlp_gelu(x, &self.fc1, &self.fc2, &self.dropout)
    }

    /// [`Mlp::forward`] for the tokens where `valid` is true; the others may come out as 0
    /// (flex training skips them, see [`cfi2p_kernels::mlp_gelu_valid`]).
    ///
    /// # Shapes
    /// - `x`: `[B, L, D]`, `valid`: `[B, L]`
    /// - output: `[B, L, D]`
    pub fn forward_valid(&self, x: Tensor<3>, valid: &Tensor<2, Bool>) -> Tensor<3> {
        cfi2p_kernels::mlp_gelu_valid(x, valid, &self.fc1, &self.fc2, &self.dropout)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes() {
        let device = Device::flex();
        let [b, l, d, m] = [2, 3, 8, 20];
        let mlp = MlpConfig::new().with_embed_dim(d).with_mlp_dim(m).init(&device);
        let x = Tensor::<3>::zeros([b, l, d], &device);
        assert_eq!(mlp.forward(x).dims(), [b, l, d]);
    }
}
