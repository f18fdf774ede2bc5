//! Small pure tensor functions shared by the modules (one per file).

mod batch_norm;
mod grouping;
mod host_mlp;
mod knn;
mod leaky_relu;
mod logsumexp;
mod pointwise;

pub use batch_norm::batch_norm;
pub use grouping::{
    flat_batch_index, gather_columns, gather_rows, scatter_max_columns, scatter_sum_columns,
};
pub use host_mlp::mlp_gelu_host;
pub use knn::{knn_indices, nearest_indices, square_distance};
pub use leaky_relu::leaky_relu;
pub use logsumexp::logsumexp;
pub use pointwise::pointwise_conv1d;
