//! Property tests of the targets on random clouds and assignments: each property runs on
//! [`CASES`] seeded random cases, and a failure names its case's seed.
//!
//! Plain seeded loops rather than proptest: proptest turns on `regex-syntax`'s default
//! feature, which Burn also depends on, so the test build would compile all of Burn a second
//! time with another feature set (see ARCHITECTURE.md, Features).

use cfi2p_supervision::{
    Aggregation, CoarseInput, CoarseTargets, FineInput, FineTargetConfig, FineTargets, PatchGrid,
    PointAssignment, SetCenters, geoloc_targets, matr2d3d_targets, quantity_aware_targets,
};
use rand::{Rng, RngExt, SeedableRng};
use rand_pcg::Pcg64;

/// Sums of up to 256 f32 ratios that add up to at most 1 in exact arithmetic.
const SUM_TOL: f32 = 1e-5;

/// A random sample: per point `(x_float, y_float, visible, node)`, and each node's set.
#[derive(Debug, Clone)]
struct Cloud {
    points: Vec<(f32, f32, bool, i64)>,
    node2proxy: Vec<i64>,
    num_sets: usize,
}

impl Cloud {
    fn point_xy(&self) -> Vec<[i64; 2]> {
        self.points
            .iter()
            .map(|&(u, v, ..)| [u.round_ties_even() as i64, v.round_ties_even() as i64])
            .collect()
    }

    fn point_xy_float(&self) -> Vec<[f32; 2]> {
        self.points.iter().map(|&(u, v, ..)| [u, v]).collect()
    }

    fn masks(&self) -> Vec<bool> {
        let grid = PatchGrid::KITTI;
        self.point_xy()
            .iter()
            .zip(&self.points)
            .map(|(&[x, y], &(_, _, visible, _))| visible && grid.contains(x, y))
            .collect()
    }

    fn assignment(&self) -> PointAssignment {
        let pt2node: Vec<i64> = self.points.iter().map(|p| p.3).collect();
        PointAssignment::from_nodes(&pt2node, &self.node2proxy, self.num_sets).unwrap()
    }

    fn targets(&self, aggregation: Aggregation) -> CoarseTargets {
        let (assignment, xy, masks) = (self.assignment(), self.point_xy(), self.masks());
        let input = CoarseInput::new(&assignment, &xy, &masks);
        quantity_aware_targets(&PatchGrid::KITTI, &input, aggregation).unwrap()
    }
}

/// Random cases per property.
const CASES: u64 = 128;

/// Runs `property` on [`CASES`] generators seeded 0, 1, …; the panic message names the seed.
fn for_each_case(name: &str, property: impl Fn(&mut Pcg64)) {
    for seed in 0..CASES {
        let mut rng = Pcg64::seed_from_u64(seed);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| property(&mut rng)));
        if let Err(panic) = outcome {
            eprintln!("{name}: failed for seed {seed}");
            std::panic::resume_unwind(panic);
        }
    }
}

/// 1–11 sets, 1–29 nodes, 1–299 points spread past the 128×40 grid, 80 % visible.
fn cloud(rng: &mut impl Rng) -> Cloud {
    let num_sets = rng.random_range(1usize..12);
    let num_nodes = rng.random_range(1usize..30);
    let node2proxy = (0..num_nodes).map(|_| rng.random_range(0..num_sets as i64)).collect();
    let num_points = rng.random_range(1usize..300);
    let points = (0..num_points)
        .map(|_| {
            (
                rng.random_range(-20.0f32..148.0),
                rng.random_range(-10.0f32..50.0),
                rng.random_bool(0.8),
                rng.random_range(0..num_nodes as i64),
            )
        })
        .collect();
    Cloud { points, node2proxy, num_sets }
}

fn ratios_to_patch(w: &CoarseTargets, patch: usize) -> f32 {
    let (_, num_sets) = w.dims();
    let size = w.patch_sizes()[patch];
    if size == 0 {
        return 0.0;
    }
    (0..num_sets).map(|j| w.num_map()[patch * num_sets + j] as f32 / size as f32).sum()
}

fn ratios_to_set(w: &CoarseTargets, set: usize) -> f32 {
    let (num_patches, num_sets) = w.dims();
    let size = w.set_sizes()[set];
    if size == 0 {
        return 0.0;
    }
    (0..num_patches).map(|p| w.num_map()[p * num_sets + set] as f32 / size as f32).sum()
}

/// For binary targets: entries are 0/1 and a dustbin is 1 exactly when its line has no positive.
fn assert_binary_dustbins(w: &CoarseTargets) {
    let (num_patches, num_sets) = w.dims();
    assert!(w.gt_scores_c().iter().all(|&v| v == 0.0 || v == 1.0));
    for p in 0..num_patches {
        let any = (0..num_sets).any(|j| w.get(p, j) == 1.0);
        assert_eq!(w.get(p, num_sets), if any { 0.0 } else { 1.0 });
    }
    for j in 0..num_sets {
        let any = (0..num_patches).any(|p| w.get(p, j) == 1.0);
        assert_eq!(w.get(num_patches, j), if any { 0.0 } else { 1.0 });
    }
    assert_eq!(w.get(num_patches, num_sets), 0.0);
}

#[test]
fn marginals_and_dustbins() {
    for_each_case("marginals_and_dustbins", |rng| {
        let cloud = cloud(rng);
        let w = cloud.targets(Aggregation::Min);
        let (num_patches, num_sets) = w.dims();
        for p in 0..num_patches {
            let sum: f32 = (0..num_sets).map(|j| w.get(p, j)).sum();
            assert!((0.0..=1.0 + SUM_TOL).contains(&sum), "row {p} sums to {sum}");
            let expected = 1.0 - ratios_to_patch(&w, p);
            assert!((w.get(p, num_sets) - expected).abs() <= SUM_TOL);
        }
        for j in 0..num_sets {
            let sum: f32 = (0..num_patches).map(|p| w.get(p, j)).sum();
            assert!((0.0..=1.0 + SUM_TOL).contains(&sum), "column {j} sums to {sum}");
            let expected = if w.set_sizes()[j] == 0 { 1.0 } else { 1.0 - ratios_to_set(&w, j) };
            let dustbin = w.get(num_patches, j);
            assert!((dustbin - expected).abs() <= SUM_TOL, "set {j}: {dustbin} vs {expected}");
            assert!((0.0..=1.0).contains(&dustbin));
        }
        assert_eq!(w.get(num_patches, num_sets), 0.0);
        assert!(w.gt_scores_c().iter().all(|v| v.is_finite() && *v >= 0.0));
        let in_picture = cloud.masks().iter().filter(|&&m| m).count() as u32;
        assert_eq!(w.num_map().iter().sum::<u32>(), in_picture);
    });
}

#[test]
fn min_below_mean_below_max() {
    for_each_case("min_below_mean_below_max", |rng| {
        let cloud = cloud(rng);
        let (lo, mid, hi) = (
            cloud.targets(Aggregation::Min),
            cloud.targets(Aggregation::Mean),
            cloud.targets(Aggregation::Max),
        );
        for ((a, b), c) in lo.gt_scores_c().iter().zip(mid.gt_scores_c()).zip(hi.gt_scores_c()) {
            assert!(a <= b && b <= c, "{a} {b} {c}");
        }
    });
}

#[test]
fn invariant_to_point_order() {
    for_each_case("invariant_to_point_order", |rng| {
        let cloud = cloud(rng);
        let seed: u64 = rng.random();
        let mut shuffled = cloud.clone();
        // Fisher–Yates with a small LCG driven by the seed
        let mut state = seed | 1;
        for i in (1..shuffled.points.len()).rev() {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            shuffled.points.swap(i, (state >> 33) as usize % (i + 1));
        }
        for aggregation in [Aggregation::Min, Aggregation::Max, Aggregation::Mean] {
            assert_eq!(cloud.targets(aggregation), shuffled.targets(aggregation));
        }
    });
}

#[test]
fn duplicating_a_set_keeps_its_share() {
    for_each_case("duplicating_a_set_keeps_its_share", |rng| {
        let cloud = cloud(rng);
        let before = cloud.targets(Aggregation::Min);
        let set = rng.random_range(0..cloud.num_sets);
        let sets = cloud.assignment().point_sets().to_vec();
        let mut denser = cloud.clone();
        for (i, &s) in sets.iter().enumerate() {
            if s as usize == set {
                denser.points.push(cloud.points[i]);
            }
        }
        let after = denser.targets(Aggregation::Min);
        let (num_patches, num_sets) = before.dims();
        assert_eq!(after.set_sizes()[set], 2 * before.set_sizes()[set]);
        for p in 0..num_patches {
            let share = |w: &CoarseTargets| {
                let size = w.set_sizes()[set];
                if size == 0 { 0.0 } else { w.num_map()[p * num_sets + set] as f32 / size as f32 }
            };
            assert_eq!(share(&before), share(&after), "r← of patch {}", p);
        }
        assert_eq!(before.get(num_patches, set), after.get(num_patches, set));
    });
}

#[test]
fn binary_baselines_have_binary_dustbins() {
    for_each_case("binary_baselines_have_binary_dustbins", |rng| {
        let cloud = cloud(rng);
        let centers: Vec<(i64, i64, bool)> = (0..12)
            .map(|_| (rng.random_range(-5i64..133), rng.random_range(-5i64..45), rng.random()))
            .collect();
        let threshold = rng.random_range(0.0f32..0.9);
        let grid = PatchGrid::KITTI;
        let (assignment, xy, masks, xy_float) =
            (cloud.assignment(), cloud.point_xy(), cloud.masks(), cloud.point_xy_float());
        let input = CoarseInput::new(&assignment, &xy, &masks);
        let matr = matr2d3d_targets(&grid, &input, &xy_float, 1.0, threshold).unwrap();
        assert_binary_dustbins(&matr);
        let quantity = cloud.targets(Aggregation::Min);
        assert_eq!(matr.num_map(), quantity.num_map());
        let centers = &centers[..cloud.num_sets];
        let center_xy: Vec<[i64; 2]> = centers.iter().map(|&(x, y, _)| [x, y]).collect();
        let center_masks: Vec<bool> =
            centers.iter().map(|&(x, y, visible)| visible && grid.contains(x, y)).collect();
        let geoloc = geoloc_targets(
            &grid,
            &input,
            &SetCenters { xy: &center_xy, in_picture_masks: &center_masks },
        )
        .unwrap();
        assert_binary_dustbins(&geoloc);
        let (num_patches, num_sets) = geoloc.dims();
        for j in 0..num_sets {
            let column: f32 = (0..=num_patches).map(|p| geoloc.get(p, j)).sum();
            assert_eq!(column, 1.0, "GeoLoc: each set has exactly one target");
        }
    });
}

#[test]
fn fine_target_matches_brute_force() {
    for_each_case("fine_target_matches_brute_force", |rng| {
        let num_pixels = rng.random_range(1usize..40);
        let pixels: Vec<(i64, i64, bool)> = (0..num_pixels)
            .map(|_| (rng.random_range(0i64..20), rng.random_range(0i64..20), rng.random_bool(0.8)))
            .collect();
        let num_points = rng.random_range(1usize..20);
        let points: Vec<(f32, f32, bool)> = (0..num_points)
            .map(|_| {
                (
                    rng.random_range(-2.0f32..22.0),
                    rng.random_range(-2.0f32..22.0),
                    rng.random_bool(0.8),
                )
            })
            .collect();
        let pixel_xy: Vec<[i64; 2]> = pixels.iter().map(|&(x, y, _)| [x, y]).collect();
        let pixel_masks: Vec<bool> = pixels.iter().map(|p| p.2).collect();
        let point_xy: Vec<[f32; 2]> = points.iter().map(|&(u, v, _)| [u, v]).collect();
        let point_masks: Vec<bool> = points.iter().map(|p| p.2).collect();
        let input = FineInput {
            pixel_xy: &pixel_xy,
            pixel_masks: &pixel_masks,
            point_xy: &point_xy,
            point_masks: &point_masks,
            point_depths: None,
        };
        let (m, n) = (pixels.len(), points.len());
        let targets =
            FineTargets::from_candidates(m, n, &[input], &FineTargetConfig::default()).unwrap();
        let w = targets.candidate(0).unwrap();
        let cols = n + 1;
        for i in 0..m {
            for j in 0..n {
                let (dx, dy) = (
                    pixel_xy[i][0] as f32 - point_xy[j][0],
                    pixel_xy[i][1] as f32 - point_xy[j][1],
                );
                let positive =
                    pixel_masks[i] && point_masks[j] && (dx * dx + dy * dy).sqrt() <= 1.0;
                assert_eq!(w[i * cols + j], if positive { 1.0 } else { 0.0 });
            }
            let row_sum: f32 = w[i * cols..i * cols + n].iter().sum();
            assert_eq!(w[i * cols + n], (1.0 - row_sum).max(0.0));
        }
        for j in 0..n {
            let col_sum: f32 = (0..m).map(|i| w[i * cols + j]).sum();
            assert_eq!(w[m * cols + j], (1.0 - col_sum).max(0.0));
        }
        assert_eq!(w[m * cols + n], 0.0);
    });
}
