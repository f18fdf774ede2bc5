#![warn(missing_docs)]
//! The CFI2P network (spec §2 of `shared/docs/reference-spec.md`) in Burn.
//!
//! Port of the authors' released architecture, `y2w-oc/QA-CFI2P` at commit `736a053`
//! ("Quantity-Aware Coarse-to-Fine Correspondence for Image-to-Point Cloud Registration").
//!
//! # Layout conventions
//!
//! Tensors keep the reference's PyTorch layouts: point features `[B, C, N]`, images and feature
//! maps `[B, C, H, W]`, token sequences `[B, L, C]`.
//!
//! # Dimension glossary
//!
//! `B` batch; `H, W` image or feature-map size; `N` points; `M` nodes (first-level FPS); `P`
//! proxies (`num_proxy`); `I` pixel proxies (patches); `K` neighbours / members; `L` fine
//! candidates; `C` channels; `D` model width; `S` key / value sequence length.
//!
//! # Weights
//!
//! Rust field names are the PyTorch attribute names, so an official `state_dict` loads through
//! the small key map documented in [`weights`].

pub mod backend;
pub mod checkpoint;
pub mod coarse;
pub mod fine;
pub mod image;
pub mod ops;
pub mod point;
pub mod trace;
pub mod transformer;
pub mod weights;

pub use backend::{Backend, DeviceSpec};
pub use coarse::{CoarseI2P, CoarseI2PConfig, CoarseOutput};
pub use trace::{Tape, Traced};
pub use weights::{LoadReport, StateDict, WeightError};
