//! Small tensor functions of the layers that are not speed paths (those are `cfi2p-kernels`'s).

mod batch_norm;
mod knn;

pub use batch_norm::batch_norm;
pub(crate) use batch_norm::{is_training, update_running_statistics};
pub use knn::{knn_indices, nearest_indices, square_distance};
