//! The error type of the datasets crate: one-line messages naming the file
//! and the problem.
use std::path::PathBuf;

/// Everything that can go wrong opening, reading, recording or curating a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The file does not exist.
    #[error("{}: no such file", path.display())]
    NotFound {
        /// The missing file.
        path: PathBuf,
    },
    /// The file is not HDF5 at all.
    #[error("{}: not an HDF5 file (no HDF5 signature)", path.display())]
    NotHdf5 {
        /// The offending file.
        path: PathBuf,
    },
    /// HDF5, but damaged (e.g. truncated) so that it cannot be opened.
    #[error("{}: corrupt or truncated HDF5 file ({detail})", path.display())]
    Corrupt {
        /// The offending file.
        path: PathBuf,
        /// What HDF5 said.
        detail: String,
    },
    /// HDF5, but not a dexbridge dataset.
    #[error("{}: not a dexbridge dataset ({reason})", path.display())]
    Foreign {
        /// The offending file.
        path: PathBuf,
        /// Why it was rejected.
        reason: String,
    },
    /// A dexbridge dataset of another format version.
    #[error("{}: dataset format version {found}, this build reads version {supported}", path.display())]
    Version {
        /// The offending file.
        path: PathBuf,
        /// The version found in the file.
        found: u32,
        /// The version this build reads.
        supported: u32,
    },
    /// The target of a create already exists.
    #[error("{}: already exists (refusing to overwrite)", path.display())]
    Exists {
        /// The existing path.
        path: PathBuf,
    },
    /// No demo of that name.
    #[error("{}: no episode {demo}", path.display())]
    UnknownDemo {
        /// The dataset.
        path: PathBuf,
        /// The demo asked for.
        demo: String,
    },
    /// No such key (dataset) in an episode.
    #[error("{}: episode {demo} has no key {key}", path.display())]
    UnknownKey {
        /// The dataset.
        path: PathBuf,
        /// The demo.
        demo: String,
        /// The key asked for.
        key: String,
    },
    /// No filter key of that name.
    #[error("{}: no filter key mask/{name} (have: {available})", path.display())]
    UnknownMask {
        /// The dataset.
        path: PathBuf,
        /// The filter key asked for.
        name: String,
        /// Comma-separated filter keys present.
        available: String,
    },
    /// An argument or an episode given by the caller is invalid.
    #[error("invalid input: {0}")]
    Invalid(String),
    /// Two datasets cannot be merged.
    #[error("{} and {} are incompatible: {reason}", a.display(), b.display())]
    Incompatible {
        /// The first dataset.
        a: PathBuf,
        /// The dataset that differs.
        b: PathBuf,
        /// The first difference found.
        reason: String,
    },
    /// Another process holds the writer lock.
    #[error("{}: another process is writing this dataset", path.display())]
    Locked {
        /// The dataset.
        path: PathBuf,
    },
    /// A group, dataset or attribute the format requires is absent.
    #[error("{}: {object} is missing", path.display())]
    Missing {
        /// The file.
        path: PathBuf,
        /// What is absent, e.g. `index/success` or `data attribute env_args`.
        object: String,
    },
    /// A dataset or attribute is stored with a type the format does not use there.
    #[error("{}: {object} is not {expected}", path.display())]
    WrongType {
        /// The file.
        path: PathBuf,
        /// The dataset or attribute.
        object: String,
        /// What the format stores there, e.g. `a number`.
        expected: &'static str,
    },
    /// A stored value is outside what the format allows (e.g. a boolean byte of 2).
    #[error("{}: {object} holds {value}, expected {expected}", path.display())]
    BadValue {
        /// The file.
        path: PathBuf,
        /// Where the value is, naming the demo, e.g. `index/success of demo_3`.
        object: String,
        /// The offending value, as text.
        value: String,
        /// What is allowed, e.g. `0 or 1`.
        expected: String,
    },
    /// A string (or link name) read from the file is not valid UTF-8.
    #[error("{}: {object} is not valid UTF-8", path.display())]
    NotUtf8 {
        /// The file.
        path: PathBuf,
        /// Where the string is, e.g. `index/operator of demo_0`.
        object: String,
    },
    /// A declared shape is malformed, larger than the data the file stores, or
    /// larger than [`MAX_ELEMENTS`](crate::MAX_ELEMENTS); refused before any allocation.
    #[error("{}: {object}: shape {shape:?} {problem}", path.display())]
    BadShape {
        /// The file.
        path: PathBuf,
        /// The dataset or attribute.
        object: String,
        /// The declared dimensions.
        shape: Vec<u64>,
        /// What is wrong with it.
        problem: String,
    },
    /// Two row counts that must agree do not (index columns, index and episode data).
    #[error("{}: {object} has {rows} rows, but {counted_by} says {expected}", path.display())]
    RowMismatch {
        /// The file.
        path: PathBuf,
        /// The dataset whose rows were counted.
        object: String,
        /// Its rows.
        rows: u64,
        /// The count it should have.
        expected: u64,
        /// Where that count comes from, e.g. `index attribute count`.
        counted_by: String,
    },
    /// A storage feature this reader refuses (external raw data, virtual datasets).
    #[error("{}: {object}: {what} is not supported", path.display())]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// The dataset.
        object: String,
        /// The feature.
        what: &'static str,
    },
    /// A LeRobotDataset this build cannot import, or cannot export to.
    #[error("{}: {reason}", path.display())]
    LeRobot {
        /// The dataset folder or file.
        path: PathBuf,
        /// What is wrong, naming the feature, file or key.
        reason: String,
    },
    /// A Parquet file could not be written or read.
    #[error("{}: {context}: {}", path.display(), one_line(&source.to_string()))]
    Parquet {
        /// The file.
        path: PathBuf,
        /// What was being done.
        context: String,
        /// The Parquet error.
        source: parquet::errors::ParquetError,
    },
    /// Arrow columns could not be assembled.
    #[error("{}: {context}: {}", path.display(), one_line(&source.to_string()))]
    Arrow {
        /// The file the columns are for.
        path: PathBuf,
        /// What was being done.
        context: String,
        /// The Arrow error.
        source: arrow_schema::ArrowError,
    },
    /// An HDF5 call failed (HDF5's message, which can span lines, on one line).
    #[error("{}: {context}: {}", path.display(), one_line(&source.to_string()))]
    Hdf5 {
        /// The file being accessed.
        path: PathBuf,
        /// What was being done.
        context: String,
        /// The HDF5 error.
        source: hdf5::Error,
    },
    /// A filesystem call failed.
    #[error("{}: {context}: {source}", path.display())]
    Io {
        /// The path being accessed.
        path: PathBuf,
        /// What was being done.
        context: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Attaches a path and context to HDF5 and I/O results.
/// `text` with its lines joined by spaces.
fn one_line(text: &str) -> String {
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    lines.join(" ")
}

pub(crate) trait Ctx<T> {
    /// Wraps the error with the file and a short description.
    fn ctx(self, path: &std::path::Path, context: &str) -> Result<T, DatasetError>;
}

impl<T> Ctx<T> for Result<T, hdf5::Error> {
    fn ctx(self, path: &std::path::Path, context: &str) -> Result<T, DatasetError> {
        self.map_err(|source| DatasetError::Hdf5 {
            path: path.to_path_buf(),
            context: context.to_string(),
            source,
        })
    }
}

impl<T> Ctx<T> for Result<T, std::io::Error> {
    fn ctx(self, path: &std::path::Path, context: &str) -> Result<T, DatasetError> {
        self.map_err(|source| DatasetError::Io {
            path: path.to_path_buf(),
            context: context.to_string(),
            source,
        })
    }
}

impl<T> Ctx<T> for Result<T, parquet::errors::ParquetError> {
    fn ctx(self, path: &std::path::Path, context: &str) -> Result<T, DatasetError> {
        self.map_err(|source| DatasetError::Parquet {
            path: path.to_path_buf(),
            context: context.to_string(),
            source,
        })
    }
}

impl<T> Ctx<T> for Result<T, arrow_schema::ArrowError> {
    fn ctx(self, path: &std::path::Path, context: &str) -> Result<T, DatasetError> {
        self.map_err(|source| DatasetError::Arrow {
            path: path.to_path_buf(),
            context: context.to_string(),
            source,
        })
    }
}
