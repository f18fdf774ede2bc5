//! Point resampling (spec §1.4 step 4), farthest point sampling (step 12), the point→node
//! nearest-neighbour assignment (step 13) and the node→proxy one (the model's, spec §2.3 step 4).

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// The reference's `downsample_pc` index rule for `num_points` out of `num_raw`.
///
/// With `num_raw ≥ num_points` the result is `choose(num_raw, num_points)` (distinct, in draw
/// order). Otherwise `0..num_raw` is tiled as many whole times as fit while
/// `num_raw + len < num_points`, and `choose(num_raw, num_points − len)` fills the rest.
/// `choose(population, amount)` must return `amount` distinct indices below `population`.
pub fn resample_indices<E>(
    num_raw: usize,
    num_points: usize,
    mut choose: impl FnMut(usize, usize) -> Result<Vec<usize>, E>,
) -> Result<Vec<usize>, E> {
    if num_raw >= num_points {
        return choose(num_raw, num_points);
    }
    let mut indices: Vec<usize> = (0..num_raw).collect();
    while num_raw + indices.len() < num_points {
        indices.extend(0..num_raw);
    }
    let rest = choose(num_raw, num_points - indices.len())?;
    indices.extend(rest);
    Ok(indices)
}

/// Farthest point sampling of `k` points from `points`, starting at `start`, returning indices
/// into `points` **in selection order** (the first `k'` of an FPS of `k` are an FPS of `k'`,
/// which the model relies on: the first 256 nodes are the proxies).
///
/// Exactly the reference's numpy loop (`FarthestSampler.sample`): squared distances summed as
/// `(dx² + dy²) + dz²` in float64, a running minimum, and the first maximum on ties.
///
/// # Shapes
/// - `points`: `[N, 3]`, any frame; result `[k]`, `k ≤ N`.
pub fn farthest_point_sampling(points: &[[f64; 3]], k: usize, start: usize) -> Vec<usize> {
    assert!(
        k <= points.len() && start < points.len(),
        "FPS of {k} from {} at {start}",
        points.len()
    );
    let mut selected = Vec::with_capacity(k);
    if k == 0 {
        return selected;
    }
    // Structure of arrays and 8 independent lanes, so the update and the running maximum
    // vectorise (`update_max`); then the first index of the maximum. The same float64 values
    // and the same first-maximum rule as numpy's two passes (`np.minimum`, `np.argmax`).
    let xs: Vec<f64> = points.iter().map(|p| p[0]).collect();
    let ys: Vec<f64> = points.iter().map(|p| p[1]).collect();
    let zs: Vec<f64> = points.iter().map(|p| p[2]).collect();
    let mut distances = vec![f64::INFINITY; points.len()];
    let mut current = start;
    for _ in 0..k {
        selected.push(current);
        let c = [xs[current], ys[current], zs[current]];
        let max = update_max(&mut distances, [&xs, &ys, &zs], c);
        // Non-finite input (a caller bug: clouds are checked finite on loading) must not panic.
        current = first_equal(&distances, max).unwrap_or(0);
    }
    selected
}

/// `d = min(d, |p − c|²)` for every point, returning the largest `d`. Compiled for AVX-512 and
/// AVX2 as well, chosen at run time (the build targets baseline x86-64); no FMA contraction in
/// Rust, so every target gives numpy's values bit for bit.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn update_max(distances: &mut [f64], [xs, ys, zs]: [&[f64]; 3], c: [f64; 3]) -> f64 {
    const LANES: usize = 8;
    let n = distances.len();
    let update = |d: &mut f64, x: f64, y: f64, z: f64| -> f64 {
        let (dx, dy, dz) = (c[0] - x, c[1] - y, c[2] - z);
        let new = dx * dx + dy * dy + dz * dz;
        *d = if new < *d { new } else { *d };
        *d
    };
    let mut lanes = [f64::NEG_INFINITY; LANES];
    let body = n / LANES * LANES;
    for (((d, x), y), z) in distances[..body]
        .chunks_exact_mut(LANES)
        .zip(xs.chunks_exact(LANES))
        .zip(ys.chunks_exact(LANES))
        .zip(zs.chunks_exact(LANES))
    {
        for j in 0..LANES {
            let v = update(&mut d[j], x[j], y[j], z[j]);
            lanes[j] = if v > lanes[j] { v } else { lanes[j] };
        }
    }
    let mut max = lanes.iter().fold(f64::NEG_INFINITY, |m, &v| if v > m { v } else { m });
    for i in body..n {
        let v = update(&mut distances[i], xs[i], ys[i], zs[i]);
        max = if v > max { v } else { max };
    }
    max
}

/// `values.iter().position(|&v| v == target)`, in blocks whose test vectorises (an early-exit
/// loop does not): the FPS's `np.argmax` pass.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn first_equal(values: &[f64], target: f64) -> Option<usize> {
    const BLOCK: usize = 32;
    for (b, block) in values.chunks(BLOCK).enumerate() {
        if block.iter().fold(false, |hit, &v| hit | (v == target)) {
            return block.iter().position(|&v| v == target).map(|i| b * BLOCK + i);
        }
    }
    None
}

/// The index of the nearest node of every point (1-NN, squared Euclidean), as the reference's
/// `cKDTree(node).query(pc, k=1)`: the point-to-node grouping of the paper's Eq. 6.
///
/// The points are binned into a grid; each occupied cell gets the nodes that can be nearest to
/// any point of the cell's bounding box (a node whose distance to the box exceeds the smallest
/// farthest-distance of any node to the box cannot be), and its points scan only those
/// (`CellCandidates`). Exact: the same squared distances as the kd-tree, ties to the smaller
/// node index (ties between distinct nodes are measure-zero on real clouds, and the parity
/// test holds every assignment). 1.9× the kd-tree's speed on a KITTI frame; the kd-tree
/// ([`nearest_node_indices_kdtree`]) is the test oracle and serves non-finite input.
///
/// # Shapes
/// - `points`: `[N, 3]`, `nodes`: `[M, 3]` (same frame), result `[N]` with values `< M`.
///
/// # Panics
/// With no nodes (a caller bug: the processing always has `M ≥ 1`).
pub fn nearest_node_indices(points: &[[f64; 3]], nodes: &[[f64; 3]]) -> Vec<u32> {
    assert!(!nodes.is_empty(), "nearest node among zero nodes");
    let finite = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
    if points.is_empty() || !points.iter().all(finite) || !nodes.iter().all(finite) {
        // the loaders reject non-finite clouds; a caller's may hold them
        return nearest_node_indices_kdtree(points, nodes);
    }
    let grid = PointGrid::new(points, nodes.len());
    let mut assigned = vec![0u32; points.len()];
    let mut candidates = CellCandidates::default();
    for members in grid.cells() {
        candidates.fill(points, members, nodes);
        for &i in members {
            assigned[i as usize] = candidates.nearest(&points[i as usize]);
        }
    }
    assigned
}

/// [`nearest_node_indices`] by a kd-tree (kiddo): the oracle of its tests, and its path for
/// non-finite input.
pub fn nearest_node_indices_kdtree(points: &[[f64; 3]], nodes: &[[f64; 3]]) -> Vec<u32> {
    assert!(!nodes.is_empty(), "nearest node among zero nodes");
    // An immutable tree only fails to build beyond u32::MAX items.
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(nodes).expect("node tree");
    points
        .iter()
        .map(|p| tree.query(p).nearest_one::<SquaredEuclidean<f64>>().execute().item as u32)
        .collect()
}

/// Finite points binned into a uniform grid over their bounding box, members listed per cell.
struct PointGrid {
    /// Point indices grouped by cell (counting sort, so in index order within a cell).
    order: Vec<u32>,
    /// `order[starts[c]..starts[c + 1]]` are cell c's points.
    starts: Vec<usize>,
}

impl PointGrid {
    /// Cells of about the spacing of `num_nodes` nodes spread over the box, so that a cell's
    /// candidate list stays a few dozen nodes.
    fn new(points: &[[f64; 3]], num_nodes: usize) -> Self {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for c in 0..3 {
                lo[c] = lo[c].min(p[c]);
                hi[c] = hi[c].max(p[c]);
            }
        }
        let extent = std::array::from_fn::<f64, 3, _>(|c| hi[c] - lo[c]);
        let largest = extent.iter().copied().fold(0.0, f64::max);
        // flat axes count as a thousandth of the largest, so the cell size stays positive
        let volume: f64 = extent.iter().map(|&e| e.max(largest * 1e-3)).product();
        let mut size = (volume / num_nodes.max(1) as f64).cbrt();
        let dims = |size: f64| extent.map(|e| if size > 0.0 { (e / size) as usize + 1 } else { 1 });
        // cap the cell count at four per node (and per point) for degenerate boxes
        let cap = 4 * num_nodes.min(points.len()).max(1);
        while size > 0.0 && dims(size).iter().product::<usize>() > cap {
            size *= 1.25;
        }
        let dims = dims(size);
        let cell = |p: &[f64; 3]| -> usize {
            let at = |c: usize| {
                if size > 0.0 { (((p[c] - lo[c]) / size) as usize).min(dims[c] - 1) } else { 0 }
            };
            (at(0) * dims[1] + at(1)) * dims[2] + at(2)
        };
        let cells: Vec<usize> = points.iter().map(cell).collect();
        let mut starts = vec![0usize; dims.iter().product::<usize>() + 1];
        for &c in &cells {
            starts[c + 1] += 1;
        }
        for c in 1..starts.len() {
            starts[c] += starts[c - 1];
        }
        let mut next = starts.clone();
        let mut order = vec![0u32; points.len()];
        for (i, &c) in cells.iter().enumerate() {
            order[next[c]] = i as u32;
            next[c] += 1;
        }
        Self { order, starts }
    }

    /// The members of every occupied cell.
    fn cells(&self) -> impl Iterator<Item = &[u32]> {
        self.starts.windows(2).map(|w| &self.order[w[0]..w[1]]).filter(|m| !m.is_empty())
    }
}

/// The nodes that can be nearest to some point of one cell, in node order, as structure of
/// arrays (so the distance loop vectorises).
#[derive(Default)]
struct CellCandidates {
    xs: Vec<f64>,
    ys: Vec<f64>,
    zs: Vec<f64>,
    ids: Vec<u32>,
}

/// Slack on the candidate bound: the box distances are rounded, and a node within rounding of
/// the bound must stay a candidate (a larger list costs time, never exactness).
const CANDIDATE_SLACK: f64 = 1e-9;

impl CellCandidates {
    /// The candidates of the box around `members`: every node whose squared distance to the
    /// box is at most `U = min over nodes of the squared distance to the box's farthest
    /// corner`. Any point of the box has a node within `√U`, and a node farther than that
    /// from the whole box cannot beat it.
    fn fill(&mut self, points: &[[f64; 3]], members: &[u32], nodes: &[[f64; 3]]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for &i in members {
            let p = &points[i as usize];
            for c in 0..3 {
                lo[c] = lo[c].min(p[c]);
                hi[c] = hi[c].max(p[c]);
            }
        }
        let (gap, far) = box_distances(nodes, lo, hi);
        let bound = far.iter().copied().fold(f64::INFINITY, f64::min);
        let bound = bound + bound * CANDIDATE_SLACK + f64::MIN_POSITIVE;
        self.xs.clear();
        self.ys.clear();
        self.zs.clear();
        self.ids.clear();
        for (j, (n, &g)) in nodes.iter().zip(&gap).enumerate() {
            if g <= bound {
                self.xs.push(n[0]);
                self.ys.push(n[1]);
                self.zs.push(n[2]);
                self.ids.push(j as u32);
            }
        }
    }

    /// The first nearest candidate of `p`, with the kd-tree's squared distance
    /// `(dx² + dy²) + dz²`.
    fn nearest(&self, p: &[f64; 3]) -> u32 {
        let (mut best, mut at) = (f64::INFINITY, 0usize);
        for k in 0..self.ids.len() {
            let (dx, dy, dz) = (self.xs[k] - p[0], self.ys[k] - p[1], self.zs[k] - p[2]);
            let d = dx * dx + dy * dy + dz * dz;
            if d < best {
                (best, at) = (d, k);
            }
        }
        self.ids[at]
    }
}

/// Squared distances of every node to the box `[lo, hi]` and to its farthest corner.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn box_distances(nodes: &[[f64; 3]], lo: [f64; 3], hi: [f64; 3]) -> (Vec<f64>, Vec<f64>) {
    nodes
        .iter()
        .map(|n| {
            let (mut gap, mut far) = (0.0, 0.0);
            for c in 0..3 {
                let outside = (lo[c] - n[c]).max(n[c] - hi[c]).max(0.0);
                let farthest = (n[c] - lo[c]).abs().max((hi[c] - n[c]).abs());
                gap += outside * outside;
                far += farthest * farthest;
            }
            (gap, far)
        })
        .unzip()
}

/// Index of the nearest of the first `num_proxy` nodes for every node: the map that groups the
/// points into the paper's sets `G_j` of Eq. 6 (`set = node2proxy[pt2node]`).
///
/// The reference computes it inside the network, in float32, as the first minimum of
/// `sqrt(Σ d²)`; this is the same formula, so ties break the same way. It is computed once per
/// sample here, and the batch carries it to both the targets and the model (the model's
/// `ops::nearest_indices` is the test oracle).
///
/// # Shapes
/// - `nodes`: `[M, 3]` in FPS order; result `[M]`, values in `0..min(num_proxy, M)`.
pub fn node_to_proxy(nodes: &[[f32; 3]], num_proxy: usize) -> Vec<u32> {
    let proxies = &nodes[..num_proxy.min(nodes.len())];
    nodes
        .iter()
        .map(|n| {
            let mut best = (f32::INFINITY, 0usize);
            for (j, p) in proxies.iter().enumerate() {
                let (dx, dy, dz) = (n[0] - p[0], n[1] - p[1], n[2] - p[2]);
                let d = (dx * dx + dy * dy + dz * dz).sqrt();
                if d < best.0 {
                    best = (d, j);
                }
            }
            best.1 as u32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn random_points(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        (0..n).map(|_| std::array::from_fn(|_| rng.random_range(-40.0..40.0))).collect()
    }

    #[test]
    fn node_to_proxy_is_the_first_nearest_proxy() {
        // nodes 0 and 1 are the proxies; node 2 is equidistant (first wins), node 3 nearer 1
        let nodes = [[0.0f32, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.5, 0.5, 0.0]];
        assert_eq!(node_to_proxy(&nodes, 2), vec![0, 1, 0, 1]);
        // a proxy is its own nearest proxy, whatever the cloud
        let cloud: Vec<[f32; 3]> =
            random_points(300, 5).iter().map(|p| p.map(|v| v as f32)).collect();
        let map = node_to_proxy(&cloud, 40);
        assert!((0..40).all(|j| map[j] == j as u32));
        assert!(map.iter().all(|&j| j < 40));
    }

    #[test]
    fn resampling_follows_the_tiling_rule() {
        let mut calls = Vec::new();
        let mut choose = |population: usize, amount: usize| -> Result<Vec<usize>, ()> {
            calls.push((population, amount));
            Ok((0..amount).rev().collect())
        };
        assert_eq!(resample_indices(10, 4, &mut choose).unwrap(), vec![3, 2, 1, 0]);
        // 10 raw points, 25 wanted: 0..10 is tiled while 10 + len < 25, i.e. twice (len 20),
        // then 5 are drawn; the draw never exceeds the population.
        let indices = resample_indices(10, 25, &mut choose).unwrap();
        assert_eq!(indices.len(), 25);
        assert_eq!(&indices[..20], &(0..10).chain(0..10).collect::<Vec<_>>()[..]);
        assert_eq!(&indices[20..], &[4, 3, 2, 1, 0]);
        assert_eq!(
            resample_indices(10, 35, &mut choose).unwrap()[..30],
            (0..30).map(|i| i % 10).collect::<Vec<_>>()[..]
        );
        assert_eq!(calls, vec![(10, 4), (10, 5), (10, 5)]);
    }

    #[test]
    fn fps_keeps_selection_order_and_the_prefix_property() {
        let points = random_points(500, 1);
        let order = farthest_point_sampling(&points, 64, 7);
        assert_eq!(order[0], 7);
        let mut unique = order.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), 64);
        assert_eq!(&farthest_point_sampling(&points, 16, 7)[..], &order[..16]);
        // Each new point is the farthest from those already chosen.
        for i in 1..order.len() {
            let d = |j: usize| {
                order[..i]
                    .iter()
                    .map(|&s| {
                        let (a, b) = (points[s], points[j]);
                        (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
                    })
                    .fold(f64::INFINITY, f64::min)
            };
            let chosen = d(order[i]);
            assert!((0..points.len()).all(|j| d(j) <= chosen), "step {i}");
        }
    }

    /// numpy's two passes: `d = minimum(d, |p − c|²)`, then the first index of the maximum.
    fn fps_two_pass(points: &[[f64; 3]], k: usize, start: usize) -> Vec<usize> {
        let mut d = vec![f64::INFINITY; points.len()];
        let (mut current, mut order) = (start, Vec::new());
        for _ in 0..k {
            order.push(current);
            let c = points[current];
            for (dv, p) in d.iter_mut().zip(points) {
                let (dx, dy, dz) = (c[0] - p[0], c[1] - p[1], c[2] - p[2]);
                *dv = dv.min(dx * dx + dy * dy + dz * dz);
            }
            let max = d.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            current = d.iter().position(|&v| v == max).unwrap();
        }
        order
    }

    #[test]
    fn fps_takes_the_first_maximum_on_ties_as_numpy_does() {
        // an integer lattice: exact ties at almost every step, in the vector body and in the
        // tail (67 points: not a multiple of the 8 lanes or of the 32-value blocks), with a
        // duplicated point
        let mut lattice: Vec<[f64; 3]> = (0..66)
            .map(|i| [f64::from(i % 4), f64::from((i / 4) % 4), f64::from(i / 16)])
            .collect();
        lattice.push(lattice[5]);
        for start in [0, 5, 66] {
            assert_eq!(
                farthest_point_sampling(&lattice, 40, start),
                fps_two_pass(&lattice, 40, start),
                "start {start}"
            );
        }
        let points = random_points(1003, 4);
        assert_eq!(farthest_point_sampling(&points, 200, 9), fps_two_pass(&points, 200, 9));
    }

    #[test]
    fn grid_nearest_nodes_equal_the_kd_tree() {
        // uniform, a flat sheet (one axis constant), clustered, points outside the nodes' box,
        // nodes among the points, a single node
        let uniform = random_points(3000, 11);
        let flat: Vec<[f64; 3]> =
            random_points(2000, 12).iter().map(|p| [p[0], 1.5, p[2]]).collect();
        let clustered: Vec<[f64; 3]> = random_points(2000, 13)
            .iter()
            .map(|p| if p[0] > 0.0 { p.map(|v| v * 0.01) } else { *p })
            .collect();
        let cases = [
            (uniform.clone(), random_points(97, 14)),
            (flat.clone(), flat.iter().step_by(23).copied().collect()),
            (clustered.clone(), clustered.iter().step_by(17).copied().collect()),
            (uniform.iter().map(|p| p.map(|v| v * 3.0)).collect(), random_points(40, 15)),
            (uniform.clone(), vec![[1.0, 2.0, 3.0]]),
            (vec![[0.5, 0.5, 0.5]; 10], random_points(5, 16)),
        ];
        for (k, (points, nodes)) in cases.iter().enumerate() {
            let grid = nearest_node_indices(points, nodes);
            let tree = nearest_node_indices_kdtree(points, nodes);
            let dist = |p: &[f64; 3], n: u32| {
                let n = nodes[n as usize];
                (0..3).map(|c| (p[c] - n[c]).powi(2)).sum::<f64>()
            };
            for (i, p) in points.iter().enumerate() {
                // the same node, or (a tie) one exactly as near
                assert!(
                    grid[i] == tree[i] || dist(p, grid[i]) == dist(p, tree[i]),
                    "case {k}, point {i}"
                );
            }
        }
    }

    #[test]
    fn grid_nearest_nodes_take_the_first_of_equidistant_nodes() {
        // the origin is equidistant from nodes 1 and 2; node 0 is farther
        let nodes = [[5.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]];
        let points = [[0.0, 0.0, 0.0], [0.0, 0.9, 0.0], [0.0, -0.9, 0.0], [4.0, 0.0, 0.0]];
        assert_eq!(nearest_node_indices(&points, &nodes), vec![1, 1, 2, 0]);
    }

    #[test]
    fn non_finite_points_do_not_panic() {
        let nodes = random_points(20, 17);
        let mut points = random_points(100, 18);
        points[3] = [f64::NAN, 0.0, 0.0];
        let assigned = nearest_node_indices(&points, &nodes);
        assert_eq!(assigned.len(), 100);
        assert!(assigned.iter().all(|&a| a < 20));
        assert!(nearest_node_indices(&[], &nodes).is_empty());
    }

    #[test]
    fn nearest_nodes_match_brute_force() {
        let points = random_points(2000, 2);
        let nodes = random_points(50, 3);
        let assigned = nearest_node_indices(&points, &nodes);
        for (p, &a) in points.iter().zip(&assigned) {
            let dist = |n: &[f64; 3]| (0..3).map(|c| (p[c] - n[c]).powi(2)).sum::<f64>();
            let best = nodes.iter().map(dist).fold(f64::INFINITY, f64::min);
            assert_eq!(dist(&nodes[a as usize]), best);
        }
    }
}
