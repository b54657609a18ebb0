//! Episode datasets for dexbridge: a robomimic-compatible HDF5 schema, a
//! crash-safe recorder, a streaming reader and curation (filter keys,
//! splits, merge, tags, pack) and LeRobotDataset v3.0 export and import.
//!
//! # Layout on disk
//!
//! A recording `DATA.h5` is a small *manifest* beside a sidecar folder
//! `DATA.h5.d/` holding one HDF5 file per episode (`demo_<N>.h5`, the
//! episode in its root group `/demo`). The manifest holds what robomimic
//! reads at the top level (`data` attrs `total` and `env_args`, `mask/*`),
//! an index table (`index/*`: per-demo length, success, source, tags, ...)
//! so that `info` and the TUI never open thousands of files, and
//! `data/demo_<N>` as HDF5 *external links* to `DATA.h5.d/demo_<N>.h5:/demo`.
//! h5py (and hence robomimic) follows the links transparently:
//! `f["data/demo_0/actions"]` and `f["data/demo_0"].attrs["num_samples"]`
//! work unchanged. `dexbridge dataset pack` copies everything into one
//! self-contained file with the same layout but real groups.
//!
//! # Crash safety
//!
//! No HDF5 file is ever modified in place. Every write goes to a temporary
//! name in the same folder, is fsynced, then atomically renamed over its
//! destination, and the folder is fsynced. An episode is committed in two
//! steps: (1) its episode file is renamed into the sidecar folder, (2) a new
//! manifest listing it is renamed over `DATA.h5`. A `kill -9` at any moment
//! leaves either the old or the new manifest, both complete; a crash between
//! (1) and (2) leaves a complete but unlisted episode file, which the next
//! writer ([`Recorder::open`] or any curation command) adopts, and stray
//! temporary files are removed. Readers keep the manifest they opened (the
//! old inode stays valid after a rename), so a file being recorded can be
//! read at the same time. Writers serialise each commit on an advisory lock
//! file `DATA.h5.d/.lock` (released by the kernel when a writer dies) and
//! re-read the manifest under it, so edits from other writers are kept.
//!
//! Tags are authoritative in the manifest index and mirrored into the
//! episode file's attributes by an atomic copy-edit-rename of that file.
//!
//! # Untrusted files
//!
//! Files are read as untrusted input: booleans are read as bytes (0 or 1),
//! strings must be UTF-8, and every dataset's declared shape is checked
//! against what the file stores and [`MAX_ELEMENTS`] before it is read, so a
//! malformed file gives a one-line [`DatasetError`] naming the file and the
//! object instead of a panic, an abort or a huge allocation.
#![warn(missing_docs)]

mod checked;
pub mod curation;
mod error;
pub mod lerobot;
mod reader;
mod recorder;
mod schema;
mod store;
pub mod synthetic;

pub use checked::MAX_ELEMENTS;
pub use error::DatasetError;
pub use hdf5;
pub use reader::{Dataset, DemoGroup, DemoInfo, Layout, ObsKeyInfo};
pub use recorder::{EpisodeBuffer, Recorder};
pub use schema::{
    demo_index, demo_name, ActionLayout, EnvArgs, EnvKwargs, Episode, EpisodeMeta, Matrix, Source,
};

/// Format version written into every file this crate creates and checked on open.
pub const FORMAT_VERSION: u32 = 1;

/// Result alias of this crate.
pub type Result<T, E = DatasetError> = std::result::Result<T, E>;
