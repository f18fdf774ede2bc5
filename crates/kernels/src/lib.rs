//! The speed paths of the CFI2P network, kept apart from its layers.
//!
//! Each op is one function the model calls (`cfi2p_kernels::attention(q, k, v, …)`) and a
//! module holding its **reference composition** (the op's definition in Burn tensor ops, any
//! backend) beside its kernels, with a test that the two agree. Where an op runs is decided
//! here ([`target::Target`]), never in a layer:
//!
//! | op | reference | kernels |
//! |---|---|---|
//! | [`attention()`] | explicit softmax · V (training), Burn's fused op (inference) | host loop (CPU inference); the same with the dropout fused in + backward (flex autodiff) |
//! | [`attention_masked()`] | Q, K, V times their masks, then [`attention()`] | the training kernel on the valid queries and keys alone (flex autodiff) |
//! | [`mlp_gelu()`] | Burn's linears and GELU | fused, chunked host GEMMs (CPU inference); the same with both dropouts + backward (flex autodiff) |
//! | [`mlp_gelu_valid()`] | [`mlp_gelu()`] | the training kernel on the valid tokens alone (flex autodiff) |
//! | [`log_optimal_transport()`] | log-domain Sinkhorn on tensors | exp-domain f64 host loop, log-domain f64 for scores beyond its range (CPU inference); the same keeping its scalings or potentials + backward (flex autodiff) |
//! | [`batch_norm_train()`] | Burn's `batch_norm_train` | host forward + backward (flex autodiff) |
//! | [`conv2d()`] | `Conv2d::forward` | tiled im2col × GEMM forward, input and weight gradient (flex, with and without autodiff) |
//! | [`conv_bn_leaky()`] | kernel-1 `Conv1d`, [`batch_norm_train()`], [`leaky_relu()`] | one op keeping its input and a bit an element, the convolution computed again in the backward (flex autodiff) |
//! | [`conv_relu_conv()`] | two kernel-1 `Conv1d`s, [`relu()`] between | one op keeping its input, the hidden activation computed again in the backward (flex autodiff) |
//! | [`folded_projections()`] | a pointwise `Conv1d`, then two bias-free ones on its output | the two projections folded into the first, the shared output never formed (flex autodiff) |
//! | [`group_softmax_sum()`] | gathers and scatters | fused host op + backward (flex) |
//! | [`neighbour_softmax_sum()`] | softmax · values | fused host op + backward (flex) |
//! | [`pointwise_conv1d()`] | `Conv1d::forward` | a batched matmul (two-GEMM backward) |
//! | [`relu()`] | Burn's `relu` (its autodiff keeps the input) | the same values, the output kept for the backward (flex autodiff) |
//! | [`linear_relu_linear()`] | two `Linear`s, [`relu()`] between | [`conv_relu_conv()`]'s op on tokens (flex autodiff) |
//! | [`leaky_relu()`] | Burn's `leaky_relu` (inference), `x + (1 − a)·relu(−x)` (autodiff) | the composition's values in one host pass, a bit an element kept for a one-pass backward (flex autodiff) |
//!
//! Cargo features: without any, every op is its reference (what `cfi2p-model` builds with on
//! its own); `host` adds the CPU-inference kernels, `flex` the flex training kernels (it
//! implies `host`), `ndarray` lets `host` recognise ndarray devices. The binaries' crate
//! enables them.
//!
//! The fused training kernels draw their dropout masks from a counter-based generator keyed
//! by the row (`dropout`), seeded from the device's generator once per call.
//!
//! `gemm` holds the host kernels' dense products (the `gemm` crate behind one safe wrapper).
//!
//! [`readback`] counts the device → host reads of the model and training path (the host
//! kernels' own reads aside), so the GPU paths' transfers per step are measured, not assumed.
//!
//! Adding a speed path: a folder `src/<op>/` with `mod.rs` (the public function and its
//! dispatch on [`target::Target`]), `reference.rs` (the composition), the kernel (`host.rs`)
//! and, for training, its autodiff op (`backward.rs`), and a test in `mod.rs` that the kernel
//! equals the reference in values and gradients at distinct sizes.

pub mod attention;
pub mod batch_norm;
pub mod conv2d;
pub mod conv_bn_leaky;
pub mod conv_relu_conv;
#[cfg(feature = "host")]
mod dropout;
#[cfg(feature = "flex")]
mod flex;
pub mod folded_projections;
#[cfg(feature = "host")]
mod gemm;
pub mod group_softmax_sum;
pub mod index;
mod leaky_relu;
pub mod linear_relu_linear;
#[cfg(feature = "host")]
mod math;
pub mod mlp;
pub mod neighbour_softmax_sum;
pub mod optimal_transport;
mod pointwise_conv1d;
pub mod readback;
mod relu;
pub mod target;
#[cfg(test)]
mod testing;

pub use attention::{attention, attention_masked};
pub use batch_norm::batch_norm_train;
pub use conv_bn_leaky::conv_bn_leaky;
pub use conv_relu_conv::conv_relu_conv;
pub use conv2d::conv2d;
pub use folded_projections::folded_projections;
pub use group_softmax_sum::group_softmax_sum;
pub use leaky_relu::leaky_relu;
pub use linear_relu_linear::linear_relu_linear;
pub use mlp::{mlp_gelu, mlp_gelu_valid};
pub use neighbour_softmax_sum::neighbour_softmax_sum;
pub use optimal_transport::log_optimal_transport;
pub use pointwise_conv1d::pointwise_conv1d;
pub use relu::relu;
