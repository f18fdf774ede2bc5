//! Test-time correspondence extraction (spec §5 steps 1–6, reference `Test.py`): the paper's
//! confidence sorting (Eq. 13) and expected point count (Eq. 14), with the code's variants.

use burn::prelude::*;
use cfi2p_kernels::readback;
use serde::{Deserialize, Serialize};

/// How many points a candidate keeps (spec §5 step 2 and quirk 10).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum CountRule {
    /// As coded: `N = round(min(|G_j|, n) · Σ top-3 coarse scores)`, threshold index
    /// `N − 1 if N > 1 else N` (N = 0 keeps 1 point, N = 1 keeps 2).
    #[default]
    Code,
    /// The paper's Eq. 14: `N = round(|G_j| · top-1 score)`, keeping N points.
    Paper,
    /// The code's N with the off-by-one fixed: keeps exactly N points (none for N = 0).
    FixedOffByOne,
}

/// Inputs of [`extract_correspondences`] (the fine forward's outputs for L candidates).
#[derive(Debug, Clone)]
pub struct ExtractionInput {
    /// Fine log-OT `[L, m + 1, n + 1]`.
    pub fine_log_assign: Tensor<3>,
    /// The candidates' thresholded coarse score columns `[L, I]`.
    pub coarse_scores: Tensor<2>,
    /// Point mask `[L, n]`.
    pub pt_mask: Tensor<2, Bool>,
    /// Pixel mask `[L, m]`.
    pub pixel_mask: Tensor<2, Bool>,
    /// Pixel coordinates `[L, 2, m]`.
    pub pixel_xy: Tensor<3, Int>,
    /// Sampled 3-D points `[L, 3, n]`.
    pub point_3d: Tensor<3>,
    /// Set sizes |G_j| per candidate (used by [`CountRule::Paper`]).
    pub set_sizes: Vec<usize>,
    /// Patches summed for the expected count (k = 3).
    pub topk: usize,
}

/// The extraction's intermediates and the kept 3-D/2-D pairs.
#[derive(Debug, Clone, PartialEq)]
pub struct Extraction {
    /// Top-k coarse scores per candidate `[L·k]`.
    pub coarse_topk: Vec<f32>,
    /// Expected counts N `[L]`.
    pub count: Vec<i64>,
    /// Dustbin-row entries o_j `[L·n]` (lower = more confident).
    pub dustbin: Vec<f32>,
    /// Threshold index `[L]` (`None` where nothing is kept).
    pub thr_index: Vec<Option<usize>>,
    /// Threshold `[L]` (−∞ where nothing is kept).
    pub thr: Vec<f32>,
    /// Soft-expected pixel `(x, y)` of every sample `[L·2·n]` (layout `[L, 2, n]`).
    pub e_xy: Vec<f32>,
    /// Kept samples `[L·n]`.
    pub keep: Vec<bool>,
    /// Candidate of each kept correspondence.
    pub corr_cand: Vec<usize>,
    /// Sample slot of each kept correspondence.
    pub corr_slot: Vec<usize>,
    /// 3-D points (perturbed frame).
    pub pts3d: Vec<[f32; 3]>,
    /// Predicted 2-D points at 1/4 scale.
    pub pts2d: Vec<[f32; 2]>,
    /// Confidence `1 − o_j` of each kept pair.
    pub scores: Vec<f32>,
}

/// Spec §5 steps 1–6 on L candidates.
pub fn extract_correspondences(input: ExtractionInput, rule: CountRule) -> Extraction {
    let [l, m1, n1] = input.fine_log_assign.dims();
    let (m, n) = (m1 - 1, n1 - 1);
    let [_, ni] = input.coarse_scores.dims();
    let k = input.topk.min(ni);
    let p = readback::floats(input.fine_log_assign.exp());
    let cs = readback::floats(input.coarse_scores);
    let pt_mask = readback::bools(input.pt_mask);
    let pix_mask = readback::bools(input.pixel_mask);
    let xy = readback::ints(input.pixel_xy);
    let p3 = readback::floats(input.point_3d);
    let at = |c: usize, i: usize, j: usize| p[(c * m1 + i) * n1 + j];

    let mut out = Extraction {
        coarse_topk: Vec::with_capacity(l * k),
        count: Vec::with_capacity(l),
        dustbin: Vec::with_capacity(l * n),
        thr_index: Vec::with_capacity(l),
        thr: Vec::with_capacity(l),
        e_xy: vec![0.0; l * 2 * n],
        keep: vec![false; l * n],
        corr_cand: Vec::new(),
        corr_slot: Vec::new(),
        pts3d: Vec::new(),
        pts2d: Vec::new(),
        scores: Vec::new(),
    };
    for c in 0..l {
        // 1–2. expected count from the top-k coarse scores (Eq. 14: N^j = |G_j| · S_ij; as
        // coded, the valid samples times the sum of the top-k scores)
        let col = &cs[c * ni..(c + 1) * ni];
        let top = super::sampling::topk_desc(col, k);
        let top_vals: Vec<f32> = top.iter().map(|&(_, v)| v).collect();
        out.coarse_topk.extend(&top_vals);
        let valid = (0..n).filter(|&j| pt_mask[c * n + j]).count() as f32;
        let sum = top_vals.iter().fold(0f32, |a, &v| a + v);
        let count = match rule {
            CountRule::Code | CountRule::FixedOffByOne => (valid * sum).round_ties_even() as i64,
            CountRule::Paper => (input.set_sizes[c] as f32
                * top_vals.first().copied().unwrap_or(0.0))
            .round_ties_even() as i64,
        };
        out.count.push(count);
        // 3–4. masked soft expectation over the pixels
        for j in 0..n {
            let w: Vec<f32> = (0..m)
                .map(|i| if pix_mask[c * m + i] && pt_mask[c * n + j] { at(c, i, j) } else { 0.0 })
                .collect();
            let denom = w.iter().sum::<f32>() + 1e-6;
            let (mut ex, mut ey) = (0f32, 0f32);
            for i in 0..m {
                let s = w[i] / denom;
                ex += s * xy[(c * 2) * m + i] as f32;
                ey += s * xy[(c * 2 + 1) * m + i] as f32;
            }
            out.e_xy[(c * 2) * n + j] = ex;
            out.e_xy[(c * 2 + 1) * n + j] = ey;
        }
        // 5. confidence sorting (Eq. 13 sorts the column sums Σ_i' S̈_i'j'; as coded, the
        // dustbin row o_j, ≈ 1 − that sum once Sinkhorn converged, ascending)
        let o: Vec<f32> = (0..n).map(|j| at(c, m, j)).collect();
        out.dustbin.extend(&o);
        let mut sorted = o.clone();
        sorted.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        let t = match rule {
            CountRule::Code => Some(if count > 1 { count - 1 } else { count }),
            CountRule::Paper | CountRule::FixedOffByOne => (count >= 1).then_some(count - 1),
        }
        .map(|t| (t.max(0) as usize).min(n - 1));
        let thr = t.map_or(f32::NEG_INFINITY, |t| sorted[t]);
        out.thr_index.push(t);
        out.thr.push(thr);
        for j in 0..n {
            if pt_mask[c * n + j] && o[j] <= thr {
                out.keep[c * n + j] = true;
            }
        }
    }
    // 6. gather the kept pairs in torch.where order
    for c in 0..l {
        for j in 0..n {
            if out.keep[c * n + j] {
                out.corr_cand.push(c);
                out.corr_slot.push(j);
                out.pts3d.push([
                    p3[(c * 3) * n + j],
                    p3[(c * 3 + 1) * n + j],
                    p3[(c * 3 + 2) * n + j],
                ]);
                out.pts2d.push([out.e_xy[(c * 2) * n + j], out.e_xy[(c * 2 + 1) * n + j]]);
                out.scores.push(1.0 - out.dustbin[c * n + j]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(device: &Device, count_scores: [f32; 2]) -> ExtractionInput {
        // L = 1, m = 2 pixels, n = 3 points (last one masked), I = 2 patches
        let p = [[0.6f32, 0.1, 0.0, 0.0], [0.2, 0.1, 0.0, 0.0], [0.2, 0.8, 1.0, 0.0]];
        let z: Vec<f32> = p.iter().flatten().map(|v| v.max(1e-30).ln()).collect();
        ExtractionInput {
            fine_log_assign: Tensor::from_data(TensorData::new(z, [1, 3, 4]), device),
            coarse_scores: Tensor::from_data(
                TensorData::new(count_scores.to_vec(), [1, 2]),
                device,
            ),
            pt_mask: Tensor::<2, Int>::from_ints([[1, 1, 0]], device).equal_elem(1),
            pixel_mask: Tensor::<2, Int>::from_ints([[1, 1]], device).equal_elem(1),
            pixel_xy: Tensor::<3, Int>::from_ints([[[0, 4], [1, 2]]], device),
            point_3d: Tensor::from_data(TensorData::new(vec![0.0f32; 9], [1, 3, 3]), device),
            set_sizes: vec![2],
            topk: 2,
        }
    }

    #[test]
    fn soft_expectation_and_code_rule() {
        let device = Device::flex();
        // valid = 2, Σ top-2 = 0.5 → N = 1 → the code keeps 2 points (off by one)
        let ex = extract_correspondences(input(&device, [0.3, 0.2]), CountRule::Code);
        assert_eq!(ex.count, vec![1]);
        assert_eq!(ex.thr_index, vec![Some(1)]);
        assert_eq!(ex.keep, vec![true, true, false]);
        // point 0: weights 0.6, 0.2 → x = (0·0.6 + 4·0.2) / 0.8 = 1
        assert!(
            (ex.e_xy[0] - 1.0).abs() < 1e-5 && (ex.e_xy[3] - 1.25).abs() < 1e-5,
            "{:?}",
            ex.e_xy
        );
        assert_eq!(ex.corr_slot, vec![0, 1]);
        // the fixed rule keeps exactly one: the most confident (lowest dustbin, point 0: 0.2)
        let ex = extract_correspondences(input(&device, [0.3, 0.2]), CountRule::FixedOffByOne);
        assert_eq!(ex.corr_slot, vec![0]);
        // N = 0 keeps one point with the code's rule, none with the fixed one
        let ex0 = extract_correspondences(input(&device, [0.1, 0.1]), CountRule::Code);
        assert_eq!(ex0.count, vec![0]);
        assert_eq!(ex0.corr_slot.len(), 1);
        let ex0 = extract_correspondences(input(&device, [0.1, 0.1]), CountRule::FixedOffByOne);
        assert!(ex0.corr_slot.is_empty());
        // the paper's rule: |G| = 2, top-1 = 0.3 → N = round(0.6) = 1 → one point
        let exp = extract_correspondences(input(&device, [0.3, 0.2]), CountRule::Paper);
        assert_eq!(exp.count, vec![1]);
        assert_eq!(exp.corr_slot, vec![0]);
    }
}
