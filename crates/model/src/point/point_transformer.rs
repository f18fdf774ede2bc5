use burn::prelude::*;

use super::{
    GroupPointTransformer, GroupPointTransformerConfig, KnnPointTransformer,
    KnnPointTransformerConfig, MiniPointNet, MiniPointNetConfig,
};
use cfi2p_kernels::index::gather_columns;

use crate::trace::{Tape, Traced};
use crate::transformer::{Block, BlockConfig};

/// Reference `PointTransformer` (`PointViT.py`): the two-level hierarchy points → nodes →
/// proxies (spec §2.4) then `num_sa_layer` self-attention blocks on the proxies.
#[derive(Config, Debug)]
pub struct PointTransformerConfig {
    /// Input point channels (xyz).
    #[config(default = 3)]
    pub point_feat_dim: usize,
    /// Feature width d.
    #[config(default = 64)]
    pub embed_dim: usize,
    /// Number of proxies P (the first P nodes).
    #[config(default = 256)]
    pub num_proxy: usize,
    /// kNN neighbours per node.
    #[config(default = 16)]
    pub knn_k: usize,
    /// Number of kNN point-transformer layers.
    #[config(default = 3)]
    pub num_knn_layer: usize,
    /// Proxy self-attention blocks.
    #[config(default = "BlockConfig::new()")]
    pub block: BlockConfig,
    /// Number of proxy self-attention blocks.
    #[config(default = 3)]
    pub num_sa_layer: usize,
}

/// The reference point-side `Embeddings`.
#[derive(Module, Debug)]
pub struct PointEmbeddings {
    /// MiniPointNet(3 → d), shared by points and nodes.
    pub raw_point_mlp: MiniPointNet,
    /// AA 0 (points → nodes).
    pub group_transformer_0: GroupPointTransformer,
    /// MiniPointNet(2d → d) after the first feedback.
    pub point_mlp_0: MiniPointNet,
    /// AA 1 (points → nodes).
    pub group_transformer_1: GroupPointTransformer,
    /// MiniPointNet(2d → d) after the second feedback (its output is F_P').
    pub point_mlp_1: MiniPointNet,
    /// AA node (points → nodes).
    pub group_transformer_node: GroupPointTransformer,
    /// kNN point transformers on the nodes.
    pub knn_transformers: Vec<KnnPointTransformer>,
    /// AA proxy (nodes → proxies).
    pub group_transformer_proxy: GroupPointTransformer,
    /// Number of proxies.
    pub num_proxy: usize,
}

/// See [`PointTransformerConfig`].
#[derive(Module, Debug)]
pub struct PointTransformer {
    /// Proxy generation.
    pub embeddings: PointEmbeddings,
    /// Proxy self-attention blocks.
    pub sa_encoder_layers: Vec<Block>,
}

/// Inputs of the point branch (one batch).
#[derive(Debug, Clone)]
pub struct PointInput {
    /// Points, `[B, 3, N]`.
    pub pc: Tensor<3>,
    /// Nodes in FPS order (the first P are the proxies), `[B, 3, M]`.
    pub node: Tensor<3>,
    /// Nearest node of every point, `[B, N]` (values in `0..M`).
    pub pt2node: Tensor<2, Int>,
    /// Nearest proxy of every node, `[B, M]` (values in `0..P`).
    pub node2proxy: Tensor<2, Int>,
}

/// Outputs of [`PointEmbeddings`].
#[derive(Debug, Clone)]
pub struct PointEmbeddingsOutput {
    /// Proxy features after AA proxy, `[B, P, d]` (token layout).
    pub proxy_feat: Tensor<3>,
    /// F_P', `[B, d, N]`.
    pub pt_feat: Tensor<3>,
    /// Node features after the kNN layers, `[B, d, M]`.
    pub node_feat: Tensor<3>,
}

/// Intermediates of the point embeddings (fixture names in `coarse.safetensors`).
#[derive(Debug, Clone)]
pub struct PointTrace {
    /// `raw_point_mlp(pc)`, `[B, d, N]`.
    pub x_feat_raw: Tensor<3>,
    /// `raw_point_mlp(node)`, `[B, d, M]`.
    pub node_feat_raw: Tensor<3>,
    /// AA 0 output, `[B, d, M]`.
    pub node_feat_aa0: Tensor<3>,
    /// `point_mlp_0` output, `[B, d, N]`.
    pub x_feat_mlp0: Tensor<3>,
    /// AA 1 output, `[B, d, M]`.
    pub node_feat_aa1: Tensor<3>,
    /// AA node output, `[B, d, M]`.
    pub node_feat_aa_node: Tensor<3>,
    /// After each kNN layer, `[B, d, M]`.
    pub node_feat_knn: Vec<Tensor<3>>,
    /// The kNN neighbours, `[B, M, K]`.
    pub knn_idx: Tensor<3, Int>,
    /// AA proxy output before the transpose, `[B, d, P]`.
    pub proxy_feat_aa: Tensor<3>,
}

/// Outputs of [`PointTransformer`].
#[derive(Debug, Clone)]
pub struct PointTransformerOutput {
    /// Point proxies after the self-attention blocks, `[B, P, d]`.
    pub proxy: Tensor<3>,
    /// Embedding outputs (proxy features before the blocks, F_P', nodes).
    pub embeddings: PointEmbeddingsOutput,
}

/// Intermediates of the point branch.
#[derive(Debug, Clone)]
pub struct PointTransformerTrace {
    /// The embeddings' intermediates.
    pub embeddings: PointTrace,
    /// After each self-attention block, `[B, P, d]`.
    pub sa_states: Vec<Tensor<3>>,
}

impl PointTransformerConfig {
    /// Builds the branch.
    pub fn init(&self, device: &Device) -> PointTransformer {
        let d = self.embed_dim;
        assert_eq!(
            self.block.embed_dim, d,
            "point transformer: block.embed_dim={} != embed_dim={d}",
            self.block.embed_dim
        );
        let aa = || GroupPointTransformerConfig::new().with_d_model(d).init(device);
        PointTransformer {
            embeddings: PointEmbeddings {
                raw_point_mlp: MiniPointNetConfig::new(self.point_feat_dim)
                    .with_out_channels(d)
                    .init(device),
                group_transformer_0: aa(),
                point_mlp_0: MiniPointNetConfig::new(2 * d).with_out_channels(d).init(device),
                group_transformer_1: aa(),
                point_mlp_1: MiniPointNetConfig::new(2 * d).with_out_channels(d).init(device),
                group_transformer_node: aa(),
                knn_transformers: (0..self.num_knn_layer)
                    .map(|_| {
                        KnnPointTransformerConfig::new()
                            .with_d_model(d)
                            .with_k(self.knn_k)
                            .init(device)
                    })
                    .collect(),
                group_transformer_proxy: aa(),
                num_proxy: self.num_proxy,
            },
            sa_encoder_layers: (0..self.num_sa_layer).map(|_| self.block.init(device)).collect(),
        }
    }
}

impl PointEmbeddings {
    /// # Shapes
    /// See [`PointInput`] and [`PointEmbeddingsOutput`].
    pub fn forward(&self, input: PointInput) -> PointEmbeddingsOutput {
        self.run(input, Tape::Off).0
    }
}

impl Traced for PointEmbeddings {
    type Input = PointInput;
    type Output = PointEmbeddingsOutput;
    type Trace = PointTrace;

    fn run(&self, input: PointInput, tape: Tape) -> (PointEmbeddingsOutput, Option<PointTrace>) {
        let PointInput { pc, node, pt2node, node2proxy } = input;
        let [_, _, m] = node.dims();
        let p = self.num_proxy;
        assert!(p <= m, "point embeddings: num_proxy={p} > number of nodes {m}");

        // 1. shared MiniPointNet on points and on nodes
        let x_feat_raw = self.raw_point_mlp.forward(pc.clone()); // [B, d, N]
        let node_feat_raw = self.raw_point_mlp.forward(node.clone()); // [B, d, M]
        // 2. pooling and feedback, twice (SO-Net style); AA is the paper's Eq. 7 over the sets
        // of Eq. 6
        let feedback = |mlp: &MiniPointNet, x_feat: Tensor<3>, node_feat: Tensor<3>| {
            let back = gather_columns(node_feat, pt2node.clone()); // [B, d, N]
            mlp.forward(Tensor::cat(vec![x_feat, back], 1)) // [B, d, N]
        };
        let node_aa0 = self.group_transformer_0.forward(
            pc.clone(),
            x_feat_raw.clone(),
            node.clone(),
            node_feat_raw.clone(),
            pt2node.clone(),
        );
        // the per-point features are kept for the trace here and otherwise dropped at their
        // last use: held to the end, two [B, d, N] tensors (21 MB at B = 1) stayed alive
        // through the third aggregation, the eval's memory peak
        let kept_raw = tape.keep(|| (x_feat_raw.clone(), node_feat_raw));
        let x_feat_mlp0 = feedback(&self.point_mlp_0, x_feat_raw, node_aa0.clone());
        let node_aa1 = self.group_transformer_1.forward(
            pc.clone(),
            x_feat_mlp0.clone(),
            node.clone(),
            node_aa0.clone(),
            pt2node.clone(),
        );
        let kept_mlp0 = tape.keep(|| x_feat_mlp0.clone());
        let pt_feat = feedback(&self.point_mlp_1, x_feat_mlp0, node_aa1.clone());
        let node_aa_node = self.group_transformer_node.forward(
            pc,
            pt_feat.clone(),
            node.clone(),
            node_aa1.clone(),
            pt2node.clone(),
        );
        // 3. kNN point transformers on the nodes (same neighbours for every layer)
        let mut node_feat = node_aa_node.clone();
        let mut knn_states = Vec::new();
        let knn_idx = self.knn_transformers.first().map(|layer| layer.neighbours(node.clone()));
        if let Some(knn) = &knn_idx {
            for layer in &self.knn_transformers {
                node_feat = layer.forward_with_neighbours(node.clone(), node_feat, knn.clone());
                tape.push(&mut knn_states, &node_feat);
            }
        }
        // 4. proxies = the first P nodes; `node2proxy` (every node's nearest proxy) comes with
        // the batch, computed once by the data crate for the targets and the model alike
        let proxy = node.clone().narrow(2, 0, p); // [B, 3, P]
        let proxy_feat = node_feat.clone().narrow(2, 0, p); // [B, d, P]
        // 5. AA proxy (nodes → proxies, Eq. 7)
        let proxy_aa = self.group_transformer_proxy.forward(
            node,
            node_feat.clone(),
            proxy,
            proxy_feat,
            node2proxy,
        );
        let trace =
            kept_raw.zip(kept_mlp0).map(|((x_feat_raw, node_feat_raw), x_feat_mlp0)| PointTrace {
                x_feat_raw,
                node_feat_raw,
                node_feat_aa0: node_aa0,
                x_feat_mlp0,
                node_feat_aa1: node_aa1,
                node_feat_aa_node: node_aa_node,
                node_feat_knn: knn_states,
                knn_idx: knn_idx.expect("traced point embeddings need at least one kNN layer"),
                proxy_feat_aa: proxy_aa.clone(),
            });
        (PointEmbeddingsOutput { proxy_feat: proxy_aa.swap_dims(1, 2), pt_feat, node_feat }, trace)
    }
}

impl PointTransformer {
    /// # Shapes
    /// - input: see [`PointInput`]
    /// - output proxies: `[B, P, d]`
    pub fn forward(&self, input: PointInput) -> PointTransformerOutput {
        self.run(input, Tape::Off).0
    }
}

impl Traced for PointTransformer {
    type Input = PointInput;
    type Output = PointTransformerOutput;
    type Trace = PointTransformerTrace;

    fn run(
        &self,
        input: PointInput,
        tape: Tape,
    ) -> (PointTransformerOutput, Option<PointTransformerTrace>) {
        let (embeddings, embeddings_trace) = self.embeddings.run(input, tape);
        let mut proxy = embeddings.proxy_feat.clone();
        let mut sa_states = Vec::new();
        // Eq. 8: global self-attention on the proxies
        for block in &self.sa_encoder_layers {
            proxy = block.forward(proxy.clone(), proxy);
            tape.push(&mut sa_states, &proxy);
        }
        let trace =
            embeddings_trace.map(|embeddings| PointTransformerTrace { embeddings, sa_states });
        (PointTransformerOutput { proxy, embeddings }, trace)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::nearest_indices;
    use burn::tensor::Distribution;

    #[test]
    fn shapes_small_config() {
        let device = Device::flex();
        let [b, n, m, p, d, k] = [2, 37, 11, 5, 8, 4];
        let cfg = PointTransformerConfig::new()
            .with_embed_dim(d)
            .with_num_proxy(p)
            .with_knn_k(k)
            .with_num_knn_layer(2)
            .with_num_sa_layer(1)
            .with_block(BlockConfig::new().with_embed_dim(d).with_num_head(2).with_mlp_dim(12));
        let net = cfg.init(&device);
        let pc = Tensor::<3>::random([b, 3, n], Distribution::Default, &device);
        let node = pc.clone().narrow(2, 0, m);
        // every point to node (i mod m): every node owns itself
        let idx: Vec<i32> = (0..b * n).map(|i| ((i % n) % m) as i32).collect();
        let pt2node = Tensor::<2, Int>::from_data(TensorData::new(idx, [b, n]), &device);
        let node2proxy = nearest_indices(node.clone(), node.clone().narrow(2, 0, p));
        let input = PointInput { pc, node, pt2node, node2proxy };
        let (out, trace) = net.forward_traced(input.clone());
        assert_eq!(out.proxy.dims(), [b, p, d]);
        assert_eq!(out.embeddings.pt_feat.dims(), [b, d, n]);
        assert_eq!(out.embeddings.node_feat.dims(), [b, d, m]);
        assert_eq!(trace.embeddings.knn_idx.dims(), [b, m, k]);
        assert_eq!(trace.embeddings.node_feat_knn.len(), 2);
        assert_eq!(trace.sa_states.len(), 1);
        // the plain forward keeps nothing and agrees with the traced one
        let plain = net.forward(input);
        assert_eq!(plain.proxy.into_data(), out.proxy.into_data());
    }
}
