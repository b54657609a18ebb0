//! What can go wrong in the trainers: [`TrainError`], the [`Result`] alias
//! every module of `train` returns, and `io_err`, which ties an I/O error
//! to its file.

use std::path::PathBuf;

/// What can go wrong while training or evaluating.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A tensor operation failed.
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    /// The simulator refused something.
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    /// The dataset could not be read.
    #[error(transparent)]
    Dataset(#[from] dexbridge_datasets::DatasetError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A JSON or TOML document was malformed.
    #[error("{path}: {detail}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        detail: String,
    },
    /// The data has no usable samples.
    #[error("empty dataset: {0}")]
    Empty(String),
    /// Sizes that must agree do not.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// A setting outside its valid range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A checkpoint is missing, incomplete or does not fit.
    #[error("checkpoint {path}: {detail}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What was wrong.
        detail: String,
    },
    /// Training produced non-finite values.
    #[error("training diverged: {0}")]
    Diverged(String),
}

/// Result alias of the trainers.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;

/// Wraps an I/O error with its path.
pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> TrainError {
    let path = path.into();
    move |source| TrainError::Io { path, source }
}
