//! The definition: a scattered softmax over each group's members (per channel), then the
//! softmax-weighted sum per group, out of gathers and scatters.

use burn::prelude::*;

use crate::index::{gather_columns, scatter_max_columns, scatter_sum_columns};

/// [`super::group_softmax_sum`] out of gathers and scatters (any backend). The shift by the group max
/// is detached: softmax is shift invariant.
///
/// # Shapes
/// As [`super::group_softmax_sum`].
pub fn group_softmax_sum(
    attn: Tensor<3>,
    values: Tensor<3>,
    idx: Tensor<2, Int>,
    num_groups: usize,
) -> Tensor<3> {
    let group_max = scatter_max_columns(attn.clone().detach(), idx.clone(), num_groups);
    let attn = (attn - gather_columns(group_max, idx.clone())).exp();
    let group_sum = scatter_sum_columns(attn.clone(), idx.clone(), num_groups);
    let attn = attn / gather_columns(group_sum, idx.clone());
    scatter_sum_columns(attn * values, idx, num_groups)
}
