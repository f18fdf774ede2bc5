//! The Burn batcher: data-crate samples → the model's input tensors plus the coarse
//! supervision targets, computed on the CPU (rayon over the samples). The model never calls
//! supervision; the trainer does, with what this batcher prepared.

use burn::data::dataloader::batcher::Batcher;
use burn::prelude::*;
use cfi2p_data::Sample;
use cfi2p_data::batch::SampleBatch;
use cfi2p_model::coarse::CoarseInput;
use cfi2p_model::fine::FineInput;
use cfi2p_supervision::{
    CoarseInput as TargetInput, CoarseTargetConfig, CoarseTargets, PatchGrid, PointAssignment,
    SetCenters, coarse_targets, stack_gt_scores_c, stack_num_maps,
};
use rayon::prelude::*;

use crate::error::TrainError;

/// One batch on a device, with its CPU-side targets and the samples it came from.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// Model inputs (the coarse ones inside).
    pub input: FineInput,
    /// W^c of the batch, `[B, N_I + 1, N_q + 1]`.
    pub gt_scores_c: Tensor<3>,
    /// In-picture point counts per (patch, set), `[B, N_I, N_q]`.
    pub num_map: Tensor<3>,
    /// Per-sample targets (sizes, candidate sets).
    pub targets: Vec<CoarseTargets>,
    /// The samples (ids, poses, intrinsics, depths for evaluation and the depth check).
    pub samples: Vec<Sample>,
}

impl TrainBatch {
    /// Number of samples `B`.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the batch is empty (never, for a batch built by [`Cfi2pBatcher`]).
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The GT candidate scores without dustbins, `[B, N_I, N_q]`.
    pub fn scores_gt(&self) -> Tensor<3> {
        let [b, i1, p1] = self.gt_scores_c.dims();
        self.gt_scores_c.clone().slice([0..b, 0..i1 - 1, 0..p1 - 1])
    }
}

/// Builds [`TrainBatch`]es.
#[derive(Debug, Clone)]
pub struct Cfi2pBatcher {
    /// The supervision grid (data grid, model patches).
    pub grid: PatchGrid,
    /// Point proxies `N_q` (the first `N_q` nodes).
    pub num_proxy: usize,
    /// Which coarse target.
    pub coarse: CoarseTargetConfig,
}

/// Projects the proxies with the ground-truth pose (for the GeoLoc baseline's set centres):
/// rounded (half to even) 1/4-scale pixel and whether it lies in the picture in front.
fn proxy_centres(
    sample: &Sample,
    num_proxy: usize,
    grid: &PatchGrid,
) -> (Vec<[i64; 2]>, Vec<bool>) {
    let (p, k) = (&sample.gt_pose_f32, &sample.intrinsics_f32);
    sample.pcd_nodes[..num_proxy]
        .iter()
        .map(|x| {
            let c: [f32; 3] = std::array::from_fn(|r| {
                p[(r, 0)] * x[0] + p[(r, 1)] * x[1] + p[(r, 2)] * x[2] + p[(r, 3)]
            });
            let u = (k[(0, 0)] * c[0] + k[(0, 1)] * c[1] + k[(0, 2)] * c[2]) / c[2];
            let v = (k[(1, 0)] * c[0] + k[(1, 1)] * c[1] + k[(1, 2)] * c[2]) / c[2];
            let xy = [u.round_ties_even() as i64, v.round_ties_even() as i64];
            let inside =
                c[2] > 0.0 && u.is_finite() && v.is_finite() && grid.contains(xy[0], xy[1]);
            (xy, inside)
        })
        .unzip()
}

impl Cfi2pBatcher {
    /// W^c of one sample, whose sets are `node2proxy[pt2node]` (`node2proxy`: `[M]`, the
    /// collated batch's row of the sample).
    pub fn targets(
        &self,
        sample: &Sample,
        node2proxy: &[i64],
    ) -> Result<CoarseTargets, TrainError> {
        let pt2node: Vec<i64> = sample.pcd_node_indices.iter().map(|&i| i as i64).collect();
        let assignment = PointAssignment::from_nodes(&pt2node, node2proxy, self.num_proxy)
            .map_err(|source| TrainError::SampleSupervision {
                sample: format!("{:?}", sample.id),
                source,
            })?;
        let (centres, centre_masks) = proxy_centres(sample, self.num_proxy, &self.grid);
        let input = TargetInput::new(&assignment, &sample.pcd_pixels, &sample.pcd_masks)
            .with_point_xy_float(&sample.pcd_pixels_float)
            .with_set_centers(SetCenters { xy: &centres, in_picture_masks: &centre_masks });
        coarse_targets(&self.grid, &input, &self.coarse).map_err(|source| {
            TrainError::SampleSupervision { sample: format!("{:?}", sample.id), source }
        })
    }

    /// Collates `samples` into tensors on `device` and computes their targets.
    pub fn try_batch(
        &self,
        samples: Vec<Sample>,
        device: &Device,
    ) -> Result<TrainBatch, TrainError> {
        let collated = SampleBatch::collate(&samples, self.num_proxy)?;
        let m = collated.num_nodes;
        let targets: Vec<CoarseTargets> = samples
            .par_iter()
            .zip(collated.node2proxy.par_chunks(m))
            .map(|(s, node2proxy)| self.targets(s, node2proxy))
            .collect::<Result<_, _>>()?;
        let SampleBatch {
            batch_size: b,
            num_points: n,
            num_nodes: m,
            img_height: h,
            img_width: w,
            ..
        } = collated;
        let f3 = |v: Vec<f32>, shape: [usize; 3]| {
            Tensor::<3>::from_data(TensorData::new(v, shape), device)
        };
        let ints = |v: &[i64]| -> Vec<i32> { v.iter().map(|&i| i as i32).collect() };
        let pt2node = ints(&collated.pt2node);
        let node2proxy = ints(&collated.node2proxy);
        let input = FineInput {
            coarse: CoarseInput {
                img: Tensor::<4>::from_data(TensorData::new(collated.img, [b, 3, h, w]), device),
                pc: f3(collated.pc, [b, 3, n]),
                node: f3(collated.node, [b, 3, m]),
                pt2node: Tensor::<2, Int>::from_data(TensorData::new(pt2node, [b, n]), device),
                node2proxy: Tensor::<2, Int>::from_data(
                    TensorData::new(node2proxy, [b, m]),
                    device,
                ),
            },
            point_xy_float: f3(collated.point_xy_float, [b, 2, n]),
        };
        let gt_scores_c = stack_gt_scores_c(&targets, device)?;
        let num_map = stack_num_maps(&targets, device)?;
        Ok(TrainBatch { input, gt_scores_c, num_map, targets, samples })
    }
}

impl Batcher<Sample, Result<TrainBatch, TrainError>> for Cfi2pBatcher {
    fn batch(&self, items: Vec<Sample>, device: &Device) -> Result<TrainBatch, TrainError> {
        self.try_batch(items, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cfi2p_data::dataset::SyntheticDataset;
    use cfi2p_data::kitti::Split;
    use cfi2p_data::synthetic::{SyntheticConfig, tiny_processing};

    use crate::config::tiny_model;

    #[test]
    fn batches_match_the_model_and_the_samples() {
        let device = cfi2p_model::Backend::Flex.device().unwrap();
        let dataset =
            SyntheticDataset::new(SyntheticConfig::tiny(), tiny_processing(), Split::Val, 2, 9);
        let samples = dataset.get_many(&[0, 1], 0).unwrap();
        let cfg = tiny_model();
        let (gw, gh) = tiny_processing().grid_size();
        let grid = PatchGrid { width: gw, height: gh, patch_size: cfg.coarse.image.patch_size };
        let batcher = Cfi2pBatcher {
            grid,
            num_proxy: cfg.coarse.point.num_proxy,
            coarse: CoarseTargetConfig::default(),
        };
        let batch = batcher.batch(samples.clone(), &device).unwrap();
        let (ni, np) = (grid.num_patches(), cfg.coarse.point.num_proxy);
        assert_eq!(batch.gt_scores_c.dims(), [2, ni + 1, np + 1]);
        assert_eq!(batch.num_map.dims(), [2, ni, np]);
        assert_eq!(batch.input.coarse.img.dims(), [2, 3, 64, 256]);
        assert_eq!(batch.input.coarse.pc.dims(), [2, 3, 4096]);
        // W^c entries lie in [0, 1], and each patch's dustbin holds the share of its points
        // that fall in no set (1 − Σ_j n_pj / |patch|; 1 for an empty patch)
        let w = batch.gt_scores_c.clone().into_data().try_to_vec::<f32>().unwrap();
        assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
        let counts =
            batch.num_map.clone().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
        for b in 0..2 {
            for p in 0..ni {
                let row = &counts[(b * ni + p) * np..(b * ni + p + 1) * np];
                let in_patch: f32 = row.iter().sum();
                let sizes = batch.targets[b].patch_sizes()[p] as f32;
                let expected = if sizes == 0.0 { 1.0 } else { 1.0 - in_patch / sizes };
                let dustbin = w[(b * (ni + 1) + p) * (np + 1) + np];
                assert!(
                    (dustbin - expected).abs() < 1e-5,
                    "sample {b} patch {p}: {dustbin} vs {expected}"
                );
            }
        }
        assert!(batch.targets.iter().all(|t| t.candidate_set_masks().iter().any(|&c| c)));
        // the data crate's node → proxy map, carried to the model, is the model's oracle's
        let coarse = &batch.input.coarse;
        let ours: Vec<i64> =
            coarse.node2proxy.clone().into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
        let oracle: Vec<i64> = cfi2p_testkit::model::node2proxy(&coarse.node, np)
            .into_data()
            .convert::<i64>()
            .try_to_vec::<i64>()
            .unwrap();
        assert_eq!(ours, oracle);
        // a sample of another size cannot join the batch
        let mut odd = samples[1].clone();
        odd.pcd_points.pop();
        assert!(batcher.try_batch(vec![samples[0].clone(), odd], &device).is_err());
    }
}
