use burn::prelude::*;

/// Squared distances in the reference's f32 expansion `−2·a·b + |a|² + |b|²`
/// (`pointnet_util.square_distance`); using the same expansion keeps kNN near-ties identical.
///
/// # Shapes
/// - `src`: `[B, N, 3]`
/// - `dst`: `[B, S, 3]`
/// - output: `[B, N, S]`
pub fn square_distance(src: Tensor<3>, dst: Tensor<3>) -> Tensor<3> {
    let dist = src.clone().matmul(dst.clone().swap_dims(1, 2)).mul_scalar(-2.0);
    let dist = dist + src.powi_scalar(2).sum_dim(2); // [B, N, 1]
    dist + dst.powi_scalar(2).sum_dim(2).swap_dims(1, 2) // [B, 1, S]
}

/// The `k` nearest points of every point of `xyz` (itself included), by [`square_distance`].
/// Order within a row is by distance; exact ties may be broken differently from PyTorch's
/// `argsort`.
///
/// # Shapes
/// - `xyz`: `[B, N, 3]`
/// - output: `[B, N, K]`
pub fn knn_indices(xyz: Tensor<3>, k: usize) -> Tensor<3, Int> {
    let [_, n, _] = xyz.dims();
    assert!(k <= n, "knn: k={k} > number of points {n}");
    let dist = square_distance(xyz.clone(), xyz);
    let (_, idx) = dist.neg().topk_with_indices(k, 2);
    idx
}

/// Index of the nearest `targets` point (Euclidean) for every `points` point, as the
/// reference's `topk(norm(node − proxy), 1, largest=False)`.
///
/// The test oracle of the node → proxy map: the model takes that map from its input (the data
/// crate's `sampling::node_to_proxy`, computed once per sample), and the parity and batcher
/// tests check the two agree.
///
/// # Shapes
/// - `points`: `[B, 3, M]`
/// - `targets`: `[B, 3, P]`
/// - output: `[B, M]`
pub fn nearest_indices(points: Tensor<3>, targets: Tensor<3>) -> Tensor<2, Int> {
    let [b, _, m] = points.dims();
    let diff = points.unsqueeze_dim::<4>(3) - targets.unsqueeze_dim::<4>(2); // [B, 3, M, P]
    let dist = diff.powi_scalar(2).sum_dim(1).sqrt(); // [B, 1, M, P]
    dist.argmin(3).reshape([b, m])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_of_points_on_a_line() {
        let device = Device::flex();
        let xyz = Tensor::<3>::from_floats(
            [[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [7.0, 0.0, 0.0]]],
            &device,
        );
        let idx = knn_indices(xyz, 2).into_data().try_to_vec::<i32>().unwrap();
        assert_eq!(idx, vec![0, 1, 1, 0, 2, 1, 3, 2]);
    }

    #[test]
    fn nearest_target_per_point() {
        let device = Device::flex();
        // points (B=1, 3, M=3), targets (1, 3, P=2): x coordinates only.
        let points = Tensor::<3>::from_floats(
            [[[0.0, 4.0, 9.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]],
            &device,
        );
        let targets = Tensor::<3>::from_floats([[[1.0, 8.0], [0.0, 0.0], [0.0, 0.0]]], &device);
        let idx = nearest_indices(points, targets).into_data().try_to_vec::<i32>().unwrap();
        assert_eq!(idx, vec![0, 0, 1]);
    }
}
