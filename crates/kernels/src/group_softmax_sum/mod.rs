//! The attentive aggregation's vector attention: a softmax over each group's members (per
//! channel) and the softmax-weighted sum of the values per group.
//!
//! - [`reference`]: gathers of the group max and sum, exp, divisions and scatter-adds (~10
//!   full-size tensor ops and their backward passes);
//! - `host` + `backward` (flex, with and without autodiff): two passes forward, one backward.

#[cfg(feature = "flex")]
mod backward;
#[cfg(feature = "flex")]
mod host;
pub mod reference;

use burn::prelude::*;

/// `res[b, c, g] = Σ_{n: idx[b, n] = g} softmax(attn[b, c, members of g])_n · values[b, c, n]`;
/// empty groups give 0.
///
/// # Shapes
/// - `attn`, `values`: `[B, C, N]`
/// - `idx`: `[B, N]`, entries in `0..num_groups`
/// - output: `[B, C, num_groups]`
pub fn group_softmax_sum(
    attn: Tensor<3>,
    values: Tensor<3>,
    idx: Tensor<2, Int>,
    num_groups: usize,
) -> Tensor<3> {
    #[cfg(feature = "flex")]
    if let Some(res) = host::group_softmax_sum(&attn, &values, &idx, num_groups) {
        return res;
    }
    reference::group_softmax_sum(attn, values, idx, num_groups)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    #[test]
    fn host_matches_the_reference_with_and_without_autodiff() {
        let [b, c, n, g] = [2, 3, 37, 6];
        // group 5 of sample 0 and group 0 of sample 1 stay empty
        let idx: Vec<i64> = (0..b * n)
            .map(|k| if k < n { (k * 7 % 5) as i64 } else { 1 + (k * 3 % 5) as i64 })
            .collect();
        for device in [Device::flex().autodiff(), Device::flex()] {
            let idx = Tensor::<2, Int>::from_data(TensorData::new(idx.clone(), [b, n]), &device);
            let a = Tensor::<3>::random([b, c, n], Distribution::Normal(0.0, 4.0), &device);
            let u = Tensor::<3>::random([b, c, n], Distribution::Default, &device);
            let (a, u) =
                if device.is_autodiff() { (a.require_grad(), u.require_grad()) } else { (a, u) };
            let ours = host::group_softmax_sum(&a, &u, &idx, g).expect("flex path");
            let dispatched = group_softmax_sum(a.clone(), u.clone(), idx.clone(), g);
            let reference = reference::group_softmax_sum(a.clone(), u.clone(), idx.clone(), g);
            assert!(rel_diff(dispatched, reference.clone()) < REL_TOL);
            assert_eq!(ours.dims(), [b, c, g]);
            assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL);
            let empty = ours.clone().slice([0..1, 0..c, 5..6]).abs().max().into_scalar::<f32>();
            assert_eq!(empty, 0.0, "an empty group sums to 0");
            if device.is_autodiff() {
                let w = Tensor::<3>::random([b, c, g], Distribution::Default, &device);
                let g_ours = (ours * w.clone()).sum().backward();
                let g_ref = (reference * w).sum().backward();
                assert!(rel_diff(a.grad(&g_ours).unwrap(), a.grad(&g_ref).unwrap()) < REL_TOL);
                assert!(rel_diff(u.grad(&g_ours).unwrap(), u.grad(&g_ref).unwrap()) < REL_TOL);
            }
        }
    }

    #[test]
    fn a_nan_logit_poisons_its_group_as_in_the_composition() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let a = Tensor::<3>::from_floats([[[0.0, f32::NAN, 1.0, 2.0]]], &device);
            let u = Tensor::<3>::ones([1, 1, 4], &device);
            let idx = Tensor::<2, Int>::from_ints([[0, 0, 1, 1]], &device);
            let res = host::group_softmax_sum(&a, &u, &idx, 2).expect("flex path");
            let v = res.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
            assert!(v[0].is_nan(), "group 0 holds the NaN: {v:?}");
            assert!((v[1] - 1.0).abs() < 1e-6, "group 1 is a proper average of ones: {v:?}");
        }
    }
}
