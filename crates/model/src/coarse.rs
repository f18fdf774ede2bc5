//! The coarse model (reference `CoarseI2P`, spec §2.5): proxies from both branches, 6 rounds of
//! (cross, cross, self, self) attention, scaled dot-product scores and log-domain OT.
//!
//! The coarse ground truth and loss live in `cfi2p-supervision`, not here.

use burn::module::Param;
use burn::prelude::*;

use crate::image::{ImageTransformer, ImageTransformerConfig};
use crate::point::{PointInput, PointTransformer, PointTransformerConfig, PointTransformerTrace};
use crate::trace::{Tape, Traced};
use crate::transformer::{Block, BlockConfig};
use cfi2p_kernels::log_optimal_transport;

/// Sizes of the coarse model; the defaults are the official KITTI configuration.
#[derive(Config, Debug)]
pub struct CoarseI2PConfig {
    /// Image branch.
    #[config(default = "ImageTransformerConfig::new()")]
    pub image: ImageTransformerConfig,
    /// Point branch.
    #[config(default = "PointTransformerConfig::new()")]
    pub point: PointTransformerConfig,
    /// The interaction blocks.
    #[config(default = "BlockConfig::new()")]
    pub block: BlockConfig,
    /// Interaction rounds.
    #[config(default = 6)]
    pub num_ca_layer_coarse: usize,
    /// Sinkhorn iterations.
    #[config(default = 100)]
    pub sinkhorn_iters: usize,
    /// Initial slack score α.
    #[config(default = 1.0)]
    pub bin_score_init: f64,
}

impl CoarseI2PConfig {
    /// The same sizes with every dropout probability set to 0 (the gradient fixtures' setting).
    pub fn without_dropout(self) -> Self {
        let image = self.image.clone();
        let point = self.point.clone();
        let block = self.block.clone().with_dropout(0.0);
        let image_block = image.block.clone().with_dropout(0.0);
        let point_block = point.block.clone().with_dropout(0.0);
        self.with_block(block)
            .with_image(image.with_block(image_block).with_embed_dropout(0.0))
            .with_point(point.with_block(point_block))
    }

    /// A small configuration for tests and demos: image 16×24 at 1/4 scale (patches 4 → 24
    /// proxies), width 16, 2 heads, FFN 32, 20 nodes → 6 proxies, k = 4, 1 round, 10 iterations.
    pub fn tiny() -> Self {
        let block = BlockConfig::new().with_embed_dim(16).with_num_head(2).with_mlp_dim(32);
        Self::new()
            .with_image(
                ImageTransformerConfig::new()
                    .with_image_h(16)
                    .with_image_w(24)
                    .with_patch_size(4)
                    .with_embed_dim(16)
                    .with_num_sa_layer(1)
                    .with_block(block.clone()),
            )
            .with_point(
                PointTransformerConfig::new()
                    .with_embed_dim(16)
                    .with_num_proxy(6)
                    .with_knn_k(4)
                    .with_num_knn_layer(1)
                    .with_num_sa_layer(1)
                    .with_block(block.clone()),
            )
            .with_block(block)
            .with_num_ca_layer_coarse(1)
            .with_sinkhorn_iters(10)
    }
}

/// See [`CoarseI2PConfig`].
#[derive(Module, Debug)]
pub struct CoarseI2P {
    /// Point branch.
    pub pt_transformer: PointTransformer,
    /// Image branch.
    pub img_transformer: ImageTransformer,
    /// Point-side cross attention (points attend to pixels), one per round.
    pub i2p_ca_layers: Vec<Block>,
    /// Image-side cross attention (pixels attend to points), one per round.
    pub p2i_ca_layers: Vec<Block>,
    /// Point self attention, one per round.
    pub pt_sa_layers: Vec<Block>,
    /// Image self attention, one per round.
    pub img_sa_layers: Vec<Block>,
    /// The OT slack score α, `[1]`.
    pub bin_score: Param<Tensor<1>>,
    /// Sinkhorn iterations.
    pub sinkhorn_iters: usize,
}

/// Inputs of the coarse model (one batch).
#[derive(Debug, Clone)]
pub struct CoarseInput {
    /// Network image in [0, 1], `[B, 3, 4H, 4W]`.
    pub img: Tensor<4>,
    /// Point cloud (perturbed frame), `[B, 3, N]`.
    pub pc: Tensor<3>,
    /// Nodes (FPS order; the first P are the proxies), `[B, 3, M]`.
    pub node: Tensor<3>,
    /// Nearest node of every point, `[B, N]`.
    pub pt2node: Tensor<2, Int>,
    /// Nearest of the first P nodes (the proxies) for every node, `[B, M]`: the sets `G_j`
    /// are `node2proxy[pt2node]` (the data crate's `SampleBatch::node2proxy`).
    pub node2proxy: Tensor<2, Int>,
}

/// What the coarse forward leaves for the fine stage and the losses.
#[derive(Debug, Clone)]
pub struct CoarseOutput {
    /// F_I', `[B, D, H, W]`.
    pub img_feat: Tensor<4>,
    /// F_P', `[B, D, N]`.
    pub pt_feat: Tensor<3>,
    /// Node features, `[B, D, M]`.
    pub node_feat: Tensor<3>,
    /// Pixel proxies after the interaction, `[B, I, D]`.
    pub img_proxy: Tensor<3>,
    /// Point proxies after the interaction, `[B, P, D]`.
    pub pt_proxy: Tensor<3>,
    /// OT input `img · ptᵀ / √D`, `[B, I, P]`.
    pub scores_raw: Tensor<3>,
    /// Log-OT output Z, `[B, I + 1, P + 1]`; `exp(Z)` is the reference's `data['scores']`.
    pub log_assign: Tensor<3>,
}

/// Intermediates of a traced coarse forward.
#[derive(Debug, Clone)]
pub struct CoarseTrace {
    /// Patch conv output `[B, D, Hp, Wp]`.
    pub patch_conv_out: Tensor<4>,
    /// Flattened patches + table `[B, I, D]`.
    pub pixel_embed: Tensor<3>,
    /// After each image self-attention block `[B, I, D]`.
    pub pixel_proxy_sa: Vec<Tensor<3>>,
    /// The point branch's intermediates.
    pub point: PointTransformerTrace,
    /// Point proxies before the interaction rounds, `[B, P, D]`.
    pub point_proxy_init: Tensor<3>,
    /// Pixel proxies after `p2i_ca_layers[r]`.
    pub round_img_after_p2i: Vec<Tensor<3>>,
    /// Point proxies after `i2p_ca_layers[r]`.
    pub round_pt_after_i2p: Vec<Tensor<3>>,
    /// Pixel proxies after `img_sa_layers[r]`.
    pub round_img_after_sa: Vec<Tensor<3>>,
    /// Point proxies after `pt_sa_layers[r]`.
    pub round_pt_after_sa: Vec<Tensor<3>>,
}

impl CoarseI2PConfig {
    /// Builds the model.
    pub fn init(&self, device: &Device) -> CoarseI2P {
        let d = self.block.embed_dim;
        assert!(
            self.image.embed_dim == d && self.point.embed_dim == d,
            "coarse model: widths differ (image {}, point {}, blocks {d})",
            self.image.embed_dim,
            self.point.embed_dim
        );
        let blocks =
            || (0..self.num_ca_layer_coarse).map(|_| self.block.init(device)).collect::<Vec<_>>();
        CoarseI2P {
            pt_transformer: self.point.init(device),
            img_transformer: self.image.init(device),
            i2p_ca_layers: blocks(),
            p2i_ca_layers: blocks(),
            pt_sa_layers: blocks(),
            img_sa_layers: blocks(),
            bin_score: Param::from_tensor(Tensor::from_floats(
                [self.bin_score_init as f32],
                device,
            )),
            sinkhorn_iters: self.sinkhorn_iters,
        }
    }
}

impl CoarseI2P {
    /// The coarse forward (spec §2.5).
    ///
    /// # Shapes
    /// See [`CoarseInput`] and [`CoarseOutput`].
    pub fn forward(&self, input: CoarseInput) -> CoarseOutput {
        self.run(input, Tape::Off).0
    }
}

impl Traced for CoarseI2P {
    type Input = CoarseInput;
    type Output = CoarseOutput;
    /// Every intermediate of `coarse.safetensors`.
    type Trace = CoarseTrace;

    fn run(&self, input: CoarseInput, tape: Tape) -> (CoarseOutput, Option<CoarseTrace>) {
        let CoarseInput { img, pc, node, pt2node, node2proxy } = input;
        // 1. pixel proxies (patches, then Eq. 8 self-attention)
        let emb = &self.img_transformer.embeddings;
        let img_feat = emb.mini_resnet.forward(img);
        let patch_conv_out = emb.patch_conv(img_feat.clone());
        let pixel_embed = emb.embed(patch_conv_out.clone());
        let mut img_proxy = pixel_embed.clone();
        let mut pixel_proxy_sa = Vec::new();
        for block in &self.img_transformer.sa_encoder_layers {
            img_proxy = block.forward(img_proxy.clone(), img_proxy);
            tape.push(&mut pixel_proxy_sa, &img_proxy);
        }
        // 2. point proxies (two-level hierarchy, Eq. 6–8)
        let (point, point_trace) =
            self.pt_transformer.run(PointInput { pc, node, pt2node, node2proxy }, tape);
        let mut pt_proxy = point.proxy.clone();
        let point_proxy_init = tape.keep(|| pt_proxy.clone());
        // 3. interaction rounds (cross, cross, self, self)
        let mut states: [Vec<Tensor<3>>; 4] = Default::default();
        for r in 0..self.p2i_ca_layers.len() {
            img_proxy = self.p2i_ca_layers[r].forward(img_proxy, pt_proxy.clone());
            tape.push(&mut states[0], &img_proxy);
            pt_proxy = self.i2p_ca_layers[r].forward(pt_proxy, img_proxy.clone());
            tape.push(&mut states[1], &pt_proxy);
            img_proxy = self.img_sa_layers[r].forward(img_proxy.clone(), img_proxy);
            tape.push(&mut states[2], &img_proxy);
            pt_proxy = self.pt_sa_layers[r].forward(pt_proxy.clone(), pt_proxy);
            tape.push(&mut states[3], &pt_proxy);
        }
        // 4. scores D (Eq. 9) and the log-domain OT
        let d = img_proxy.dims()[2];
        let scores_raw = img_proxy
            .clone()
            .matmul(pt_proxy.clone().swap_dims(1, 2))
            .div_scalar((d as f64).sqrt());
        let log_assign =
            log_optimal_transport(scores_raw.clone(), self.bin_score.val(), self.sinkhorn_iters);

        let out = CoarseOutput {
            img_feat,
            pt_feat: point.embeddings.pt_feat,
            node_feat: point.embeddings.node_feat,
            img_proxy,
            pt_proxy,
            scores_raw,
            log_assign,
        };
        let trace = point_trace.map(|point| {
            let [round_img_after_p2i, round_pt_after_i2p, round_img_after_sa, round_pt_after_sa] =
                states;
            CoarseTrace {
                patch_conv_out,
                pixel_embed,
                pixel_proxy_sa,
                point,
                point_proxy_init: point_proxy_init.expect("kept with the point trace"),
                round_img_after_p2i,
                round_pt_after_i2p,
                round_img_after_sa,
                round_pt_after_sa,
            }
        });
        (out, trace)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The official parameter count of the coarse part (spec §2.7).
    const COARSE_PARAMS: usize = 5_479_003;

    #[test]
    fn official_parameter_count() {
        let model = CoarseI2PConfig::new().init(&Device::flex());
        assert_eq!(crate::weights::num_parameters(&model), COARSE_PARAMS);
    }

    #[test]
    fn shapes_tiny_config() {
        let device = Device::flex();
        let cfg = CoarseI2PConfig::tiny();
        let model = cfg.init(&device);
        let [b, n, m] = [2, 50, 20];
        let (h, w, d) = (cfg.image.image_h, cfg.image.image_w, cfg.block.embed_dim);
        let (i, p) = (cfg.image.num_patches(), cfg.point.num_proxy);
        let pc = Tensor::<3>::random([b, 3, n], Distribution::Default, &device);
        let node = pc.clone().narrow(2, 0, m);
        let idx: Vec<i32> = (0..b * n).map(|k| ((k % n) % m) as i32).collect();
        let input = CoarseInput {
            img: Tensor::<4>::random([b, 3, 4 * h, 4 * w], Distribution::Default, &device),
            pc,
            node2proxy: crate::ops::nearest_indices(node.clone(), node.clone().narrow(2, 0, p)),
            node,
            pt2node: Tensor::from_data(TensorData::new(idx, [b, n]), &device),
        };
        let (out, trace) = model.forward_traced(input);
        assert_eq!(out.img_feat.dims(), [b, d, h, w]);
        assert_eq!(out.pt_feat.dims(), [b, d, n]);
        assert_eq!(out.node_feat.dims(), [b, d, m]);
        assert_eq!(out.img_proxy.dims(), [b, i, d]);
        assert_eq!(out.pt_proxy.dims(), [b, p, d]);
        assert_eq!(out.scores_raw.dims(), [b, i, p]);
        assert_eq!(out.log_assign.dims(), [b, i + 1, p + 1]);
        assert_eq!(trace.round_pt_after_sa.len(), cfg.num_ca_layer_coarse);
    }
}
