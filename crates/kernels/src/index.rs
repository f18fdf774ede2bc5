//! Scattered indexing over variable-size groups, built on `select` / `select_assign` (the
//! index_select / index_add pair; full-shape `gather`/`scatter` are much slower on flex,
//! `shared/docs/burn-notes.md` §3). The batch is folded into the row index.
//!
//! These are the primitives the grouped reference compositions are made of; the model's
//! layers use the same ones, so each has one home.

use burn::prelude::*;
use burn::tensor::IndexingUpdateOp;

/// Row indices into a `[B * S, ..]` stack: `idx[b, i] + b * S`, flattened.
///
/// # Shapes
/// - `idx`: `[B, N]`, values in `0..S`
/// - output: `[B * N]`
pub fn flat_batch_index(idx: Tensor<2, Int>, num_source: usize) -> Tensor<1, Int> {
    let [b, n] = idx.dims();
    let offsets = Tensor::<1, Int>::arange(0..b as i64, &idx.device())
        .mul_scalar(num_source as i64)
        .unsqueeze_dim::<2>(1); // [B, 1]
    (idx + offsets).reshape([b * n])
}

/// `out[b, r] = x[b, idx[b, r]]` for row-major token tensors.
///
/// # Shapes
/// - `x`: `[B, S, C]`
/// - `idx`: `[B, R]`
/// - output: `[B, R, C]`
pub fn gather_rows(x: Tensor<3>, idx: Tensor<2, Int>) -> Tensor<3> {
    let [b, s, c] = x.dims();
    let [_, r] = idx.dims();
    let flat = flat_batch_index(idx, s);
    x.reshape([b * s, c]).select(0, flat).reshape([b, r, c])
}

/// `out[b, :, i] = x[b, :, idx[b, i]]` (the reference's `torch.gather` along points).
///
/// # Shapes
/// - `x`: `[B, C, S]`
/// - `idx`: `[B, N]`
/// - output: `[B, C, N]`
pub fn gather_columns(x: Tensor<3>, idx: Tensor<2, Int>) -> Tensor<3> {
    gather_rows(x.swap_dims(1, 2), idx).swap_dims(1, 2)
}

/// Group sums `out[b, :, g] = Σ_{i : idx[b, i] = g} x[b, :, i]` with the number of groups
/// given explicitly (empty groups give 0; the reference's `scatter_sum` infers `max + 1`).
///
/// # Shapes
/// - `x`: `[B, C, N]`
/// - `idx`: `[B, N]`, values in `0..num_groups`
/// - output: `[B, C, G]`
pub fn scatter_sum_columns(x: Tensor<3>, idx: Tensor<2, Int>, num_groups: usize) -> Tensor<3> {
    scatter_columns(x, idx, num_groups, IndexingUpdateOp::Add, 0.0)
}

/// Group maxima (as `torch_scatter.scatter_max`'s values; empty groups give `-inf`, which no
/// member ever reads back). Not differentiable: use it on detached values (a softmax shift).
///
/// # Shapes
/// - `x`: `[B, C, N]`
/// - `idx`: `[B, N]`, values in `0..num_groups`
/// - output: `[B, C, G]`
pub fn scatter_max_columns(x: Tensor<3>, idx: Tensor<2, Int>, num_groups: usize) -> Tensor<3> {
    scatter_columns(x, idx, num_groups, IndexingUpdateOp::Max, f64::NEG_INFINITY)
}

fn scatter_columns(
    x: Tensor<3>,
    idx: Tensor<2, Int>,
    num_groups: usize,
    op: IndexingUpdateOp,
    init: f64,
) -> Tensor<3> {
    let [b, c, n] = x.dims();
    let device = x.device();
    let flat = flat_batch_index(idx, num_groups);
    let rows = x.swap_dims(1, 2).reshape([b * n, c]); // [B*N, C]
    Tensor::<2>::full([b * num_groups, c], init, &device)
        .select_assign(0, flat, rows, op)
        .reshape([b, num_groups, c])
        .swap_dims(1, 2) // [B, C, G]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ints(v: [[i64; 4]; 2], device: &Device) -> Tensor<2, Int> {
        Tensor::<2, Int>::from_ints(v, device)
    }

    #[test]
    fn gather_and_scatter_agree_with_loops() {
        let device = Device::flex();
        let [b, c, n, g] = [2, 3, 4, 3];
        let x = Tensor::<3>::random([b, c, n], burn::tensor::Distribution::Default, &device);
        let idx_v = [[0, 2, 2, 1], [1, 1, 0, 2]];
        let idx = ints(idx_v, &device);
        let xs = x.to_data().try_to_vec::<f32>().unwrap();
        let at = |bb: usize, cc: usize, i: usize| xs[(bb * c + cc) * n + i];

        let sum = scatter_sum_columns(x.clone(), idx.clone(), g);
        let max = scatter_max_columns(x.clone(), idx.clone(), g);
        assert_eq!(sum.dims(), [b, c, g]);
        let sum = sum.into_data().try_to_vec::<f32>().unwrap();
        let max = max.into_data().try_to_vec::<f32>().unwrap();
        for bb in 0..b {
            for cc in 0..c {
                for gg in 0..g {
                    let members: Vec<f32> = (0..n)
                        .filter(|&i| idx_v[bb][i] as usize == gg)
                        .map(|i| at(bb, cc, i))
                        .collect();
                    let s: f32 = members.iter().sum();
                    let m = members.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    assert!((sum[(bb * c + cc) * g + gg] - s).abs() < 1e-6);
                    assert_eq!(max[(bb * c + cc) * g + gg], m);
                }
            }
        }

        let back = gather_columns(x.clone(), idx);
        assert_eq!(back.dims(), [b, c, n]);
        let back = back.into_data().try_to_vec::<f32>().unwrap();
        for bb in 0..b {
            for cc in 0..c {
                for i in 0..n {
                    assert_eq!(back[(bb * c + cc) * n + i], at(bb, cc, idx_v[bb][i] as usize));
                }
            }
        }
    }

    #[test]
    fn empty_groups_sum_to_zero() {
        let device = Device::flex();
        let x = Tensor::<3>::ones([1, 2, 4], &device);
        let idx = Tensor::<2, Int>::from_ints([[0, 0, 3, 3]], &device);
        let sum = scatter_sum_columns(x, idx, 5).into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(sum, vec![2.0, 0.0, 0.0, 2.0, 0.0, 2.0, 0.0, 0.0, 2.0, 0.0]);
    }
}
