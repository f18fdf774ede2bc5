use burn::module::Param;
use burn::prelude::*;
use cfi2p_kernels::index::gather_columns;
use cfi2p_kernels::log_optimal_transport;
use cfi2p_kernels::readback;
use serde::{Deserialize, Serialize};

use super::extraction::{CountRule, Extraction, ExtractionInput, extract_correspondences};
use super::sampling::{
    PointSets, SplitMix64, choose_candidates, choose_patches, patch_pixels, resample_points,
};
use crate::coarse::{CoarseI2P, CoarseI2PConfig, CoarseInput, CoarseOutput};
use crate::image::{ResidualBlock2d, ResidualBlock2dConfig};
use crate::point::{ConvBnReluRes1d, ConvBnReluRes1dConfig};
use crate::trace::{Tape, Traced};
use crate::transformer::{
    Block, BlockConfig, LinearAttention, LinearAttentionConfig, sinusoid_encoding_2d,
};

/// The value the reference writes into masked fine scores before the OT.
pub const FINE_MASK_VALUE: f64 = -1e6;

/// How invalid pixels / points enter the fine OT.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum FineScoreMask {
    /// As coded: masked rows and columns set to −1e6 (they send all mass to the dustbins).
    #[default]
    Fill,
    /// As the paper writes it: scores multiplied by the masks (masked entries become 0).
    Multiply,
}

/// Sizes and switches of the fine model; the defaults are the official KITTI configuration.
#[derive(Config, Debug)]
pub struct FineI2PConfig {
    /// The frozen coarse model.
    #[config(default = "CoarseI2PConfig::new()")]
    pub coarse: CoarseI2PConfig,
    /// The fine masked blocks.
    #[config(default = "BlockConfig::new()")]
    pub block: BlockConfig,
    /// ConvBNReLURes1D blocks fusing nodes with their proxy.
    #[config(default = 2)]
    pub node_fuse_res_num: usize,
    /// Residual blocks fusing pixels with their proxy.
    #[config(default = 2)]
    pub img_fuse_res_num: usize,
    /// Rounds of the 4 linear-attention layers.
    #[config(default = 4)]
    pub linear_attention_num: usize,
    /// Linear-attention heads.
    #[config(default = 8)]
    pub la_head_num: usize,
    /// Residual blocks after the 2-D encoding.
    #[config(default = 3)]
    pub pixel_pos_embed_convs_res_num: usize,
    /// ConvBNReLURes1D blocks of the point head.
    #[config(default = 3)]
    pub pt_head_res_num: usize,
    /// Masked interaction rounds.
    #[config(default = 3)]
    pub num_ca_layer_fine: usize,
    /// Sinkhorn iterations.
    #[config(default = 100)]
    pub sinkhorn_iters: usize,
    /// Resampled points per candidate set n.
    #[config(default = 65)]
    pub pt_sample_num: usize,
    /// Patches per candidate k.
    #[config(default = 3)]
    pub topk_proxy: usize,
    /// Test-time threshold on the coarse scores.
    #[config(default = 0.01)]
    pub coarse_matching_thres: f64,
    /// Fine score masking.
    #[config(default = "FineScoreMask::Fill")]
    pub score_mask: FineScoreMask,
    /// Run the frozen coarse model in training mode when the fine model trains (spec §4.2
    /// quirk 15, what the released training does); `false` keeps it in evaluation mode.
    #[config(default = false)]
    pub coarse_train_mode: bool,
    /// Initial slack score α of the fine OT.
    #[config(default = 1.0)]
    pub bin_score_init: f64,
}

/// See [`FineI2PConfig`]. Field names are the reference's (`FineI2P.py`).
#[derive(Module, Debug)]
pub struct FineI2P {
    /// The coarse model (frozen: run without gradients).
    pub coarse_model: CoarseI2P,
    /// Node fusion.
    pub node_fuse_convs: Vec<ConvBnReluRes1d>,
    /// Node self linear attention.
    pub node_self_la: Vec<LinearAttention>,
    /// Nodes attend to pixels (updates the nodes).
    pub pixel_to_node_la: Vec<LinearAttention>,
    /// Pixels attend to nodes (updates the pixels).
    pub node_to_pixel_la: Vec<LinearAttention>,
    /// Pixel self linear attention.
    pub pixel_self_la: Vec<LinearAttention>,
    /// Point head.
    pub point_fuse_convs: Vec<ConvBnReluRes1d>,
    /// Image fusion.
    pub img_fuse_convs: Vec<ResidualBlock2d>,
    /// Pixel head after the 2-D encoding.
    pub pixel_pos_embed_convs: Vec<ResidualBlock2d>,
    /// Points attend to pixels.
    pub i2p_ca_layers: Vec<Block>,
    /// Pixels attend to points.
    pub p2i_ca_layers: Vec<Block>,
    /// Point self attention.
    pub pt_sa_layers: Vec<Block>,
    /// Pixel self attention.
    pub img_sa_layers: Vec<Block>,
    /// Fine OT slack score α, `[1]`.
    pub bin_score: Param<Tensor<1>>,
    /// Sinkhorn iterations.
    pub sinkhorn_iters: usize,
    /// n.
    pub pt_sample_num: usize,
    /// k.
    pub topk_proxy: usize,
    /// Coarse threshold.
    pub coarse_matching_thres: f64,
    /// Patch size at 1/4 scale.
    pub patch_size: usize,
    /// Whether the fine OT input is masked by multiplication instead of −1e6.
    pub multiply_mask: bool,
    /// Quirk 15 switch.
    pub coarse_train_mode: bool,
}

/// Which candidates and patch ranking the fine stage uses.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // two tensor handles, built once per forward
pub enum Candidates {
    /// Evaluation: coarse scores thresholded at `coarse_matching_thres`, patches ranked by them.
    Predicted,
    /// Training: sets with Σ W^c > 0, patches ranked by the GT counts (spec §2.6 f, h).
    GroundTruth {
        /// W^c without dustbins, `[B, I, P]`.
        scores_gt: Tensor<3>,
        /// In-picture point counts per (patch, set), `[B, I, P]`.
        num_map: Tensor<3>,
    },
}

/// Recorded draws to replay instead of sampling (the fixtures record both).
#[derive(Debug, Clone, Default)]
pub struct SamplingReplay {
    /// Point indices per candidate `[L, n]` (into the sample's N points).
    pub pt_idx: Option<Vec<i64>>,
    /// Patch indices per candidate `[L, k]`, random fills included.
    pub top_patches: Option<Vec<i64>>,
    /// Seed of the random patch fills when `top_patches` is not given.
    pub seed: u64,
}

/// Fine-stage inputs.
#[derive(Debug, Clone)]
pub struct FineInput {
    /// The coarse inputs.
    pub coarse: CoarseInput,
    /// Float projections `(u, v)` of the points at 1/4 scale, `[B, 2, N]` (gathered for the
    /// fine GT and the inlier statistics).
    pub point_xy_float: Tensor<3>,
}

/// The fine features F_I'' and F_P'' (spec §2.6 a–e).
#[derive(Debug, Clone)]
pub struct FineFeatures {
    /// F_I'', `[B, D, H, W]`.
    pub img_feat_fine: Tensor<4>,
    /// F_P'', `[B, D, N]`.
    pub pt_feat_fine: Tensor<3>,
}

/// Intermediates of [`FineI2P::features`] (fixture names in `fine.safetensors`).
#[derive(Debug, Clone)]
pub struct FeatureTrace {
    /// After `node_fuse_convs[0]`, `[B, D, M]`.
    pub node_fused_conv0: Tensor<3>,
    /// Fused nodes (LA input), `[B, D, M]`.
    pub node_fused: Tensor<3>,
    /// Fused pixels (LA input), `[B, D, H, W]`.
    pub img_fused: Tensor<4>,
    /// Node tokens after each node-updating LA layer, `[B, M, D]` each.
    pub la_node_states: Vec<Tensor<3>>,
    /// Pixel tokens after each pixel-updating LA layer, `[B, H·W, D]` each.
    pub la_pixel_states: Vec<Tensor<3>>,
}

/// The sampled candidates (host values and their tensors).
#[derive(Debug, Clone)]
pub struct FineSampling {
    /// Batch index of each candidate, `L`.
    pub b_idx: Vec<usize>,
    /// Set (proxy) index of each candidate, `L`.
    pub n_idx: Vec<usize>,
    /// Points per set `[B, P]`.
    pub set_sizes: Vec<Vec<usize>>,
    /// Sampled point indices `[L·n]`.
    pub pt_idx: Vec<i64>,
    /// Point mask M^P `[L, n]`.
    pub pt_mask: Tensor<2, Bool>,
    /// Patches used `[L·k]` (random fills included).
    pub top_patches: Vec<i64>,
    /// Patch validity `[L·k]`.
    pub patch_valid: Vec<bool>,
    /// Pixel coordinates `(x, y)`, `[L, 2, k·p²]`.
    pub pixel_xy: Tensor<3, Int>,
    /// Pixel mask M^I `[L, k·p²]`.
    pub pixel_mask: Tensor<2, Bool>,
    /// Point projections `[L, 2, n]`.
    pub point_xy: Tensor<3>,
    /// Sampled 3-D points `[L, 3, n]`.
    pub point_3d: Tensor<3>,
    /// The candidate's column of the (thresholded in eval) coarse scores `[L, I]`.
    pub coarse_scores: Tensor<2>,
}

/// The candidates' tokens entering the masked blocks.
#[derive(Debug, Clone)]
pub struct CandidateTokens {
    /// Pixel tokens F^s_I, `[L, k·p², D]`.
    pub pix: Tensor<3>,
    /// Point tokens F^s_q, `[L, n, D]`.
    pub pts: Tensor<3>,
}

/// What [`FineI2P::match_candidates`] returns.
#[derive(Debug, Clone)]
pub struct FineMatch {
    /// The masked score matrix D̂ of Eq. 12 (the OT input), `[L, k·p², n]`.
    pub fine_scores_masked: Tensor<3>,
    /// Fine log-OT output (log Ŝ), `[L, k·p² + 1, n + 1]`.
    pub fine_log_assign: Tensor<3>,
}

/// Intermediates of [`FineI2P::match_candidates`].
#[derive(Debug, Clone)]
pub struct MatchTrace {
    /// Per round: pixels after p2i, pixels after sa `[L, k·p², D]`.
    pub pix_states: Vec<[Tensor<3>; 2]>,
    /// Per round: points after i2p, points after sa `[L, n, D]`.
    pub pts_states: Vec<[Tensor<3>; 2]>,
}

/// What the fine forward produces.
#[derive(Debug, Clone)]
pub struct FineOutput {
    /// The coarse outputs.
    pub coarse: CoarseOutput,
    /// Coarse scores S without dustbins, `exp(Z)[:, :I, :P]`, thresholded in evaluation (the
    /// caller's tensors are not modified), `[B, I, P]`.
    pub coarse_scores: Tensor<3>,
    /// Fine features.
    pub features: FineFeatures,
    /// Candidates and samples.
    pub sampling: FineSampling,
    /// Fine log-OT output `[L, k·p² + 1, n + 1]`.
    pub fine_log_assign: Tensor<3>,
}

/// Every intermediate of a traced fine forward (`fine.safetensors`).
#[derive(Debug, Clone)]
pub struct FineTrace {
    /// The features' intermediates.
    pub features: FeatureTrace,
    /// The tokens entering the masked blocks.
    pub tokens: CandidateTokens,
    /// The masked blocks' states.
    pub matching: MatchTrace,
    /// The masked OT input D̂ `[L, k·p², n]`.
    pub fine_scores_masked: Tensor<3>,
}

/// The arguments of a fine forward, as one value (the [`Traced`] input).
#[derive(Debug, Clone)]
pub struct FineRequest {
    /// The batch.
    pub input: FineInput,
    /// Where the candidates come from.
    pub candidates: Candidates,
    /// Draws to replay, and the seed of the random patch fills.
    pub replay: SamplingReplay,
}

impl FineI2PConfig {
    /// A small network for CPU demos and tests (the train crate's `preset = "tiny"`):
    /// [`CoarseI2PConfig::tiny`] widened to a 64×16 grid at 1/4 scale (4×4 patches → 64 pixel
    /// proxies, 16 point proxies), with a one-round fine stage.
    pub fn tiny() -> Self {
        let base = CoarseI2PConfig::tiny();
        let image = base.image.clone().with_image_h(16).with_image_w(64);
        let point = base.point.clone().with_num_proxy(16);
        let coarse = base.with_image(image).with_point(point).with_sinkhorn_iters(20);
        Self::new()
            .with_block(coarse.block.clone())
            .with_coarse(coarse)
            .with_node_fuse_res_num(1)
            .with_img_fuse_res_num(1)
            .with_linear_attention_num(1)
            .with_la_head_num(2)
            .with_pixel_pos_embed_convs_res_num(1)
            .with_pt_head_res_num(1)
            .with_num_ca_layer_fine(1)
            .with_sinkhorn_iters(20)
            .with_pt_sample_num(16)
    }

    /// The same sizes with every dropout probability (coarse model included) set to 0.
    pub fn without_dropout(self) -> Self {
        let coarse = self.coarse.clone().without_dropout();
        let block = self.block.clone().with_dropout(0.0);
        self.with_coarse(coarse).with_block(block)
    }

    /// Builds the model.
    pub fn init(&self, device: &Device) -> FineI2P {
        let f = self.block.embed_dim;
        assert_eq!(
            self.coarse.block.embed_dim, f,
            "fine model: width {f} != coarse width {}",
            self.coarse.block.embed_dim
        );
        let res1d = |n: usize| {
            (0..n)
                .map(|i| ConvBnReluRes1dConfig::new(if i == 0 { 2 * f } else { f }, f).init(device))
                .collect()
        };
        let res2d = |n: usize, first_in: usize| {
            (0..n)
                .map(|i| {
                    ResidualBlock2dConfig::new(if i == 0 { first_in } else { f }, f).init(device)
                })
                .collect()
        };
        let la = || {
            (0..self.linear_attention_num)
                .map(|_| {
                    LinearAttentionConfig::new()
                        .with_d_model(f)
                        .with_nhead(self.la_head_num)
                        .init(device)
                })
                .collect()
        };
        let blocks = || (0..self.num_ca_layer_fine).map(|_| self.block.init(device)).collect();
        FineI2P {
            coarse_model: self.coarse.init(device),
            node_fuse_convs: res1d(self.node_fuse_res_num),
            node_self_la: la(),
            pixel_to_node_la: la(),
            node_to_pixel_la: la(),
            pixel_self_la: la(),
            point_fuse_convs: res1d(self.pt_head_res_num),
            img_fuse_convs: res2d(self.img_fuse_res_num, 2 * f),
            pixel_pos_embed_convs: res2d(self.pixel_pos_embed_convs_res_num, f),
            i2p_ca_layers: blocks(),
            p2i_ca_layers: blocks(),
            pt_sa_layers: blocks(),
            img_sa_layers: blocks(),
            bin_score: Param::from_tensor(Tensor::from_floats(
                [self.bin_score_init as f32],
                device,
            )),
            sinkhorn_iters: self.sinkhorn_iters,
            pt_sample_num: self.pt_sample_num,
            topk_proxy: self.topk_proxy,
            coarse_matching_thres: self.coarse_matching_thres,
            patch_size: self.coarse.image.patch_size,
            multiply_mask: self.score_mask == FineScoreMask::Multiply,
            coarse_train_mode: self.coarse_train_mode,
        }
    }
}

/// The paper's Fig. 3, right half: coarse proxies → fused fine features → candidate sets and
/// their patches → masked point–pixel interaction → fine OT. The test-time selection of
/// Eq. 13–14 is [`extract_correspondences`].
impl FineI2P {
    /// The whole fine forward.
    ///
    /// # Shapes
    /// - `input`: see [`FineInput`] (`B` samples, `N` points, `M` nodes)
    /// - output: see [`FineOutput`] (`L` candidates, `m = k·p²` pixels, `n` points each)
    pub fn forward(
        &self,
        input: FineInput,
        candidates: &Candidates,
        replay: &SamplingReplay,
    ) -> FineOutput {
        let request = FineRequest { input, candidates: candidates.clone(), replay: replay.clone() };
        self.run(request, Tape::Off).0
    }

    /// Stage 1: the coarse forward as the fine stage runs it: without gradients, in evaluation
    /// mode unless `coarse_train_mode` (quirk 15) is set and the device is an autodiff one.
    pub fn run_coarse(&self, input: CoarseInput) -> CoarseOutput {
        let device = input.img.device();
        if self.coarse_train_mode && device.is_autodiff() {
            let out = self.coarse_model.forward(input);
            detach_coarse(out)
        } else {
            let inner = self.coarse_model.clone().valid();
            let out = inner.forward(CoarseInput {
                img: input.img.inner(),
                pc: input.pc.inner(),
                node: input.node.inner(),
                pt2node: input.pt2node.inner(),
                node2proxy: input.node2proxy.inner(),
            });
            lift_coarse(out, &device)
        }
    }

    /// Stage 2: coarse scores S without the slack row and column, thresholded at
    /// `coarse_matching_thres` for predicted candidates.
    ///
    /// # Shapes
    /// - `log_assign`: `[B, I + 1, P + 1]`; output `[B, I, P]`
    pub fn coarse_scores(&self, log_assign: &Tensor<3>, candidates: &Candidates) -> Tensor<3> {
        let [b, ni1, np1] = log_assign.dims();
        let scores = log_assign.clone().detach().slice([0..b, 0..ni1 - 1, 0..np1 - 1]).exp();
        match candidates {
            Candidates::Predicted => {
                let low = scores.clone().lower_elem(self.coarse_matching_thres);
                scores.mask_fill(low, 0.0)
            }
            Candidates::GroundTruth { .. } => scores,
        }
    }

    /// Stage 3: fine features F_I'' and F_P'' from the coarse outputs (spec §2.6 a–e; the
    /// paper's "concatenate the upsampled proxies and fine-level features").
    ///
    /// # Shapes
    /// - `pt2node`: `[B, N]`, `node2proxy`: `[B, M]`; see [`FineFeatures`] for the outputs
    pub fn features(
        &self,
        coarse: &CoarseOutput,
        pt2node: Tensor<2, Int>,
        node2proxy: Tensor<2, Int>,
        tape: Tape,
    ) -> (FineFeatures, Option<FeatureTrace>) {
        let [b, d, h, w] = coarse.img_feat.dims();
        let p = self.patch_size;
        // (a) node fusion with each node's proxy
        let pt_proxy = coarse.pt_proxy.clone().swap_dims(1, 2); // [B, D, P]
        let node_proxy = gather_columns(pt_proxy, node2proxy); // [B, D, M]
        let mut node = Tensor::cat(vec![coarse.node_feat.clone(), node_proxy], 1); // [B, 2D, M]
        let mut node_fused_conv0 = None;
        for layer in &self.node_fuse_convs {
            node = layer.forward(node);
            if tape.is_on() && node_fused_conv0.is_none() {
                node_fused_conv0 = Some(node.clone());
            }
        }
        let node_fused = tape.keep(|| node.clone());
        // (b) image fusion with the nearest-upsampled pixel proxies
        let (hp, wp) = (h / p, w / p);
        let img_proxy = coarse.img_proxy.clone().swap_dims(1, 2).reshape([b, d, hp, 1, wp, 1]);
        let up = img_proxy.expand([b, d, hp, p, wp, p]).reshape([b, d, h, w]); // nearest ×p
        let mut img = Tensor::cat(vec![coarse.img_feat.clone(), up], 1); // [B, 2D, H, W]
        for layer in &self.img_fuse_convs {
            img = layer.forward(img);
        }
        let img_fused = tape.keep(|| img.clone());
        // (c) global linear attention, nodes ↔ pixels
        let mut pix = img.reshape([b, d, h * w]).swap_dims(1, 2); // [B, HW, D]
        let mut nod = node.swap_dims(1, 2); // [B, M, D]
        let (mut la_node_states, mut la_pixel_states) = (Vec::new(), Vec::new());
        for i in 0..self.pixel_to_node_la.len() {
            nod = self.pixel_to_node_la[i].forward(nod, pix.clone());
            tape.push(&mut la_node_states, &nod);
            pix = self.node_to_pixel_la[i].forward(pix, nod.clone());
            tape.push(&mut la_pixel_states, &pix);
            nod = self.node_self_la[i].forward(nod.clone(), nod);
            tape.push(&mut la_node_states, &nod);
            pix = self.pixel_self_la[i].forward(pix.clone(), pix);
            tape.push(&mut la_pixel_states, &pix);
        }
        // (d) pixel head with the 2-D encoding
        let mut img = pix.swap_dims(1, 2).reshape([b, d, h, w])
            + sinusoid_encoding_2d(d, h, w, &coarse.img_feat.device());
        for layer in &self.pixel_pos_embed_convs {
            img = layer.forward(img);
        }
        // (e) point head with each point's fused node
        let node_back = gather_columns(nod.swap_dims(1, 2), pt2node); // [B, D, N]
        let mut pt = Tensor::cat(vec![coarse.pt_feat.clone(), node_back], 1); // [B, 2D, N]
        for layer in &self.point_fuse_convs {
            pt = layer.forward(pt);
        }
        let trace = tape.keep(|| FeatureTrace {
            node_fused_conv0: node_fused_conv0.expect("at least one node fusion block"),
            node_fused: node_fused.expect("kept with the tape on"),
            img_fused: img_fused.expect("kept with the tape on"),
            la_node_states,
            la_pixel_states,
        });
        (FineFeatures { img_feat_fine: img, pt_feat_fine: pt }, trace)
    }

    /// Stage 4: candidate sets (Σ_i S_ij > 0), `n` resampled points each with the mask M^P,
    /// and the top-k patches with the mask M^I (spec §2.6 f–h), replaying recorded draws when
    /// given.
    ///
    /// # Shapes
    /// - `coarse_scores`: `[B, I, P]` (already thresholded for [`Candidates::Predicted`])
    /// - `input`: the batch ([`FineInput`]); `grid_w`: the feature map's width `W`
    /// - output: see [`FineSampling`]
    pub fn sample(
        &self,
        coarse_scores: Tensor<3>,
        candidates: &Candidates,
        input: &FineInput,
        replay: &SamplingReplay,
        grid_w: usize,
    ) -> FineSampling {
        let [b, ni, np] = coarse_scores.dims();
        let (n, k) = (self.pt_sample_num, self.topk_proxy);
        // predicted candidates select and rank by the same scores: one host copy serves both
        let (select, rank) = match candidates {
            Candidates::Predicted => (readback::floats(coarse_scores.clone()), None),
            Candidates::GroundTruth { scores_gt, num_map } => {
                (readback::floats(scores_gt.clone()), Some(readback::floats(num_map.clone())))
            }
        };
        let rank = rank.as_deref().unwrap_or(&select);
        let pt2node = readback::ints(input.coarse.pt2node.clone());
        let node2proxy = readback::ints(input.coarse.node2proxy.clone());
        let num_pts = pt2node.len() / b;
        let num_nodes = node2proxy.len() / b;
        let sets: Vec<PointSets> = (0..b)
            .map(|bb| {
                PointSets::new(
                    &pt2node[bb * num_pts..(bb + 1) * num_pts],
                    &node2proxy[bb * num_nodes..(bb + 1) * num_nodes],
                    np,
                )
            })
            .collect();

        // (f) choose the candidates
        let (b_idx, n_idx) = choose_candidates(&select, [b, ni, np]);
        let l = b_idx.len();
        // (g) resample n points per candidate
        let (mut pt_idx, pt_mask) = resample_points(&sets, &b_idx, &n_idx, n);
        if let Some(given) = &replay.pt_idx {
            assert_eq!(
                given.len(),
                l * n,
                "replayed point indices: {} != L·n = {}",
                given.len(),
                l * n
            );
            pt_idx = given.clone();
        }
        // (h) choose k patches per candidate
        let mut rng = SplitMix64(replay.seed);
        let (mut top_patches, patch_valid) =
            choose_patches(rank, [ni, np], &b_idx, &n_idx, k, &mut rng);
        if let Some(given) = &replay.top_patches {
            assert_eq!(given.len(), l * k, "replayed patches: {} != L·k = {}", given.len(), l * k);
            top_patches = given.clone();
        }
        // gather the pixels, points and score columns of the choice
        let picked = Picked { b_idx, n_idx, pt_idx, pt_mask, top_patches, patch_valid };
        self.gather_samples(picked, coarse_scores, input, sets, grid_w)
    }

    /// The tensors of a sampling choice: pixel coordinates and masks of the patches, the
    /// sampled points' projections and coordinates, and each candidate's coarse score column.
    fn gather_samples(
        &self,
        picked: Picked,
        coarse_scores: Tensor<3>,
        input: &FineInput,
        sets: Vec<PointSets>,
        grid_w: usize,
    ) -> FineSampling {
        let device = coarse_scores.device();
        let [b, ni, np] = coarse_scores.dims();
        let Picked { b_idx, n_idx, pt_idx, pt_mask, top_patches, patch_valid } = picked;
        let (l, n, k, p) = (b_idx.len(), self.pt_sample_num, self.topk_proxy, self.patch_size);
        let [_, num_pts] = input.coarse.pt2node.dims();
        let pp = p * p;
        let mut xs = Vec::with_capacity(l * k * pp);
        let mut ys = Vec::with_capacity(l * k * pp);
        let mut pix_mask = Vec::with_capacity(l * k * pp);
        for c in 0..l {
            let pix = patch_pixels(&top_patches[c * k..(c + 1) * k], p, grid_w / p);
            xs.extend(pix.iter().map(|&(x, _)| x as i32));
            ys.extend(pix.iter().map(|&(_, y)| y as i32));
            for kk in 0..k {
                pix_mask.extend(std::iter::repeat_n(patch_valid[c * k + kk], pp));
            }
        }
        let m = k * pp;
        let mut xy = xs;
        xy.extend(ys);
        let pixel_xy =
            Tensor::<3, Int>::from_data(TensorData::new(xy, [2, l, m]), &device).swap_dims(0, 1); // [L, 2, m]
        let bool2 = |v: Vec<bool>, shape: [usize; 2]| {
            let ints: Vec<i32> = v.into_iter().map(i32::from).collect();
            Tensor::<2, Int>::from_data(TensorData::new(ints, shape), &device).equal_elem(1)
        };
        // gathers of per-point values: rows b·N + idx of [B·N, C]
        let mut rows: Vec<i32> = Vec::with_capacity(l * n);
        for c in 0..l {
            rows.extend(
                pt_idx[c * n..(c + 1) * n].iter().map(|&i| (b_idx[c] * num_pts) as i32 + i as i32),
            );
        }
        let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [l * n]), &device);
        let gather_pts = |x: Tensor<3>| {
            let [_, ch, _] = x.dims();
            x.swap_dims(1, 2)
                .reshape([b * num_pts, ch])
                .select(0, rows.clone())
                .reshape([l, n, ch])
                .swap_dims(1, 2)
        };
        let cols: Vec<i32> = (0..l).map(|c| (b_idx[c] * np + n_idx[c]) as i32).collect();
        let cols = Tensor::<1, Int>::from_data(TensorData::new(cols, [l]), &device);
        let coarse_cols = coarse_scores.swap_dims(1, 2).reshape([b * np, ni]).select(0, cols); // [L, I]
        FineSampling {
            b_idx,
            n_idx,
            set_sizes: sets.into_iter().map(|s| s.counts).collect(),
            pt_idx,
            pt_mask: bool2(pt_mask, [l, n]),
            top_patches,
            patch_valid,
            pixel_xy,
            pixel_mask: bool2(pix_mask, [l, m]),
            point_xy: gather_pts(input.point_xy_float.clone()),
            point_3d: gather_pts(input.coarse.pc.clone()),
            coarse_scores: coarse_cols,
        }
    }

    /// Stage 5: gathers the candidates' pixel tokens F^s_I (from F_I'') and point tokens F^s_q
    /// (from F_P'').
    ///
    /// # Shapes
    /// - output: pixels `[L, k·p², D]`, points `[L, n, D]`
    pub fn gather_tokens(
        &self,
        features: &FineFeatures,
        sampling: &FineSampling,
    ) -> CandidateTokens {
        let [b, d, h, w] = features.img_feat_fine.dims();
        let [_, _, num_pts] = features.pt_feat_fine.dims();
        let device = features.pt_feat_fine.device();
        let l = sampling.b_idx.len();
        let n = self.pt_sample_num;
        let [_, _, m] = sampling.pixel_xy.dims();
        let mut rows: Vec<i32> = Vec::with_capacity(l * n);
        for c in 0..l {
            let base = (sampling.b_idx[c] * num_pts) as i32;
            rows.extend(sampling.pt_idx[c * n..(c + 1) * n].iter().map(|&i| base + i as i32));
        }
        let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [l * n]), &device);
        let pts = features
            .pt_feat_fine
            .clone()
            .swap_dims(1, 2)
            .reshape([b * num_pts, d])
            .select(0, rows)
            .reshape([l, n, d]);
        let xy = sampling.pixel_xy.clone(); // [L, 2, m]
        let x = xy.clone().narrow(1, 0, 1).reshape([l, m]);
        let y = xy.narrow(1, 1, 1).reshape([l, m]);
        let base: Vec<i32> = sampling.b_idx.iter().map(|&bb| (bb * h * w) as i32).collect();
        let base =
            Tensor::<1, Int>::from_data(TensorData::new(base, [l]), &device).unsqueeze_dim::<2>(1);
        let pix_rows = (y.mul_scalar(w as i32) + x + base).reshape([l * m]);
        let pix = features
            .img_feat_fine
            .clone()
            .reshape([b, d, h * w])
            .swap_dims(1, 2)
            .reshape([b * h * w, d])
            .select(0, pix_rows)
            .reshape([l, m, d]);
        CandidateTokens { pix, pts }
    }

    /// Stage 6: masked interaction (Eq. 10–11, rounds of cross, cross, self, self), the masked
    /// score matrix D̂ (Eq. 12) and the fine OT (spec §2.6 i–j).
    ///
    /// # Shapes
    /// - `tokens`: pixels `[L, m, D]`, points `[L, n, D]`
    /// - `pixel_mask`: `[L, m]`, `pt_mask`: `[L, n]`
    /// - output: see [`FineMatch`]
    pub fn match_candidates(
        &self,
        tokens: CandidateTokens,
        pixel_mask: Tensor<2, Bool>,
        pt_mask: Tensor<2, Bool>,
        tape: Tape,
    ) -> (FineMatch, Option<MatchTrace>) {
        let CandidateTokens { mut pix, mut pts } = tokens;
        let (mut pix_states, mut pts_states) = (Vec::new(), Vec::new());
        if let ([0, m, _], [_, n, _]) = (pix.dims(), pts.dims()) {
            // no candidate passed the coarse threshold (e.g. a refinement pass on a cloud moved
            // far off): flex's batched GEMM reads out of bounds on an empty batch, so the
            // layers are skipped and the outputs are the empty tensors they would have been
            let device = pix.device();
            let fine_match = FineMatch {
                fine_scores_masked: Tensor::zeros([0, m, n], &device),
                fine_log_assign: Tensor::zeros([0, m + 1, n + 1], &device),
            };
            return (fine_match, tape.keep(|| MatchTrace { pix_states, pts_states }));
        }
        for r in 0..self.p2i_ca_layers.len() {
            pix = self.p2i_ca_layers[r].forward_masked(
                pix,
                pts.clone(),
                pixel_mask.clone(),
                pt_mask.clone(),
            );
            let pix_a = tape.keep(|| pix.clone());
            pts = self.i2p_ca_layers[r].forward_masked(
                pts,
                pix.clone(),
                pt_mask.clone(),
                pixel_mask.clone(),
            );
            let pts_a = tape.keep(|| pts.clone());
            pix = self.img_sa_layers[r].forward_masked(
                pix.clone(),
                pix,
                pixel_mask.clone(),
                pixel_mask.clone(),
            );
            pts = self.pt_sa_layers[r].forward_masked(
                pts.clone(),
                pts,
                pt_mask.clone(),
                pt_mask.clone(),
            );
            if let (Some(pix_a), Some(pts_a)) = (pix_a, pts_a) {
                pix_states.push([pix_a, pix.clone()]);
                pts_states.push([pts_a, pts.clone()]);
            }
        }
        // Eq. 12: D̂ = (M^I (M^P)ᵀ) ⊙ F^s_I (F^s_q)ᵀ / √D; as coded the masked entries are
        // filled with −1e6 instead ([`FineScoreMask`])
        let [l, m, d] = pix.dims();
        let [_, n, _] = pts.dims();
        let scores = pix.matmul(pts.swap_dims(1, 2)).div_scalar((d as f64).sqrt()); // [L, m, n]
        let rows = pixel_mask.unsqueeze_dim::<3>(2).expand([l, m, n]);
        let cols = pt_mask.unsqueeze_dim::<3>(1).expand([l, m, n]);
        let masked = if self.multiply_mask {
            scores * rows.float() * cols.float()
        } else {
            scores
                .mask_fill(rows.bool_not(), FINE_MASK_VALUE)
                .mask_fill(cols.bool_not(), FINE_MASK_VALUE)
        };
        let fine_log_assign =
            log_optimal_transport(masked.clone(), self.bin_score.val(), self.sinkhorn_iters);
        let trace = tape.keep(|| MatchTrace { pix_states, pts_states });
        (FineMatch { fine_scores_masked: masked, fine_log_assign }, trace)
    }

    /// Test-time registration input: the evaluation forward (coarse scores thresholded,
    /// random patch fills drawn from `seed`) followed by the extraction of spec §5 steps 1–6
    /// (Eq. 13–14) with the given count rule. Returns the forward's outputs and the kept
    /// 3-D/2-D pairs.
    pub fn correspondences(
        &self,
        input: FineInput,
        rule: CountRule,
        seed: u64,
    ) -> (FineOutput, Extraction) {
        let replay = SamplingReplay { seed, ..Default::default() };
        let out = self.forward(input, &Candidates::Predicted, &replay);
        let s = &out.sampling;
        let set_sizes = s.b_idx.iter().zip(&s.n_idx).map(|(&b, &j)| s.set_sizes[b][j]).collect();
        let extraction = extract_correspondences(
            ExtractionInput {
                fine_log_assign: out.fine_log_assign.clone(),
                coarse_scores: s.coarse_scores.clone(),
                pt_mask: s.pt_mask.clone(),
                pixel_mask: s.pixel_mask.clone(),
                pixel_xy: s.pixel_xy.clone(),
                point_3d: s.point_3d.clone(),
                set_sizes,
                topk: self.topk_proxy,
            },
            rule,
        );
        (out, extraction)
    }
}

impl Traced for FineI2P {
    type Input = FineRequest;
    type Output = FineOutput;
    type Trace = FineTrace;

    fn run(&self, request: FineRequest, tape: Tape) -> (FineOutput, Option<FineTrace>) {
        let FineRequest { input, candidates, replay } = request;
        // 1. frozen coarse model
        let coarse = self.run_coarse(input.coarse.clone());
        // 2. coarse scores S
        let coarse_scores = self.coarse_scores(&coarse.log_assign, &candidates);
        // 3. fine features F_I'', F_P''
        let (features, feature_trace) = self.features(
            &coarse,
            input.coarse.pt2node.clone(),
            input.coarse.node2proxy.clone(),
            tape,
        );
        // 4. candidates, resampled points, top-k patches
        let grid_w = coarse.img_feat.dims()[3];
        let sampling = self.sample(coarse_scores.clone(), &candidates, &input, &replay, grid_w);
        // 5. candidate tokens
        let tokens = self.gather_tokens(&features, &sampling);
        let kept_tokens = tape.keep(|| tokens.clone());
        // 6. masked interaction, Eq. 12 scores, fine OT
        let (matched, match_trace) = self.match_candidates(
            tokens,
            sampling.pixel_mask.clone(),
            sampling.pt_mask.clone(),
            tape,
        );
        let FineMatch { fine_scores_masked, fine_log_assign } = matched;
        let trace = match (feature_trace, kept_tokens, match_trace) {
            (Some(features), Some(tokens), Some(matching)) => {
                Some(FineTrace { features, tokens, matching, fine_scores_masked })
            }
            _ => None,
        };
        (FineOutput { coarse, coarse_scores, features, sampling, fine_log_assign }, trace)
    }
}

/// The host-side choice of [`FineI2P::sample`], before its tensors are gathered.
struct Picked {
    b_idx: Vec<usize>,
    n_idx: Vec<usize>,
    pt_idx: Vec<i64>,
    pt_mask: Vec<bool>,
    top_patches: Vec<i64>,
    patch_valid: Vec<bool>,
}

fn detach_coarse(o: CoarseOutput) -> CoarseOutput {
    CoarseOutput {
        img_feat: o.img_feat.detach(),
        pt_feat: o.pt_feat.detach(),
        node_feat: o.node_feat.detach(),
        img_proxy: o.img_proxy.detach(),
        pt_proxy: o.pt_proxy.detach(),
        scores_raw: o.scores_raw.detach(),
        log_assign: o.log_assign.detach(),
    }
}

fn lift_coarse(o: CoarseOutput, device: &Device) -> CoarseOutput {
    let ad = device.is_autodiff();
    let f3 = |t: Tensor<3>| if ad { t.autodiff() } else { t };
    CoarseOutput {
        img_feat: if ad { o.img_feat.autodiff() } else { o.img_feat },
        pt_feat: f3(o.pt_feat),
        node_feat: f3(o.node_feat),
        img_proxy: f3(o.img_proxy),
        pt_proxy: f3(o.pt_proxy),
        scores_raw: f3(o.scores_raw),
        log_assign: f3(o.log_assign),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Tolerance};

    /// The official parameter count of the whole model (spec §2.7).
    const TOTAL_PARAMS: usize = 8_546_524;

    #[test]
    fn official_parameter_count() {
        let model = FineI2PConfig::new().init(&Device::flex());
        assert_eq!(crate::weights::num_parameters(&model), TOTAL_PARAMS);
    }

    #[test]
    fn score_mask_modes() {
        let device = Device::flex();
        let [l, m, n, d] = [2, 8, 7, 16];
        let pix = Tensor::<3>::random([l, m, d], Distribution::Default, &device);
        let pts = Tensor::<3>::random([l, n, d], Distribution::Default, &device);
        let pm: Vec<i32> = (0..l * m).map(|i| i32::from(i % m < 5)).collect();
        let qm: Vec<i32> = (0..l * n).map(|i| i32::from(i % n < 3)).collect();
        let pix_mask =
            Tensor::<2, Int>::from_data(TensorData::new(pm, [l, m]), &device).equal_elem(1);
        let pt_mask =
            Tensor::<2, Int>::from_data(TensorData::new(qm, [l, n]), &device).equal_elem(1);
        for mode in [FineScoreMask::Fill, FineScoreMask::Multiply] {
            let model = FineI2PConfig::tiny().with_score_mask(mode).init(&device);
            let tokens = CandidateTokens { pix: pix.clone(), pts: pts.clone() };
            let (matched, _) =
                model.match_candidates(tokens, pix_mask.clone(), pt_mask.clone(), Tape::Off);
            assert_eq!(matched.fine_log_assign.dims(), [l, m + 1, n + 1]);
            let v = matched
                .fine_scores_masked
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap();
            let want = if mode == FineScoreMask::Fill { FINE_MASK_VALUE as f32 } else { 0.0 };
            for c in 0..l {
                for i in 0..m {
                    for j in 0..n {
                        let x = v[(c * m + i) * n + j];
                        if i >= 5 || j >= 3 {
                            assert_eq!(x, want, "{mode:?} masked entry ({c}, {i}, {j})");
                        } else {
                            assert!(x != want && x.abs() < 1e3, "{mode:?} valid entry");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn no_candidates_give_empty_outputs() {
        let device = Device::flex();
        let model = FineI2PConfig::tiny().init(&device);
        // the sizes of the demo's refinement pass that crashed (k·p² = 48 pixels, 32 points)
        let [m, n, d] = [48, 32, 16];
        let tokens = CandidateTokens {
            pix: Tensor::<3>::zeros([0, m, d], &device),
            pts: Tensor::<3>::zeros([0, n, d], &device),
        };
        let masks = |k: usize| Tensor::<2, Int>::zeros([0, k], &device).equal_elem(1);
        let (matched, trace) = model.match_candidates(tokens, masks(m), masks(n), Tape::On);
        assert_eq!(matched.fine_scores_masked.dims(), [0, m, n]);
        assert_eq!(matched.fine_log_assign.dims(), [0, m + 1, n + 1]);
        assert!(trace.is_some_and(|t| t.pix_states.is_empty() && t.pts_states.is_empty()));
    }

    #[test]
    fn padded_points_and_pixels_do_not_move_the_fine_assignment() {
        let device = Device::flex();
        let model = FineI2PConfig::tiny().init(&device);
        let [l, m, n, d] = [3, 8, 7, 16];
        let pix = Tensor::<3>::random([l, m, d], Distribution::Default, &device);
        let pts = Tensor::<3>::random([l, n, d], Distribution::Default, &device);
        let pm: Vec<i32> = (0..l * m).map(|i| i32::from(i % m < 6)).collect();
        let qm: Vec<i32> = (0..l * n).map(|i| i32::from(i % n < 4)).collect();
        let pix_mask =
            Tensor::<2, Int>::from_data(TensorData::new(pm, [l, m]), &device).equal_elem(1);
        let pt_mask =
            Tensor::<2, Int>::from_data(TensorData::new(qm, [l, n]), &device).equal_elem(1);
        let tokens = CandidateTokens { pix: pix.clone(), pts: pts.clone() };
        let (a, _) = model.match_candidates(tokens, pix_mask.clone(), pt_mask.clone(), Tape::Off);
        let noise =
            |shape: [usize; 3]| Tensor::<3>::random(shape, Distribution::Normal(3.0, 5.0), &device);
        let pix2 = pix.slice_assign([0..l, 6..m, 0..d], noise([l, m - 6, d]));
        let pts2 = pts.slice_assign([0..l, 4..n, 0..d], noise([l, n - 4, d]));
        let tokens = CandidateTokens { pix: pix2, pts: pts2 };
        let (b, _) = model.match_candidates(tokens, pix_mask, pt_mask, Tape::Off);
        a.fine_log_assign
            .into_data()
            .assert_approx_eq::<f32>(&b.fine_log_assign.into_data(), Tolerance::absolute(1e-4));
    }
}
