//! Collating samples into flat, framework-free arrays in the reference's tensor layouts (the
//! Burn batcher of the model crate wraps these in tensors), and the per-epoch sample order.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_pcg::Pcg64;

use crate::dataset::sample_seed;
use crate::sampling::node_to_proxy;
use crate::{DataError, Sample};

/// `B` samples in the reference's PyTorch layouts, row-major.
///
/// Dimensions: `B` samples, `N` points, `M` nodes, `H×W` image.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleBatch {
    pub batch_size: usize,
    pub num_points: usize,
    pub num_nodes: usize,
    pub img_height: usize,
    pub img_width: usize,
    /// `[B, 3, H, W]` RGB in [0, 1].
    pub img: Vec<f32>,
    /// `[B, 3, N]` points, perturbed frame (reference `pc`).
    pub pc: Vec<f32>,
    /// `[B, 3, M]` nodes in FPS order (reference `node`).
    pub node: Vec<f32>,
    /// `[B, N]` nearest node of each point (reference `pt2node`).
    pub pt2node: Vec<i64>,
    /// `[B, M]` nearest of the first `N_q` nodes for every node ([`node_to_proxy`]; the
    /// reference computes it inside the network).
    pub node2proxy: Vec<i64>,
    /// `[B, 3, 3]` 1/4-scale intrinsics (reference `K`).
    pub k: Vec<f32>,
    /// `[B, 4, 4]` ground-truth pose perturbed → camera (reference `P`).
    pub p: Vec<f32>,
    /// `[B, N]` in-picture mask (reference `pc_mask`).
    pub pc_mask: Vec<bool>,
    /// `[B, 2, N]` rounded 1/4-scale projections (reference `point_xy`).
    pub point_xy: Vec<i64>,
    /// `[B, 2, N]` float projections (reference `point_xy_float`).
    pub point_xy_float: Vec<f32>,
}

impl SampleBatch {
    /// Stacks samples of equal sizes, grouping the nodes under the first `num_proxy` of them;
    /// differing sizes, or fewer nodes than `num_proxy`, are an error naming the sample.
    pub fn collate(samples: &[Sample], num_proxy: usize) -> Result<Self, DataError> {
        let first = samples.first().ok_or_else(|| DataError::Config("empty batch".into()))?;
        let (n, m, h, w) =
            (first.num_points(), first.num_nodes(), first.img_height, first.img_width);
        for s in samples {
            if (s.num_points(), s.num_nodes(), s.img_height, s.img_width) != (n, m, h, w) {
                return Err(DataError::Config(format!(
                    "sample {:?} has N={}, M={}, {}×{}; the batch has N={n}, M={m}, {w}×{h}",
                    s.id,
                    s.num_points(),
                    s.num_nodes(),
                    s.img_width,
                    s.img_height
                )));
            }
        }
        if m < num_proxy {
            return Err(DataError::Config(format!(
                "sample {:?} has {m} nodes, fewer than the model's {num_proxy} proxies",
                first.id
            )));
        }
        let b = samples.len();
        let mut batch = SampleBatch {
            batch_size: b,
            num_points: n,
            num_nodes: m,
            img_height: h,
            img_width: w,
            img: Vec::with_capacity(b * 3 * h * w),
            pc: Vec::with_capacity(b * 3 * n),
            node: Vec::with_capacity(b * 3 * m),
            pt2node: Vec::with_capacity(b * n),
            node2proxy: Vec::with_capacity(b * m),
            k: Vec::with_capacity(b * 9),
            p: Vec::with_capacity(b * 16),
            pc_mask: Vec::with_capacity(b * n),
            point_xy: Vec::with_capacity(b * 2 * n),
            point_xy_float: Vec::with_capacity(b * 2 * n),
        };
        for s in samples {
            batch.img.extend_from_slice(&s.img);
            for c in 0..3 {
                batch.pc.extend(s.pcd_points.iter().map(|p| p[c]));
            }
            for c in 0..3 {
                batch.node.extend(s.pcd_nodes.iter().map(|p| p[c]));
            }
            batch.pt2node.extend(s.pcd_node_indices.iter().map(|&i| i as i64));
            batch
                .node2proxy
                .extend(node_to_proxy(&s.pcd_nodes, num_proxy).iter().map(|&j| j as i64));
            batch.k.extend((0..9).map(|i| s.intrinsics_f32[(i / 3, i % 3)]));
            batch.p.extend((0..16).map(|i| s.gt_pose_f32[(i / 4, i % 4)]));
            batch.pc_mask.extend_from_slice(&s.pcd_masks);
            for c in 0..2 {
                batch.point_xy.extend(s.pcd_pixels.iter().map(|p| p[c]));
            }
            for c in 0..2 {
                batch.point_xy_float.extend(s.pcd_pixels_float.iter().map(|p| p[c]));
            }
        }
        Ok(batch)
    }
}

/// The sample order of a training epoch: a permutation of `0..len` seeded by the base seed and
/// the epoch (reproducible, different every epoch).
pub fn epoch_order(len: usize, base_seed: u64, epoch: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    order.shuffle(&mut Pcg64::seed_from_u64(sample_seed(base_seed, Some(epoch), usize::MAX)));
    order
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::SyntheticDataset;
    use crate::kitti::Split;
    use crate::synthetic::{SyntheticConfig, tiny_processing};

    #[test]
    fn collated_layouts_are_channel_major() {
        let dataset =
            SyntheticDataset::new(SyntheticConfig::tiny(), tiny_processing(), Split::Val, 2, 5);
        let samples = dataset.get_many(&[0, 1], 0).unwrap();
        let batch = SampleBatch::collate(&samples, 16).unwrap();
        let (n, m) = (batch.num_points, batch.num_nodes);
        assert_eq!((batch.batch_size, n, m), (2, 4096, 128));
        assert_eq!(batch.img.len(), 2 * 3 * 64 * 256);
        // Sample 1, channel 2 (z), point 7.
        assert_eq!(batch.pc[3 * n + 2 * n + 7], samples[1].pcd_points[7][2]);
        assert_eq!(batch.node[3 * m + m + 5], samples[1].pcd_nodes[5][1]);
        assert_eq!(batch.point_xy[2 * n + n + 9], samples[1].pcd_pixels[9][1]);
        assert_eq!(batch.k[9 + 2], samples[1].intrinsics_f32[(0, 2)]);
        assert_eq!(batch.p[16 + 3], samples[1].gt_pose_f32[(0, 3)]);
        assert_eq!(batch.pt2node[n + 11], samples[1].pcd_node_indices[11] as i64);
        let n2p = node_to_proxy(&samples[1].pcd_nodes, 16);
        assert_eq!(batch.node2proxy[m..], n2p.iter().map(|&j| j as i64).collect::<Vec<_>>()[..]);

        let mut odd = samples[1].clone();
        odd.pcd_points.pop();
        assert!(SampleBatch::collate(&[samples[0].clone(), odd], 16).is_err());
        assert!(SampleBatch::collate(&[], 16).is_err());
        // more proxies than nodes
        let err = SampleBatch::collate(&samples, m + 1).unwrap_err().to_string();
        assert!(err.contains("fewer than the model's"), "{err}");
    }

    #[test]
    fn epoch_orders_are_permutations_that_change_per_epoch() {
        let a = epoch_order(100, 1, 0);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..100).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(100, 1, 0));
        assert_ne!(a, epoch_order(100, 1, 1));
    }
}
