//! The crate's error type: every bad-input case names the file (or the draw) and the problem.

use std::path::PathBuf;

/// Errors of the data crate.
///
/// Bad input is always one of these, never a panic and never a silent skip.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A synthetic-scene config value out of its range.
    #[error(transparent)]
    Synthetic(#[from] crate::synthetic::SyntheticError),
    /// A file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A `.npy` file is malformed, truncated or of an unexpected dtype or shape.
    #[error("bad npy file {path}: {reason}")]
    Npy { path: PathBuf, reason: String },
    /// A calibration file lacks a required key (`P0`…`P3`, `Tr`).
    #[error("calibration file {path} has no `{key}` line")]
    MissingCalibKey { path: PathBuf, key: String },
    /// A calibration line cannot be parsed.
    #[error("calibration file {path}, line {line}: {reason}")]
    Calib { path: PathBuf, line: usize, reason: String },
    /// A pose file line cannot be parsed.
    #[error("pose file {path}, line {line}: {reason}")]
    Poses { path: PathBuf, line: usize, reason: String },
    /// A Velodyne `.bin` whose size is not a whole number of records.
    #[error("{what} {path} is {len} bytes, not a multiple of {record} (truncated?)")]
    OddSizedScan { path: PathBuf, what: &'static str, len: u64, record: usize },
    /// A point with a NaN or infinite coordinate.
    #[error("{path}: point {index} is not finite ({value:?})")]
    NonFinitePoint { path: PathBuf, index: usize, value: [f32; 3] },
    /// A finite point further out than any sensor sees (typically a float64 file read as
    /// float32, which gives finite values up to ~1e19).
    #[error(
        "{path}: point {index} at {value:?} is beyond ±{limit_m} m on an axis (float64 data read as float32?)"
    )]
    PointOutOfRange { path: PathBuf, index: usize, value: [f32; 3], limit_m: f32 },
    /// An image whose size contradicts its calibration.
    #[error(
        "image {path} is {width}×{height}: with its calibration the principal point lands at ({cx:.1}, {cy:.1}) of the {crop_width}×{crop_height} crop, outside it (does the image size match the calibration?)"
    )]
    ImageCalibrationMismatch {
        path: PathBuf,
        width: usize,
        height: usize,
        cx: f32,
        cy: f32,
        crop_width: usize,
        crop_height: usize,
    },
    /// A cloud with too few points for the processing step that needs them.
    #[error("{path}: {what}")]
    TooFewPoints { path: PathBuf, what: String },
    /// An image that cannot be decoded.
    #[error("cannot decode image {path}: {source}")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// An image whose header claims more pixels than the file can hold, or more than the
    /// loader accepts: rejected before the decoder allocates for it.
    #[error("image {path}: {reason}")]
    ImageTooLarge { path: PathBuf, reason: String },
    /// An image that is smaller than the crop (after resizing).
    #[error(
        "image {path} is {width}×{height} after resizing, smaller than the {crop_width}×{crop_height} crop"
    )]
    ImageTooSmall {
        path: PathBuf,
        width: usize,
        height: usize,
        crop_width: usize,
        crop_height: usize,
    },
    /// An expected file of a dataset layout is absent.
    #[error("missing {what}: {path}")]
    MissingFile { path: PathBuf, what: String },
    /// A dataset table (nuScenes JSON) that cannot be parsed or whose links do not resolve.
    #[error("bad table {path}: {reason}")]
    Table { path: PathBuf, reason: String },
    /// An injected (recorded) random draw does not fit the request made of it.
    #[error("recorded draw `{draw}`: {reason}")]
    RecordedDraw { draw: &'static str, reason: String },
    /// A sample that fails a configured quality rule (e.g. too few in-picture points).
    #[error("sample {sample} rejected: {reason}")]
    Rejected { sample: String, reason: String },
    /// An invalid configuration value.
    #[error("invalid configuration: {0}")]
    Config(String),
}

impl DataError {
    /// A short name of the kind of problem, for counting skipped samples.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Io { .. } => "unreadable file",
            Self::Npy { .. } => "bad npy file",
            Self::MissingCalibKey { .. } | Self::Calib { .. } => "bad calibration",
            Self::Poses { .. } => "bad pose file",
            Self::OddSizedScan { .. } => "truncated scan",
            Self::NonFinitePoint { .. } => "non-finite point",
            Self::PointOutOfRange { .. } => "point out of range",
            Self::ImageCalibrationMismatch { .. } => "image size contradicts the calibration",
            Self::TooFewPoints { .. } => "too few points",
            Self::Image { .. } | Self::ImageTooLarge { .. } => "undecodable image",
            Self::ImageTooSmall { .. } => "image smaller than the crop",
            Self::MissingFile { .. } => "missing file",
            Self::Table { .. } => "bad table",
            Self::Rejected { .. } => "rejected by a quality rule",
            Self::RecordedDraw { .. } => "bad recorded draw",
            Self::Config(_) | Self::Synthetic(_) => "configuration",
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }

    pub(crate) fn npy(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Npy { path: path.into(), reason: reason.into() }
    }
}
