//! The two training stages as losses of a batch (pipeline order, LoFTR style: targets from the
//! batcher → model → fine targets from the model's samples → losses).

use burn::prelude::*;
use cfi2p_kernels::readback;
use cfi2p_model::CoarseI2P;
use cfi2p_model::fine::{Candidates, FineI2P, FineOutput, SamplingReplay};
use cfi2p_supervision::{
    FineInput as FineTargetInput, FineMatchingLoss, FineTargets, SupervisionConfig,
    coarse_matching_loss,
};

use crate::batch::TrainBatch;
use crate::error::{Result, TrainError};

/// Which stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StageKind {
    /// The coarse network alone.
    Coarse,
    /// The fine network on the frozen coarse one.
    Fine,
}

impl StageKind {
    /// `coarse` / `fine` (folder names, log fields).
    pub fn name(self) -> &'static str {
        match self {
            StageKind::Coarse => "coarse",
            StageKind::Fine => "fine",
        }
    }
}

/// The coarse loss L_c of a batch (Eq. 15). The targets and the model group the points with
/// the same node → proxy map, the one the batch carries.
pub fn coarse_loss(
    model: &CoarseI2P,
    batch: &TrainBatch,
    supervision: &SupervisionConfig,
) -> Result<Tensor<1>> {
    let out = model.forward(batch.input.coarse.clone());
    coarse_matching_loss(
        out.log_assign,
        batch.gt_scores_c.clone(),
        supervision.loss.coarse_reduction,
    )
    .map_err(TrainError::from)
}

/// The fine loss of a batch and its number of candidates `L`. Training (`guided`) uses the
/// GT-guided candidates (sets with Σ W^c > 0, patches ranked by the GT counts); validation the
/// predicted ones. `seed` drives the random patch fills.
pub fn fine_loss(
    model: &FineI2P,
    batch: &TrainBatch,
    supervision: &SupervisionConfig,
    guided: bool,
    seed: u64,
) -> Result<(Tensor<1>, usize)> {
    let candidates = if guided {
        Candidates::GroundTruth { scores_gt: batch.scores_gt(), num_map: batch.num_map.clone() }
    } else {
        Candidates::Predicted
    };
    let replay = SamplingReplay { seed, ..Default::default() };
    let out = model.forward(batch.input.clone(), &candidates, &replay);
    let device = out.fine_log_assign.device();
    let targets = fine_targets(&out, batch, supervision)?;
    let l = targets.num_candidates();
    let loss = FineMatchingLoss::new(supervision.loss.fine_reduction);
    let pair = targets.gt_scores_tensor(&device).map(|gt| (out.fine_log_assign, gt));
    let value = loss.forward(pair, &device)?;
    Ok((value, l))
}

/// W^ℓ of every candidate of a fine forward (spec §3.3), from its sampled pixels and points.
pub fn fine_targets(
    out: &FineOutput,
    batch: &TrainBatch,
    supervision: &SupervisionConfig,
) -> Result<FineTargets> {
    let s = &out.sampling;
    let l = s.b_idx.len();
    let [_, _, m] = s.pixel_xy.dims();
    let [_, _, n] = s.point_xy.dims();
    let xy = readback::ints(s.pixel_xy.clone()); // [L, 2, m]
    let pix_mask = readback::bools(s.pixel_mask.clone()); // [L, m]
    let pts = readback::floats(s.point_xy.clone()); // [L, 2, n]
    let pt_mask = readback::bools(s.pt_mask.clone()); // [L, n]
    // per candidate: pixel centres, point projections, point depths
    type Candidate = (Vec<[i64; 2]>, Vec<[f32; 2]>, Vec<f32>);
    let mut per: Vec<Candidate> = Vec::with_capacity(l);
    for c in 0..l {
        let pixels = (0..m).map(|i| [xy[c * 2 * m + i], xy[c * 2 * m + m + i]]).collect();
        let points = (0..n).map(|j| [pts[c * 2 * n + j], pts[c * 2 * n + n + j]]).collect();
        let sample = &batch.samples[s.b_idx[c]];
        let depths = (0..n).map(|j| sample.pcd_depths[s.pt_idx[c * n + j] as usize]).collect();
        per.push((pixels, points, depths));
    }
    let inputs: Vec<FineTargetInput<'_>> = per
        .iter()
        .enumerate()
        .map(|(c, (pixels, points, depths))| FineTargetInput {
            pixel_xy: pixels,
            pixel_masks: &pix_mask[c * m..(c + 1) * m],
            point_xy: points,
            point_masks: &pt_mask[c * n..(c + 1) * n],
            point_depths: Some(depths),
        })
        .collect();
    FineTargets::from_candidates(m, n, &inputs, &supervision.fine).map_err(TrainError::from)
}
