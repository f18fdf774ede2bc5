use burn::nn::{LayerNorm, LayerNormConfig};
use burn::prelude::*;

use super::{Attention, AttentionConfig, Mlp, MlpConfig};

/// The one softmax-attention block of the model (reference `Block`; `MaskAttention` when given
/// masks): pre-LN with the **same** `attention_norm` for the query input `x` and the key/value
/// input `y`, then a residual MLP. Self-attention is the paper's Eq. 8; the masked
/// cross-attention of the fine stage its Eq. 10–11.
///
/// `x ← x + Drop(Out(MHA(LN1(x), LN1(y))))`, `x ← x + MLP(LN2(x))`.
#[derive(Config, Debug)]
pub struct BlockConfig {
    /// Model width D.
    #[config(default = 64)]
    pub embed_dim: usize,
    /// Number of heads.
    #[config(default = 8)]
    pub num_head: usize,
    /// FFN hidden width.
    #[config(default = 1024)]
    pub mlp_dim: usize,
    /// Dropout (attention probabilities, output projection, MLP).
    #[config(default = 0.1)]
    pub dropout: f64,
    /// LayerNorm epsilon (1e−6 in the reference blocks).
    #[config(default = 1e-6)]
    pub norm_eps: f64,
}

/// See [`BlockConfig`].
#[derive(Module, Debug)]
pub struct Block {
    /// LN shared by the query and key/value inputs.
    pub attention_norm: LayerNorm,
    /// LN before the MLP.
    pub ffn_norm: LayerNorm,
    /// Feed-forward network.
    pub ffn: Mlp,
    /// Multi-head attention.
    pub attn: Attention,
}

/// A block's output with its attention branch (before the residual), for inspection.
#[derive(Debug, Clone)]
pub struct BlockOutput {
    /// The block output `[B, L, D]`.
    pub out: Tensor<3>,
    /// `Drop(Out(MHA(LN1(x), LN1(y))))`, `[B, L, D]`.
    pub attn_out: Tensor<3>,
}

impl BlockConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> Block {
        let ln = || LayerNormConfig::new(self.embed_dim).with_epsilon(self.norm_eps).init(device);
        Block {
            attention_norm: ln(),
            ffn_norm: ln(),
            ffn: MlpConfig::new()
                .with_embed_dim(self.embed_dim)
                .with_mlp_dim(self.mlp_dim)
                .with_dropout(self.dropout)
                .init(device),
            attn: AttentionConfig::new()
                .with_embed_dim(self.embed_dim)
                .with_num_head(self.num_head)
                .with_dropout(self.dropout)
                .init(device),
        }
    }
}

impl Block {
    /// `x` attends to `y` (`y = x` for self-attention).
    ///
    /// # Shapes
    /// - `x`: `[B, L, D]`
    /// - `y`: `[B, S, D]`
    /// - output: `[B, L, D]`
    pub fn forward(&self, x: Tensor<3>, y: Tensor<3>) -> Tensor<3> {
        self.forward_inner(x, y, None).out
    }

    /// The masked block: Q ⊙ `mask_x`, K and V ⊙ `mask_y` (true = valid). Masked tokens
    /// still get the residual and MLP updates as in the reference, except in flex training,
    /// where the MLP skips them ([`Mlp::forward_valid`]): the fine stage never lets a valid
    /// token read a masked one, so no valid output and no gradient changes.
    ///
    /// # Shapes
    /// - `x`: `[B, L, D]`, `mask_x`: `[B, L]`
    /// - `y`: `[B, S, D]`, `mask_y`: `[B, S]`
    /// - output: `[B, L, D]`
    pub fn forward_masked(
        &self,
        x: Tensor<3>,
        y: Tensor<3>,
        mask_x: Tensor<2, Bool>,
        mask_y: Tensor<2, Bool>,
    ) -> Tensor<3> {
        self.forward_inner(x, y, Some((mask_x, mask_y))).out
    }

    /// [`Block::forward`] returning the attention branch too.
    ///
    /// # Shapes
    /// - `x`: `[B, L, D]`
    /// - `y`: `[B, S, D]`
    pub fn forward_with_branch(&self, x: Tensor<3>, y: Tensor<3>) -> BlockOutput {
        self.forward_inner(x, y, None)
    }

    fn forward_inner(
        &self,
        x: Tensor<3>,
        y: Tensor<3>,
        masks: Option<(Tensor<2, Bool>, Tensor<2, Bool>)>,
    ) -> BlockOutput {
        let xn = self.attention_norm.forward(x.clone());
        let yn = self.attention_norm.forward(y);
        let valid_x = masks.as_ref().map(|(mx, _)| mx.clone());
        let attn_out = self.attn.forward(xn, yn, masks);
        let x = x + attn_out.clone();
        let h = self.ffn_norm.forward(x.clone());
        let ffn = match &valid_x {
            Some(valid) => self.ffn.forward_valid(h, valid),
            None => self.ffn.forward(h),
        };
        let out = x.clone() + ffn;
        BlockOutput { out, attn_out }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Tolerance};

    fn small(device: &Device) -> Block {
        BlockConfig::new()
            .with_embed_dim(16)
            .with_num_head(4)
            .with_mlp_dim(24)
            .with_dropout(0.0)
            .init(device)
    }

    #[test]
    fn shapes() {
        let device = Device::flex();
        let [b, l, s, d] = [2, 5, 7, 16];
        let block = small(&device);
        let x = Tensor::<3>::random([b, l, d], Distribution::Default, &device);
        let y = Tensor::<3>::random([b, s, d], Distribution::Default, &device);
        assert_eq!(block.forward(x.clone(), y.clone()).dims(), [b, l, d]);
        let mx = Tensor::<2, Int>::ones([b, l], &device).equal_elem(1);
        let my = Tensor::<2, Int>::ones([b, s], &device).equal_elem(1);
        assert_eq!(block.forward_masked(x, y, mx, my).dims(), [b, l, d]);
    }

    #[test]
    fn all_true_masks_equal_the_unmasked_block() {
        let device = Device::flex();
        let [b, l, s, d] = [2, 3, 4, 16];
        let block = small(&device);
        let x = Tensor::<3>::random([b, l, d], Distribution::Default, &device);
        let y = Tensor::<3>::random([b, s, d], Distribution::Default, &device);
        let mx = Tensor::<2, Int>::ones([b, l], &device).equal_elem(1);
        let my = Tensor::<2, Int>::ones([b, s], &device).equal_elem(1);
        block
            .forward_masked(x.clone(), y.clone(), mx, my)
            .into_data()
            .assert_approx_eq::<f32>(&block.forward(x, y).into_data(), Tolerance::absolute(1e-6));
    }

    #[test]
    fn masked_keys_do_not_depend_on_their_content() {
        let device = Device::flex();
        let [b, l, s, d] = [1, 3, 6, 16];
        let block = small(&device);
        let x = Tensor::<3>::random([b, l, d], Distribution::Default, &device);
        let y = Tensor::<3>::random([b, s, d], Distribution::Default, &device);
        // the last two keys are padding
        let my = Tensor::<2, Int>::from_ints([[1, 1, 1, 1, 0, 0]], &device).equal_elem(1);
        let mx = Tensor::<2, Int>::ones([b, l], &device).equal_elem(1);
        let changed = y.clone().slice_assign(
            [0..1, 4..6, 0..d],
            Tensor::<3>::random([1, 2, d], Distribution::Normal(5.0, 3.0), &device),
        );
        let a = block.forward_masked(x.clone(), y, mx.clone(), my.clone());
        let c = block.forward_masked(x, changed, mx, my);
        a.into_data().assert_approx_eq::<f32>(&c.into_data(), Tolerance::absolute(1e-6));
    }

    /// Training (flex autodiff, where the kernels skip masked tokens): changing the padded
    /// queries and keys moves no valid output row and no parameter gradient of a loss on them.
    #[test]
    fn training_valid_rows_do_not_depend_on_padded_tokens() {
        let device = Device::flex().autodiff();
        let [b, l, s, d] = [2, 5, 7, 16];
        let block = small(&device);
        let x = Tensor::<3>::random([b, l, d], Distribution::Default, &device);
        let y = Tensor::<3>::random([b, s, d], Distribution::Default, &device);
        let mx = Tensor::<2, Int>::from_ints([[1, 0, 1, 1, 0], [1, 1, 0, 0, 0]], &device);
        let my =
            Tensor::<2, Int>::from_ints([[1, 1, 0, 1, 1, 0, 0], [0, 1, 1, 1, 1, 1, 1]], &device);
        let (mx, my) = (mx.equal_elem(1), my.equal_elem(1));
        let noise =
            |dims: [usize; 3]| Tensor::<3>::random(dims, Distribution::Normal(4.0, 3.0), &device);
        let pad = |m: &Tensor<2, Bool>, n: usize| {
            m.clone().bool_not().unsqueeze_dim::<3>(2).expand([b, n, d])
        };
        let x2 = x.clone().mask_where(pad(&mx, l), noise([b, l, d]));
        let y2 = y.clone().mask_where(pad(&my, s), noise([b, s, d]));
        let keep = mx.clone().float().unsqueeze_dim::<3>(2);
        let w = Tensor::<3>::random([b, l, d], Distribution::Default, &device);
        let run = |x: Tensor<3>, y: Tensor<3>| {
            let out = block.forward_masked(x, y, mx.clone(), my.clone()) * keep.clone();
            let grads = (out.clone() * w.clone()).sum().backward();
            let dw = block.ffn.fc1.weight.val().grad(&grads).unwrap();
            let dq = block.attn.query.weight.val().grad(&grads).unwrap();
            (out.inner(), dw, dq)
        };
        let (a, a_fc1, a_q) = run(x, y);
        let (c, c_fc1, c_q) = run(x2, y2);
        let tol = Tolerance::absolute(1e-5);
        a.into_data().assert_approx_eq::<f32>(&c.into_data(), tol);
        a_fc1.into_data().assert_approx_eq::<f32>(&c_fc1.into_data(), tol);
        a_q.into_data().assert_approx_eq::<f32>(&c_q.into_data(), tol);
    }
}
