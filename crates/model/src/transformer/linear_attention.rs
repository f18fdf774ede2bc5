use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::elu;
use cfi2p_kernels::relu;

/// LoFTR-style linear-attention encoder layer (reference `LinearAttention.py`), `x` attending
/// to `y`: `φ(z) = elu(z) + 1`, `msg = LN_a(merge(heads))`, `out = x + LN_b(MLP([x ‖ msg]))`.
/// No bias anywhere, no mask, no positional encoding.
#[derive(Config, Debug)]
pub struct LinearAttentionConfig {
    /// Model width D.
    #[config(default = 64)]
    pub d_model: usize,
    /// Number of heads.
    #[config(default = 8)]
    pub nhead: usize,
    /// Denominator epsilon.
    #[config(default = 1e-6)]
    pub eps: f64,
    /// LayerNorm epsilon (PyTorch default 1e−5 here).
    #[config(default = 1e-5)]
    pub norm_eps: f64,
}

/// The MLP `Linear(2D→2D) → ReLU → Linear(2D→D)` (Sequential members 0 and 2).
#[derive(Module, Debug)]
pub struct LaMlp {
    /// 2D → 2D, no bias.
    pub m0: Linear,
    /// 2D → D, no bias.
    pub m2: Linear,
}

/// See [`LinearAttentionConfig`].
#[derive(Module, Debug)]
pub struct LinearAttention {
    /// Query projection.
    pub q_proj: Linear,
    /// Key projection.
    pub k_proj: Linear,
    /// Value projection.
    pub v_proj: Linear,
    /// Head merge.
    pub merge: Linear,
    /// Feed-forward on `[x ‖ msg]`.
    pub mlp: LaMlp,
    /// LN on the message.
    pub norm1: LayerNorm,
    /// LN on the MLP output.
    pub norm2: LayerNorm,
    /// Number of heads.
    pub nhead: usize,
    /// Denominator epsilon.
    pub eps: f64,
}

impl LinearAttentionConfig {
    /// Builds the layer.
    pub fn init(&self, device: &Device) -> LinearAttention {
        let d = self.d_model;
        assert!(
            self.nhead > 0 && d.is_multiple_of(self.nhead),
            "linear attention: d_model={d} is not divisible by nhead={}",
            self.nhead
        );
        let lin = |i, o| LinearConfig::new(i, o).with_bias(false).init(device);
        let ln = || LayerNormConfig::new(d).with_epsilon(self.norm_eps).init(device);
        LinearAttention {
            q_proj: lin(d, d),
            k_proj: lin(d, d),
            v_proj: lin(d, d),
            merge: lin(d, d),
            mlp: LaMlp { m0: lin(2 * d, 2 * d), m2: lin(2 * d, d) },
            norm1: ln(),
            norm2: ln(),
            nhead: self.nhead,
            eps: self.eps,
        }
    }
}

impl LinearAttention {
    /// # Shapes
    /// - `x`: `[B, L, D]`
    /// - `y`: `[B, S, D]`
    /// - output: `[B, L, D]`
    pub fn forward(&self, x: Tensor<3>, y: Tensor<3>) -> Tensor<3> {
        let [b, l, d] = x.dims();
        let [_, s, _] = y.dims();
        let h = self.nhead;
        let hd = d / h;
        let feature_map = |t: Tensor<4>| elu(t, 1.0).add_scalar(1.0);
        // heads first: [B, H, L, hd]
        let q = feature_map(self.q_proj.forward(x.clone()).reshape([b, l, h, hd]).swap_dims(1, 2));
        let k = feature_map(self.k_proj.forward(y.clone()).reshape([b, s, h, hd]).swap_dims(1, 2));
        // value / S as the reference (an fp16 guard), undone below
        let v = self.v_proj.forward(y).reshape([b, s, h, hd]).swap_dims(1, 2).div_scalar(s as f64);
        let kv = k.clone().swap_dims(2, 3).matmul(v); // [B, H, hd, hd]
        let k_sum = k.sum_dim(2); // [B, H, 1, hd]
        let z = (q.clone() * k_sum).sum_dim(3).add_scalar(self.eps).recip(); // [B, H, L, 1]
        let msg = (q.matmul(kv) * z).mul_scalar(s as f64); // [B, H, L, hd]
        let msg = msg.swap_dims(1, 2).reshape([b, l, d]);
        let msg = self.norm1.forward(self.merge.forward(msg));
        let cat = Tensor::cat(vec![x.clone(), msg], 2); // [B, L, 2D]
        let msg = self.mlp.m2.forward(relu(self.mlp.m0.forward(cat)));
        x + self.norm2.forward(msg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn shapes() {
        let device = Device::flex();
        let [b, l, s, d] = [2, 5, 9, 12];
        let la = LinearAttentionConfig::new().with_d_model(d).with_nhead(3).init(&device);
        let x = Tensor::<3>::random([b, l, d], Distribution::Default, &device);
        let y = Tensor::<3>::random([b, s, d], Distribution::Default, &device);
        assert_eq!(la.forward(x, y).dims(), [b, l, d]);
    }
}
