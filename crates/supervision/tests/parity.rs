//! Parity with the official implementation (`y2w-oc/QA-CFI2P` at `736a053`) on the recorded
//! fixtures (`shared/fixtures/parity`, see its README): W^c and `num_map` from the sample and the
//! recorded `node2proxy`, W^ℓ from the recorded sampling, and both losses from the recorded
//! log-OT outputs.
//!
//! The fixture folder is `$CFI2P_PARITY_DIR`, else `$CFI2P_SHARED/fixtures/parity` (else
//! `../shared/fixtures/parity`); without it the tests print one skip line and pass, except under
//! `CI=true`. Run with `cargo test --release -p cfi2p-supervision parity -- --nocapture` to see
//! the measured errors.

use std::path::Path;

use burn::prelude::{Device, Tensor, TensorData};
use cfi2p_supervision::{
    Aggregation, CoarseInput, CoarseTargets, FineInput, FineTargetConfig, FineTargets, PatchGrid,
    PointAssignment, Reduction, coarse_matching_loss, fine_matching_loss, quantity_aware_targets,
    stack_gt_scores_c,
};
use cfi2p_testkit::{Fixture, parity_dir};

/// W^c: the bound. The ratios are the same f32 divisions as in the reference, so the
/// measured error is expected to be 0.
const COARSE_GT_ABS_TOL: f32 = 1e-6;
/// Losses: f32 sums over 81×257 (or 101×193×66) entries in a different order than torch's.
const LOSS_REL_TOL: f32 = 1e-5;

// ------------------------------------------------------------------------------------------------
// Fixture access

/// `(2, N)` channel-first coordinates → `N` pairs.
fn pairs<T: Copy>(values: &[T], n: usize) -> Vec<[T; 2]> {
    (0..n).map(|i| [values[i], values[n + i]]).collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn tensor3(values: Vec<f32>, shape: &[usize], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(values, [shape[0], shape[1], shape[2]]), device)
}

/// The sizes a fixture set implies: its 1/4-scale grid (the image size over 4) cut into as many
/// patches as W^c has real rows, and the number of sets (W^c's real columns).
#[derive(Debug, Clone, Copy)]
struct Layout {
    grid: PatchGrid,
    num_sets: usize,
}

impl Layout {
    /// From the image's `[.., H, W]` shape and W^c's `[.., I + 1, P + 1]` shape.
    fn of(img_shape: &[usize], wc_shape: &[usize]) -> Self {
        let (h, w) = (img_shape[img_shape.len() - 2] / 4, img_shape[img_shape.len() - 1] / 4);
        let (patches, sets) = (wc_shape[wc_shape.len() - 2] - 1, wc_shape[wc_shape.len() - 1] - 1);
        let patch_size = ((h * w / patches) as f64).sqrt().round() as usize;
        assert_eq!((h / patch_size) * (w / patch_size), patches, "{h}×{w} grid, {patches} patches");
        Self { grid: PatchGrid { width: w, height: h, patch_size }, num_sets: sets }
    }

    /// W^c of one sample from the fixture's arrays.
    fn coarse(
        &self,
        point_xy: &[i64],
        pc_mask: &[bool],
        pt2node: &[i64],
        node2proxy: &[i64],
    ) -> CoarseTargets {
        let n = pc_mask.len();
        let assignment = PointAssignment::from_nodes(pt2node, node2proxy, self.num_sets).unwrap();
        let xy = pairs(point_xy, n);
        let input = CoarseInput::new(&assignment, &xy, pc_mask);
        quantity_aware_targets(&self.grid, &input, Aggregation::Min).unwrap()
    }

    /// Entries of one sample's W^c and `num_map`.
    fn per_sample(&self) -> (usize, usize) {
        let patches = self.grid.num_patches();
        ((patches + 1) * (self.num_sets + 1), patches * self.num_sets)
    }
}

/// `(B, n)` rows of a batched fixture array: `values[b·n..(b + 1)·n]`.
fn row<T>(values: &[T], b: usize, n: usize) -> &[T] {
    &values[b * n..(b + 1) * n]
}

fn assert_coarse_equal(label: &str, ours: &CoarseTargets, gt: &[f32], num_map: &[f32]) {
    let err = max_abs_diff(ours.gt_scores_c(), gt);
    let ours_map: Vec<f32> = ours.num_map().iter().map(|&c| c as f32).collect();
    let map_mismatches = ours_map.iter().zip(num_map).filter(|(a, b)| a != b).count();
    eprintln!("{label}: W^c max abs err {err:e}; num_map mismatches {map_mismatches}");
    assert!(err <= COARSE_GT_ABS_TOL, "{label}: W^c max abs err {err}");
    assert_eq!(map_mismatches, 0, "{label}: num_map differs");
}

fn assert_loss_close(label: &str, ours: f32, reference: f32) {
    let rel = (ours - reference).abs() / reference.abs();
    eprintln!("{label}: rust={ours} python={reference} rel_diff={rel:e}");
    assert!(rel <= LOSS_REL_TOL, "{label}: rust={ours} python={reference} rel_diff={rel}");
}

/// W^ℓ of every candidate from `(L, 2, m)` pixels, `(L, m)` masks, `(L, 2, n)` points, `(L, n)`.
fn fine_from(
    pixel_xy: &[[i64; 2]],
    pixel_masks: &[bool],
    point_xy: &[f32],
    point_masks: &[bool],
    num_candidates: usize,
    config: &FineTargetConfig,
    point_depths: Option<&[f32]>,
) -> FineTargets {
    let (m, n) = (pixel_masks.len() / num_candidates, point_masks.len() / num_candidates);
    let points: Vec<Vec<[f32; 2]>> =
        (0..num_candidates).map(|l| pairs(&point_xy[l * 2 * n..(l + 1) * 2 * n], n)).collect();
    let inputs: Vec<FineInput<'_>> = (0..num_candidates)
        .map(|l| FineInput {
            pixel_xy: &pixel_xy[l * m..(l + 1) * m],
            pixel_masks: &pixel_masks[l * m..(l + 1) * m],
            point_xy: &points[l],
            point_masks: &point_masks[l * n..(l + 1) * n],
            point_depths: point_depths.map(|z| &z[l * n..(l + 1) * n]),
        })
        .collect();
    FineTargets::from_candidates(m, n, &inputs, config).unwrap()
}

/// W^ℓ from a fixture's recorded sampling: `prefix` is `""` in `fine.safetensors` and
/// `"fine/"` in `grads.safetensors`; `pixel_xy` comes from the candidates' patches.
fn fine_from_fixture(
    fixture: &Fixture,
    prefix: &str,
    pixel_xy: &[[i64; 2]],
    num_candidates: usize,
    config: &FineTargetConfig,
    point_depths: Option<&[f32]>,
) -> FineTargets {
    let (pixel_masks, _) = fixture.bools(&format!("{prefix}sample_pixel_mask"));
    let (point_xy, _) = fixture.f32s(&format!("{prefix}sampled_point_xy"));
    let (point_masks, _) = fixture.bools(&format!("{prefix}sample_pt_mask"));
    fine_from(pixel_xy, &pixel_masks, &point_xy, &point_masks, num_candidates, config, point_depths)
}

fn assert_fine_equal(label: &str, ours: &FineTargets, gt_u8: &[bool], shape: &[usize]) {
    assert_eq!(ours.dims().as_slice(), shape, "{label}: shape");
    let gt: Vec<f32> = gt_u8.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect();
    let mismatches = ours.gt_scores_f().iter().zip(&gt).filter(|(a, b)| a != b).count();
    let positives = gt.iter().sum::<f32>();
    eprintln!("{label}: W^l mismatches {mismatches} of {} (reference Σ W = {positives})", gt.len());
    assert_eq!(mismatches, 0, "{label}: W^l differs");
}

// ------------------------------------------------------------------------------------------------
// Coarse

#[test]
fn parity_coarse_targets_eval_sample() {
    let Some(dir) = parity_dir() else { return };
    let (sample, coarse) =
        (Fixture::open(&dir, "sample.safetensors"), Fixture::open(&dir, "coarse.safetensors"));
    let (point_xy, _) = sample.i64s("point_xy");
    let (pc_mask, _) = sample.bools("pc_mask");
    let (pt2node, _) = sample.i64s("pt2node");
    let (node2proxy, _) = coarse.i64s("node2proxy");
    let (gt, _) = coarse.f32s("scores_gt");
    let layout = eval_layout(&dir);
    let ours = layout.coarse(&point_xy, &pc_mask, &pt2node, &node2proxy);
    let (num_map, _) = coarse.f32s("num_map");
    assert_coarse_equal("eval W^c", &ours, &gt, &num_map);
    // every in-picture point counted once, whatever the fixture set
    let in_picture = pc_mask.iter().filter(|&&m| m).count();
    assert_eq!(ours.num_map().iter().sum::<u32>() as usize, in_picture);
}

#[test]
fn parity_coarse_targets_train_batch() {
    let Some(dir) = parity_dir() else { return };
    let grads = Fixture::open(&dir, "grads.safetensors");
    let (point_xy, _) = grads.i64s("batch/point_xy");
    let (pc_mask, shape) = grads.bools("batch/pc_mask");
    let (pt2node, _) = grads.i64s("batch/pt2node");
    let (node2proxy, nodes_shape) = grads.i64s("coarse/node2proxy");
    let (gt, _) = grads.f32s("coarse/scores_gt");
    let (num_map, _) = grads.f32s("coarse/num_map");
    let (b_idx, _) = grads.i64s("fine/b_idx");
    let (n_idx, _) = grads.i64s("fine/n_idx");
    let layout = train_layout(&grads);
    let (batch_size, n, m) = (shape[0], shape[1], nodes_shape[1]);
    let (wc, nm) = layout.per_sample();
    let mut candidates = Vec::new();
    for b in 0..batch_size {
        let ours = layout.coarse(
            row(&point_xy, b, 2 * n),
            row(&pc_mask, b, n),
            row(&pt2node, b, n),
            row(&node2proxy, b, m),
        );
        let label = format!("train W^c sample {b}");
        assert_coarse_equal(&label, &ours, row(&gt, b, wc), row(&num_map, b, nm));
        let sets = ours.candidate_set_masks();
        candidates.extend((0..layout.num_sets).filter(|&j| sets[j]).map(|j| (b as i64, j as i64)));
    }
    // GT-guided training candidates (spec §2.6(f)) in `torch.where` order
    let reference: Vec<(i64, i64)> = b_idx.iter().copied().zip(n_idx.iter().copied()).collect();
    assert_eq!(candidates, reference, "training candidates");
}

#[test]
fn parity_coarse_loss() {
    let Some(dir) = parity_dir() else { return };
    let device = Device::flex();
    let coarse = Fixture::open(&dir, "coarse.safetensors");
    let (log_ot, shape) = coarse.f32s("coarse_log_ot");
    let (gt, _) = coarse.f32s("scores_gt");
    let (reference, _) = coarse.f32s("coarse_loss");
    let shape = [1, shape[0], shape[1]];
    let loss = coarse_matching_loss(
        tensor3(log_ot, &shape, &device),
        tensor3(gt, &shape, &device),
        Reduction::Mean,
    )
    .unwrap();
    assert_loss_close("eval L_c", loss.into_scalar::<f32>(), reference[0]);

    // train batch of 2, with W^c recomputed by us, on an autodiff device
    let device = Device::flex().autodiff();
    let grads = Fixture::open(&dir, "grads.safetensors");
    let (log_ot, shape) = grads.f32s("coarse/coarse_log_ot");
    let (reference, _) = grads.f32s("coarse/loss");
    let (point_xy, _) = grads.i64s("batch/point_xy");
    let (pc_mask, mask_shape) = grads.bools("batch/pc_mask");
    let (pt2node, _) = grads.i64s("batch/pt2node");
    let (node2proxy, nodes_shape) = grads.i64s("coarse/node2proxy");
    let layout = train_layout(&grads);
    let (batch_size, n, m) = (mask_shape[0], mask_shape[1], nodes_shape[1]);
    let targets: Vec<CoarseTargets> = (0..batch_size)
        .map(|b| {
            layout.coarse(
                row(&point_xy, b, 2 * n),
                row(&pc_mask, b, n),
                row(&pt2node, b, n),
                row(&node2proxy, b, m),
            )
        })
        .collect();
    let log_assign = tensor3(log_ot, &shape, &device).require_grad();
    let gt = stack_gt_scores_c(&targets, &device).unwrap();
    let loss = coarse_matching_loss(log_assign.clone(), gt, Reduction::Mean).unwrap();
    assert_loss_close("train L_c (B = 2)", loss.clone().into_scalar::<f32>(), reference[0]);
    let grad = log_assign.grad(&loss.backward()).expect("gradient reaches the log-assignment");
    assert_eq!(grad.dims(), [shape[0], shape[1], shape[2]]);
}

// ------------------------------------------------------------------------------------------------
// Fine

/// The eval candidates: pixels as recorded, and re-derived from `top3_used` (spec §2.6(h)).
/// The evaluation sample's layout (`sample.safetensors` with `coarse.safetensors`' W^c).
fn eval_layout(dir: &Path) -> Layout {
    let sample = Fixture::open(dir, "sample.safetensors");
    let coarse = Fixture::open(dir, "coarse.safetensors");
    Layout::of(&sample.shape("img"), &coarse.shape("scores_gt"))
}

/// The training batch's layout.
fn train_layout(grads: &Fixture) -> Layout {
    Layout::of(&grads.shape("batch/img_u8"), &grads.shape("coarse/scores_gt"))
}

/// The pixels of each candidate's `[L, k]` patches, in the fixture's order.
fn patch_pixels(grid: &PatchGrid, patches: &[i64], shape: &[usize]) -> Vec<[i64; 2]> {
    patches.chunks(shape[1]).flat_map(|p| grid.patch_pixels_xy(p).unwrap()).collect()
}

fn eval_fine_inputs(dir: &Path, fine: &Fixture) -> (Vec<[i64; 2]>, usize) {
    let (pixel_xy, shape) = fine.i64s("sampled_pixel_xy");
    let (num_candidates, m) = (shape[0], shape[2]);
    let recorded: Vec<[i64; 2]> =
        (0..num_candidates).flat_map(|l| pairs(&pixel_xy[l * 2 * m..(l + 1) * 2 * m], m)).collect();
    let (top3_used, top_shape) = fine.i64s("top3_used");
    let derived = patch_pixels(&eval_layout(dir).grid, &top3_used, &top_shape);
    assert_eq!(derived, recorded, "pixels from top3_used");
    (recorded, num_candidates)
}

#[test]
fn parity_fine_targets_eval() {
    let Some(dir) = parity_dir() else { return };
    let fine = Fixture::open(&dir, "fine.safetensors");
    let (pixel_xy, num_candidates) = eval_fine_inputs(&dir, &fine);
    let (gt, shape) = fine.bools("fine_gt_u8");
    let config = FineTargetConfig::default();
    let ours = fine_from_fixture(&fine, "", &pixel_xy, num_candidates, &config, None);
    assert_fine_equal("eval", &ours, &gt, &shape);

    // The depth check only removes positives (points behind the camera).
    let sample = Fixture::open(&dir, "sample.safetensors");
    let (point_z, _) = sample.f32s("point_z");
    let (sampled_idx, _) = fine.i64s("sampled_pt_idx");
    let depths: Vec<f32> = sampled_idx.iter().map(|&i| point_z[i as usize]).collect();
    let checked = FineTargetConfig { require_positive_depth: true, ..config };
    let with_depth =
        fine_from_fixture(&fine, "", &pixel_xy, num_candidates, &checked, Some(&depths));
    let [_, rows, cols] = ours.dims();
    let inner = |t: &FineTargets| -> Vec<f32> {
        t.gt_scores_f()
            .chunks(cols)
            .enumerate()
            .filter(|(r, _)| r % rows != rows - 1)
            .flat_map(|(_, row)| row[..cols - 1].to_vec())
            .collect()
    };
    let (plain, depth) = (inner(&ours), inner(&with_depth));
    assert!(plain.iter().zip(&depth).all(|(a, b)| b <= a), "depth check added a positive");
    eprintln!(
        "eval W^l positives: {} without, {} with the depth check",
        plain.iter().sum::<f32>(),
        depth.iter().sum::<f32>()
    );
}

#[test]
fn parity_fine_targets_train() {
    let Some(dir) = parity_dir() else { return };
    let grads = Fixture::open(&dir, "grads.safetensors");
    let (top3_used, shape) = grads.i64s("fine/top3_used");
    let num_candidates = shape[0];
    let pixel_xy = patch_pixels(&train_layout(&grads).grid, &top3_used, &shape);
    let (gt, shape) = grads.bools("fine/fine_gt_u8");
    let ours = fine_from_fixture(
        &grads,
        "fine/",
        &pixel_xy,
        num_candidates,
        &FineTargetConfig::default(),
        None,
    );
    assert_fine_equal("train", &ours, &gt, &shape);
}

#[test]
fn parity_fine_loss() {
    let Some(dir) = parity_dir() else { return };
    let device = Device::flex().autodiff();
    let fine = Fixture::open(&dir, "fine.safetensors");
    let (pixel_xy, num_candidates) = eval_fine_inputs(&dir, &fine);
    let ours =
        fine_from_fixture(&fine, "", &pixel_xy, num_candidates, &FineTargetConfig::default(), None);
    let (log_ot, shape) = fine.f32s("fine_log_ot");
    let (reference, _) = fine.f32s("fine_loss");
    let log_assign = tensor3(log_ot.clone(), &shape, &device).require_grad();
    let gt = ours.gt_scores_tensor(&device).unwrap();
    let loss = fine_matching_loss(log_assign.clone(), gt.clone(), Reduction::Mean).unwrap();
    assert_loss_close("eval L_f (mean over 101)", loss.clone().into_scalar::<f32>(), reference[0]);
    assert!(log_assign.grad(&loss.backward()).is_some());
    let sum = fine_matching_loss(tensor3(log_ot, &shape, &device), gt, Reduction::Sum).unwrap();
    assert_loss_close(
        "eval L_f (sum, Eq. 18)",
        sum.into_scalar::<f32>(),
        reference[0] * num_candidates as f32,
    );
}
