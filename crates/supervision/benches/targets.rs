//! Micro-benchmark of the targets (and, for scale, the losses) at KITTI sizes.
//!
//! `RAYON_NUM_THREADS=1 cargo bench --workspace --bench targets` — the target builders
//! are single-threaded; the variable pins Burn's pool for the loss rows. Prints the median (and
//! minimum) over repeats; no assertion, the budget (< 5 ms per target on one core) is read off.

use std::hint::black_box;
use std::time::Instant;

use burn::prelude::{Device, Tensor, TensorData};
use cfi2p_supervision::{
    Aggregation, CoarseInput, FineInput, FineTargetConfig, FineTargets, PatchGrid, PointAssignment,
    Reduction, SetCenters, coarse_matching_loss, fine_matching_loss, geoloc_targets,
    matr2d3d_targets, quantity_aware_targets,
};

const NUM_POINTS: usize = 40960;
const NUM_NODES: usize = 1280;
const NUM_SETS: usize = 256;
const NUM_CANDIDATES: usize = 150;
const NUM_PIXELS: usize = 192;
const NUM_SAMPLED: usize = 65;
const REPEATS: usize = 51;

/// A 64-bit LCG: deterministic, dependency-free synthetic data.
struct Lcg(u64);

impl Lcg {
    fn next_u32(&mut self) -> u32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 33) as u32
    }
    fn below(&mut self, n: usize) -> usize {
        self.next_u32() as usize % n
    }
    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * (self.next_u32() as f32 / (1u64 << 31) as f32)
    }
}

fn time<T>(mut f: impl FnMut() -> T) -> (f64, f64) {
    let mut samples: Vec<f64> = (0..REPEATS)
        .map(|_| {
            let start = Instant::now();
            black_box(f());
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    (samples[REPEATS / 2], samples[0])
}

fn main() {
    let grid = PatchGrid::KITTI;
    let mut rng = Lcg(7);

    // A KITTI-like sample: ~13% of the points in picture (5372 of 40960 in the fixture).
    let pt2node: Vec<i64> = (0..NUM_POINTS).map(|_| rng.below(NUM_NODES) as i64).collect();
    let node2proxy: Vec<i64> = (0..NUM_NODES).map(|_| rng.below(NUM_SETS) as i64).collect();
    let point_xy_float: Vec<[f32; 2]> =
        (0..NUM_POINTS).map(|_| [rng.uniform(-64.0, 192.0), rng.uniform(-18.0, 58.0)]).collect();
    let point_xy: Vec<[i64; 2]> = point_xy_float
        .iter()
        .map(|&[u, v]| [u.round_ties_even() as i64, v.round_ties_even() as i64])
        .collect();
    let masks: Vec<bool> =
        point_xy.iter().map(|&[x, y]| grid.contains(x, y) && rng.below(2) == 0).collect();
    let assignment = PointAssignment::from_nodes(&pt2node, &node2proxy, NUM_SETS).unwrap();
    let input = CoarseInput::new(&assignment, &point_xy, &masks);
    let center_xy: Vec<[i64; 2]> =
        (0..NUM_SETS).map(|_| [rng.below(128) as i64, rng.below(40) as i64]).collect();
    let center_masks = vec![true; NUM_SETS];
    let centers = SetCenters { xy: &center_xy, in_picture_masks: &center_masks };

    // 150 candidates of 3 patches × 64 pixels and 65 points around them.
    let mut pixel_xy = Vec::new();
    let mut sampled_xy = Vec::new();
    for _ in 0..NUM_CANDIDATES {
        let patches: Vec<i64> = (0..3).map(|_| rng.below(grid.num_patches()) as i64).collect();
        let pixels = grid.patch_pixels_xy(&patches).unwrap();
        let points: Vec<[f32; 2]> = (0..NUM_SAMPLED)
            .map(|_| {
                let [x, y] = pixels[rng.below(pixels.len())];
                [x as f32 + rng.uniform(-3.0, 3.0), y as f32 + rng.uniform(-3.0, 3.0)]
            })
            .collect();
        pixel_xy.push(pixels);
        sampled_xy.push(points);
    }
    let pixel_masks: Vec<Vec<bool>> =
        (0..NUM_CANDIDATES).map(|l| vec![l % 10 != 0; NUM_PIXELS]).collect();
    let point_masks: Vec<Vec<bool>> =
        (0..NUM_CANDIDATES).map(|l| (0..NUM_SAMPLED).map(|s| s < 10 + l % 56).collect()).collect();
    let fine_inputs: Vec<FineInput<'_>> = (0..NUM_CANDIDATES)
        .map(|l| FineInput {
            pixel_xy: &pixel_xy[l],
            pixel_masks: &pixel_masks[l],
            point_xy: &sampled_xy[l],
            point_masks: &point_masks[l],
            point_depths: None,
        })
        .collect();
    let fine_config = FineTargetConfig::default();

    let in_picture = masks.iter().filter(|&&m| m).count();
    println!(
        "cfi2p-supervision targets: N = {NUM_POINTS} ({in_picture} in picture), {} x {NUM_SETS} \
         W^c; {NUM_CANDIDATES} fine candidates of {NUM_PIXELS} x {NUM_SAMPLED}; median of \
         {REPEATS} runs",
        grid.num_patches()
    );
    println!("{:<44} {:>11} {:>11}", "case", "median ms", "min ms");
    let row = |name: &str, (median, min): (f64, f64)| {
        println!("{name:<44} {median:>11.3} {min:>11.3}");
    };
    row(
        "PointAssignment::from_nodes (40960 -> 256)",
        time(|| PointAssignment::from_nodes(&pt2node, &node2proxy, NUM_SETS).unwrap()),
    );
    row(
        "W^c quantity-aware, min",
        time(|| quantity_aware_targets(&grid, &input, Aggregation::Min).unwrap()),
    );
    row(
        "W^c quantity-aware, mean",
        time(|| quantity_aware_targets(&grid, &input, Aggregation::Mean).unwrap()),
    );
    row("W^c GeoLoc baseline", time(|| geoloc_targets(&grid, &input, &centers).unwrap()));
    row(
        "W^c 2D3D-MATR baseline (tau = 1)",
        time(|| matr2d3d_targets(&grid, &input, &point_xy_float, 1.0, 0.3).unwrap()),
    );
    row(
        "W^l, 150 candidates",
        time(|| {
            FineTargets::from_candidates(NUM_PIXELS, NUM_SAMPLED, &fine_inputs, &fine_config)
                .unwrap()
        }),
    );

    // Losses on the flex autodiff device, forward + backward (Burn's own pool).
    let device = Device::flex().autodiff();
    let coarse = quantity_aware_targets(&grid, &input, Aggregation::Min).unwrap();
    let gt_c = coarse.gt_scores_tensor(&device).unsqueeze_dim::<3>(0);
    let log_c: Vec<f32> = (0..81 * 257).map(|_| rng.uniform(-12.0, 0.0)).collect();
    let log_c = Tensor::<3>::from_data(TensorData::new(log_c, [1, 81, 257]), &device);
    row(
        "L_c forward + backward (B = 1, flex)",
        time(|| {
            let z = log_c.clone().require_grad();
            coarse_matching_loss(z, gt_c.clone(), Reduction::Mean).unwrap().backward()
        }),
    );
    let fine =
        FineTargets::from_candidates(NUM_PIXELS, NUM_SAMPLED, &fine_inputs, &fine_config).unwrap();
    let gt_f = fine.gt_scores_tensor(&device).unwrap();
    let len = NUM_CANDIDATES * 193 * 66;
    let log_f: Vec<f32> = (0..len).map(|_| rng.uniform(-12.0, 0.0)).collect();
    let log_f = Tensor::<3>::from_data(TensorData::new(log_f, [NUM_CANDIDATES, 193, 66]), &device);
    row(
        "L_f forward + backward (L = 150, flex)",
        time(|| {
            let z = log_f.clone().require_grad();
            fine_matching_loss(z, gt_f.clone(), Reduction::Mean).unwrap().backward()
        }),
    );
}
