//! Small pure tensor functions shared by the modules (one per file).

mod batch_norm;
mod conv2d;
#[cfg(feature = "flex")]
pub mod flex_autodiff;
mod grouping;
mod host_attention;
mod host_mlp;
mod knn;
mod leaky_relu;
mod logsumexp;
mod pointwise;

pub use batch_norm::batch_norm;
pub use conv2d::conv2d;
pub use grouping::{
    flat_batch_index, gather_columns, gather_rows, group_softmax_sum, group_softmax_sum_composed,
    neighbour_softmax_sum, scatter_max_columns, scatter_sum_columns,
};
pub use host_attention::attention_host;
pub use host_mlp::mlp_gelu_host;
pub use knn::{knn_indices, nearest_indices, square_distance};
pub use leaky_relu::leaky_relu;
pub use logsumexp::logsumexp;
pub use pointwise::pointwise_conv1d;
