//! The kNN point transformer's vector attention: a softmax over the K neighbours per channel
//! and the softmax-weighted sum of the values.
//!
//! - [`reference`]: `(softmax(attn, 2) · values).sum_dim(2)`;
//! - `host` + `backward` (flex, with and without autodiff): one pass forward, one backward.

#[cfg(feature = "flex")]
mod backward;
#[cfg(feature = "flex")]
mod host;
pub mod reference;

use burn::prelude::*;

/// `res[b, n, c] = Σ_k softmax_k(attn[b, n, ·, c])_k · values[b, n, k, c]`.
///
/// # Shapes
/// - `attn`, `values`: `[B, N, K, C]`
/// - output: `[B, N, C]`
pub fn neighbour_softmax_sum(attn: Tensor<4>, values: Tensor<4>) -> Tensor<3> {
    #[cfg(feature = "flex")]
    if let Some(res) = host::neighbour_softmax_sum(&attn, &values) {
        return res;
    }
    reference::neighbour_softmax_sum(attn, values)
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use burn::tensor::Distribution;

    use super::*;
    use crate::testing::{REL_TOL, rel_diff};

    #[test]
    fn host_matches_the_reference_with_and_without_autodiff() {
        let [b, n, k, c] = [2, 5, 3, 7];
        for device in [Device::flex().autodiff(), Device::flex()] {
            let a = Tensor::<4>::random([b, n, k, c], Distribution::Normal(0.0, 4.0), &device);
            let u = Tensor::<4>::random([b, n, k, c], Distribution::Default, &device);
            let (a, u) =
                if device.is_autodiff() { (a.require_grad(), u.require_grad()) } else { (a, u) };
            let ours = host::neighbour_softmax_sum(&a, &u).expect("flex path");
            let reference = reference::neighbour_softmax_sum(a.clone(), u.clone());
            assert!(
                rel_diff(neighbour_softmax_sum(a.clone(), u.clone()), reference.clone()) < REL_TOL
            );
            assert_eq!(ours.dims(), [b, n, c]);
            assert!(rel_diff(ours.clone(), reference.clone()) < REL_TOL);
            if device.is_autodiff() {
                let w = Tensor::<3>::random([b, n, c], Distribution::Default, &device);
                let g_ours = (ours * w.clone()).sum().backward();
                let g_ref = (reference * w).sum().backward();
                assert!(rel_diff(a.grad(&g_ours).unwrap(), a.grad(&g_ref).unwrap()) < REL_TOL);
                assert!(rel_diff(u.grad(&g_ours).unwrap(), u.grad(&g_ref).unwrap()) < REL_TOL);
            }
        }
    }
}
