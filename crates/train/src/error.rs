//! Errors of the training library; every message names the file or sample concerned.

use std::path::PathBuf;

/// What can go wrong while training, evaluating or handling checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A config file is unreadable or invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The dataset failed (missing file, bad sample, ragged batch).
    #[error("data: {0}")]
    Data(#[from] cfi2p_data::DataError),
    /// The targets or losses could not be computed.
    #[error("supervision: {0}")]
    Supervision(#[from] cfi2p_supervision::SupervisionError),
    /// The targets of one sample could not be computed.
    #[error("supervision of sample {sample}: {source}")]
    SampleSupervision {
        /// The sample's id.
        sample: String,
        /// The cause.
        source: cfi2p_supervision::SupervisionError,
    },
    /// A batch the model cannot take (fewer nodes than proxies, inconsistent maps).
    #[error("batch: {0}")]
    Batch(String),
    /// A metric or pose summary could not be computed.
    #[error("metrics: {0}")]
    Geometry(#[from] cfi2p_geometry::GeometryError),
    /// The compute backend is unavailable.
    #[error("backend: {0}")]
    Backend(#[from] cfi2p_model::backend::BackendError),
    /// A checkpoint is missing, incomplete or of another architecture.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A file could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// `[train] max_nonfinite_in_a_row` steps in a row were non-finite and skipped.
    #[error(
        "{count} non-finite {stage} steps in a row, the last at step {step} ({what}); stopped \
         with the last good checkpoint kept: {checkpoint}"
    )]
    NonFinite {
        /// `coarse` or `fine`.
        stage: &'static str,
        /// How many in a row.
        count: usize,
        /// The global step of the last one.
        step: usize,
        /// What went non-finite in it, and in which samples.
        what: String,
        /// The stage's last checkpoint pointer.
        checkpoint: PathBuf,
    },
    /// Anything else, with its explanation.
    #[error("{0}")]
    Other(String),
}

impl TrainError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }

    /// A checkpoint error on `path`.
    pub fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Checkpoint { path: path.into(), message: message.into() }
    }
}

/// The library's result type.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
