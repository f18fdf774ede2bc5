//! Comparisons the kernels' tests share.

use burn::prelude::*;

/// f32 sums of a few thousand terms in a different order than Burn's kernels.
pub const REL_TOL: f32 = 1e-5;

/// `max |a − b| / max |b|`.
pub fn rel_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-12);
    (a - b).abs().max().into_scalar::<f32>() / scale
}
