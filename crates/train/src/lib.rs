//! Training, evaluation, export and registration for CFI2P (spec §4, §5 of
//! `shared/docs/reference-spec.md`; reference `y2w-oc/QA-CFI2P` at `736a053`, `Train_coarse.py`,
//! `Train_fine.py`, `Test.py`).
//!
//! - [`config`]: the experiment TOML (every table rejects unknown keys).
//! - [`batch`]: the Burn batcher (samples → model inputs + coarse targets on the CPU).
//! - [`source`]: dataset splits with the synthetic-frame cache.
//! - [`stage`]: the coarse and fine losses of a batch.
//! - [`trainer`]: our own loop, checkpoints ([`checkpoint`]) and exact resume; [`finite`]
//!   names what made a skipped step non-finite.
//! - [`parallel`]: data-parallel training over a device list (Burn's `all_reduce`).
//! - [`eval`]: the test protocol and the paper's tables.
//! - [`register`]: one image + one cloud → pose and overlay.
//! - [`report`]: progress bars / log lines, `metrics.jsonl`, loss curves.

pub mod baselines;
pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod eval;
pub mod export;
pub mod finite;
pub mod parallel;
pub mod register;
pub mod report;
pub mod source;
pub mod stage;
pub mod trainer;

pub use config::ExperimentConfig;
pub use error::{Result, TrainError};
