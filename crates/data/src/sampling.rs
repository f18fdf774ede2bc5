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
        current = distances.iter().position(|&d| d == max).unwrap_or(0);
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

/// The index of the nearest node of every point (1-NN, squared Euclidean), as the reference's
/// `cKDTree(node).query(pc, k=1)`: the point-to-node grouping of the paper's Eq. 6.
///
/// # Shapes
/// - `points`: `[N, 3]`, `nodes`: `[M, 3]` (same frame), result `[N]` with values `< M`.
///
/// # Panics
/// With no nodes (a caller bug: the processing always has `M ≥ 1`).
pub fn nearest_node_indices(points: &[[f64; 3]], nodes: &[[f64; 3]]) -> Vec<u32> {
    assert!(!nodes.is_empty(), "nearest node among zero nodes");
    // An immutable tree only fails to build beyond u32::MAX items.
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(nodes).expect("node tree");
    points
        .iter()
        .map(|p| tree.query(p).nearest_one::<SquaredEuclidean<f64>>().execute().item as u32)
        .collect()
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
