//! Host-side candidate selection, point resampling and top-k patch selection (spec §2.6 f–h,
//! the paper's §3.5 "Coarse-to-Fine Sampling"). These are small integer computations
//! (≤ 40960 points, 80 × 256 scores); they run on the CPU and are replayable: given point
//! indices and patch indices replace the draws.

/// Points of each proxy set, in stable order (points of a set in increasing original index,
/// the order the fixtures record; `torch.sort` on CUDA behaves so in practice, README §2).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointSets {
    /// Point indices sorted by set id (stable).
    pub sorted: Vec<usize>,
    /// Points per set, `cnt_j`.
    pub counts: Vec<usize>,
    /// Exclusive cumulative sum of `counts`.
    pub offsets: Vec<usize>,
}

impl PointSets {
    /// Groups the points by `pt2ptproxy = node2proxy[pt2node]`.
    pub fn new(pt2node: &[i64], node2proxy: &[i64], num_proxy: usize) -> Self {
        let set_of: Vec<usize> =
            pt2node.iter().map(|&nd| node2proxy[nd as usize] as usize).collect();
        let mut counts = vec![0usize; num_proxy];
        for &s in &set_of {
            counts[s] += 1;
        }
        let mut offsets = vec![0usize; num_proxy];
        for j in 1..num_proxy {
            offsets[j] = offsets[j - 1] + counts[j - 1];
        }
        let mut sorted = vec![0usize; set_of.len()];
        let mut fill = offsets.clone();
        for (i, &s) in set_of.iter().enumerate() {
            sorted[fill[s]] = i;
            fill[s] += 1;
        }
        Self { sorted, counts, offsets }
    }

    /// The `n` samples of set `j`: sample `s` is the point at sorted position
    /// `offset_j + (s mod cnt_j)`, valid iff `s < cnt_j` (an empty set gives `n` invalid
    /// samples pointing at point 0).
    pub fn sample(&self, j: usize, n: usize) -> (Vec<i64>, Vec<bool>) {
        let cnt = self.counts[j];
        (0..n)
            .map(|s| {
                if cnt == 0 {
                    (0, false)
                } else {
                    (self.sorted[self.offsets[j] + s % cnt] as i64, s < cnt)
                }
            })
            .unzip()
    }
}

/// Indices of the `k` largest of `values` (descending; ties keep the lower index first) and
/// their values.
pub fn topk_desc(values: &[f32], k: usize) -> Vec<(usize, f32)> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[b].partial_cmp(&values[a]).unwrap_or(std::cmp::Ordering::Equal));
    order.into_iter().take(k).map(|i| (i, values[i])).collect()
}

/// A small deterministic generator (SplitMix64) for the random patch fills.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// Pixel coordinates `(x, y)` of the `k·p²` pixels of the selected patches, in the
/// reference's order `r = k·p² + dy·p + dx`.
pub fn patch_pixels(patches: &[i64], patch_size: usize, patches_per_row: usize) -> Vec<(i64, i64)> {
    let p = patch_size as i64;
    let wp = patches_per_row as i64;
    let mut out = Vec::with_capacity(patches.len() * patch_size * patch_size);
    for &t in patches {
        for dy in 0..p {
            for dx in 0..p {
                out.push((p * (t % wp) + dx, p * (t / wp) + dy));
            }
        }
    }
    out
}

/// Step (f): the candidate sets `j` with `Σ_i S_ij > 0`, in `torch.where` order (batch-major,
/// then set), as (batch, set) index pairs.
///
/// # Shapes
/// - `select`: `[B, I, P]` row-major; outputs `[L]` each
pub fn choose_candidates(select: &[f32], [b, ni, np]: [usize; 3]) -> (Vec<usize>, Vec<usize>) {
    let (mut b_idx, mut n_idx) = (Vec::new(), Vec::new());
    for bb in 0..b {
        for j in 0..np {
            let col: f32 = (0..ni).map(|i| select[(bb * ni + i) * np + j]).sum();
            if col > 0.0 {
                b_idx.push(bb);
                n_idx.push(j);
            }
        }
    }
    (b_idx, n_idx)
}

/// Step (g): `n` points of every candidate set and the point mask `M^P` ([`PointSets::sample`]).
///
/// # Shapes
/// - `sets`: one per sample; `b_idx`, `n_idx`: `[L]`; outputs `[L·n]` each
pub fn resample_points(
    sets: &[PointSets],
    b_idx: &[usize],
    n_idx: &[usize],
    n: usize,
) -> (Vec<i64>, Vec<bool>) {
    let mut pt_idx = Vec::with_capacity(b_idx.len() * n);
    let mut pt_mask = Vec::with_capacity(b_idx.len() * n);
    for (&bb, &j) in b_idx.iter().zip(n_idx) {
        let (idx, mask) = sets[bb].sample(j, n);
        pt_idx.extend(idx);
        pt_mask.extend(mask);
    }
    (pt_idx, pt_mask)
}

/// Step (h): the `k` patches ranking highest in each candidate's column of `rank`, and whether
/// each is valid (a positive rank: the pixel mask `M^I`); an invalid slot gets a random patch
/// from `rng`, as the reference fills it.
///
/// # Shapes
/// - `rank`: `[B, I, P]` row-major; `b_idx`, `n_idx`: `[L]`; outputs `[L·k]` each
pub fn choose_patches(
    rank: &[f32],
    [ni, np]: [usize; 2],
    b_idx: &[usize],
    n_idx: &[usize],
    k: usize,
    rng: &mut SplitMix64,
) -> (Vec<i64>, Vec<bool>) {
    let mut top_patches = Vec::with_capacity(b_idx.len() * k);
    let mut patch_valid = Vec::with_capacity(b_idx.len() * k);
    for (&bb, &j) in b_idx.iter().zip(n_idx) {
        let col: Vec<f32> = (0..ni).map(|i| rank[(bb * ni + i) * np + j]).collect();
        for (t, v) in topk_desc(&col, k) {
            let valid = v > 0.0;
            patch_valid.push(valid);
            top_patches.push(if valid { t as i64 } else { rng.below(ni) as i64 });
        }
    }
    (top_patches, patch_valid)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sets_are_stable_and_cyclic() {
        // 7 points, 3 nodes, node → proxy [1, 0, 1]
        let pt2node = [0, 1, 2, 0, 1, 1, 2];
        let node2proxy = [1, 0, 1];
        let sets = PointSets::new(&pt2node, &node2proxy, 3);
        assert_eq!(sets.counts, vec![3, 4, 0]);
        assert_eq!(sets.offsets, vec![0, 3, 7]);
        // set 0 = points with node 1: 1, 4, 5; set 1 = nodes 0 or 2: 0, 2, 3, 6
        assert_eq!(sets.sorted, vec![1, 4, 5, 0, 2, 3, 6]);
        let (idx, mask) = sets.sample(0, 5);
        assert_eq!(idx, vec![1, 4, 5, 1, 4]);
        assert_eq!(mask, vec![true, true, true, false, false]);
        let (idx, mask) = sets.sample(1, 2);
        assert_eq!(idx, vec![0, 2]);
        assert_eq!(mask, vec![true, true]);
        let (_, mask) = sets.sample(2, 2);
        assert_eq!(mask, vec![false, false]);
    }

    #[test]
    fn candidates_points_and_patches() {
        // B = 2, I = 3, P = 2; sample 0: set 1 has mass; sample 1: both sets
        let s = [0.0, 0.2, 0.0, 0.3, 0.0, 0.0, 0.5, 0.1, 0.0, 0.0, 0.0, 0.4];
        let (b_idx, n_idx) = choose_candidates(&s, [2, 3, 2]);
        assert_eq!((b_idx.clone(), n_idx.clone()), (vec![0, 1, 1], vec![1, 0, 1]));
        // each candidate's patches by its column: (0, 1) → patches 1, 0 (0.3, 0.2); (1, 0) →
        // patch 0, then an invalid slot with a random fill; (1, 1) → patches 2, 0
        let mut rng = SplitMix64(3);
        let (top, valid) = choose_patches(&s, [3, 2], &b_idx, &n_idx, 2, &mut rng);
        assert_eq!(&top[..2], &[1, 0]);
        assert_eq!(valid, vec![true, true, true, false, true, true]);
        assert_eq!(top[2], 0);
        assert!(top[3] < 3, "a random fill stays on the grid");
        assert_eq!(&top[4..], &[2, 0]);
        // points: sample 0's set 1 and sample 1's sets 0 and 1
        let sets = [PointSets::new(&[0, 1], &[0, 1], 2), PointSets::new(&[1, 0, 1], &[0, 1], 2)];
        let (idx, mask) = resample_points(&sets, &b_idx, &n_idx, 2);
        assert_eq!(idx, vec![1, 1, 1, 1, 0, 2]);
        assert_eq!(mask, vec![true, false, true, false, true, true]);
    }

    #[test]
    fn topk_and_pixels() {
        assert_eq!(topk_desc(&[0.1, 0.5, 0.5, 0.2], 3), vec![(1, 0.5), (2, 0.5), (3, 0.2)]);
        // patch 17 of a 16-wide grid, p = 2: x = 2·1 + dx, y = 2·1 + dy
        assert_eq!(patch_pixels(&[17], 2, 16), vec![(2, 2), (3, 2), (2, 3), (3, 3)]);
        let mut rng = SplitMix64(7);
        assert!((0..100).all(|_| rng.below(80) < 80));
    }
}
