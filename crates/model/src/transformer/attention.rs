use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::prelude::*;

/// Multi-head scaled dot-product attention with biased Q/K/V/out projections (reference
/// `Attention` in `CoarseI2P.py` / `ImageViT.py` / `PointViT.py` / `FineI2P.py`).
#[derive(Config, Debug)]
pub struct AttentionConfig {
    /// Model width D.
    #[config(default = 64)]
    pub embed_dim: usize,
    /// Number of heads (head width D / heads).
    #[config(default = 8)]
    pub num_head: usize,
    /// Dropout on the attention probabilities and after the output projection.
    #[config(default = 0.1)]
    pub dropout: f64,
}

/// See [`AttentionConfig`].
#[derive(Module, Debug)]
pub struct Attention {
    /// Query projection.
    pub query: Linear,
    /// Key projection.
    pub key: Linear,
    /// Value projection.
    pub value: Linear,
    /// Output projection.
    pub out: Linear,
    /// Dropout on the probabilities.
    pub attn_dropout: Dropout,
    /// Dropout after `out`.
    pub proj_dropout: Dropout,
    /// Number of heads.
    pub num_head: usize,
}

impl AttentionConfig {
    /// Builds the layer.
    pub fn init(&self, device: &Device) -> Attention {
        assert!(
            self.num_head > 0 && self.embed_dim.is_multiple_of(self.num_head),
            "attention: embed_dim={} is not divisible by num_head={}",
            self.embed_dim,
            self.num_head
        );
        let lin = || LinearConfig::new(self.embed_dim, self.embed_dim).init(device);
        Attention {
            query: lin(),
            key: lin(),
            value: lin(),
            out: lin(),
            attn_dropout: DropoutConfig::new(self.dropout).init(),
            proj_dropout: DropoutConfig::new(self.dropout).init(),
            num_head: self.num_head,
        }
    }
}

impl Attention {
    /// `x` attends to `y`. With masks, Q is multiplied by `mask_x` and K, V by `mask_y`
    /// (the fine stage's `MaskAttention`): a masked key gets logit 0 and value 0, a masked query
    /// attends uniformly; no logit is set to −∞. (Flex training skips the masked queries and
    /// keys: [`cfi2p_kernels::attention_masked`].)
    ///
    /// # Shapes
    /// - `x`: `[B, L, D]` (already normalised)
    /// - `y`: `[B, S, D]` (already normalised)
    /// - `masks`: `([B, L], [B, S])`, true = valid
    /// - output: `[B, L, D]`
    pub fn forward(
        &self,
        x: Tensor<3>,
        y: Tensor<3>,
        masks: Option<(Tensor<2, Bool>, Tensor<2, Bool>)>,
    ) -> Tensor<3> {
        let d = x.dims()[2];
        let q = self.query.forward(x);
        let k = self.key.forward(y.clone());
        let v = self.value.forward(y);
        let scale = 1.0 / ((d / self.num_head) as f64).sqrt();
        let (heads, dropout) = (self.num_head, &self.attn_dropout);
        let context = match &masks {
            Some((mx, my)) => {
                cfi2p_kernels::attention_masked(q, k, v, (mx, my), heads, scale, dropout)
            }
            None => cfi2p_kernels::attention(q, k, v, heads, scale, dropout),
        };
        self.proj_dropout.forward(self.out.forward(context))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_cross_attention() {
        let device = Device::flex();
        let [b, l, s, d, h] = [3, 5, 7, 12, 4];
        let attn = AttentionConfig::new().with_embed_dim(d).with_num_head(h).init(&device);
        let x = Tensor::<3>::random([b, l, d], burn::tensor::Distribution::Default, &device);
        let y = Tensor::<3>::random([b, s, d], burn::tensor::Distribution::Default, &device);
        assert_eq!(attn.forward(x, y, None).dims(), [b, l, d]);
    }

    #[test]
    #[should_panic(expected = "not divisible")]
    fn rejects_indivisible_heads() {
        let _ = AttentionConfig::new().with_embed_dim(10).with_num_head(3).init(&Device::flex());
    }
}
