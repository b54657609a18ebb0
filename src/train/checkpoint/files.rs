//! The files of one checkpoint and how they change together. A save writes
//! the weights, optimiser moments and sidecar under temporary names
//! (`FILE.tmp`), syncs each and the folder (the commit point: the new
//! checkpoint is then complete on disk), and renames them into place, the
//! sidecar last, syncing the folder again. The sidecar records the size
//! and an FNV-1a digest of each data file it was written with, so a reader
//! takes the committed sidecar (`NAME.json`) when its files match it, else
//! the pending one (`NAME.json.tmp`) when its files, renamed or not yet,
//! match it: after a crash at any moment, `NAME` is the complete old
//! checkpoint or the complete new one. The next save first finishes or
//! discards what a crash left ([`settle`]).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{CheckpointMeta, MAX_SIDECAR_BYTES};
use crate::train::error::{io_err, Result, TrainError};

/// Size and FNV-1a (64-bit) digest of a data file, as a sidecar records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    /// Length in bytes.
    pub bytes: u64,
    /// FNV-1a 64 of the contents, 16 hex digits.
    pub fnv1a64: String,
}

/// The data files a sidecar was written with (its `files` field; absent in
/// sidecars written before it existed, which are taken unverified).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DataFiles {
    /// `NAME.safetensors`.
    pub weights: FileDigest,
    /// `NAME.optim.safetensors`, when the checkpoint has one.
    pub optimizer: Option<FileDigest>,
}

/// The `files` field of a sidecar, read beside [`CheckpointMeta`].
#[derive(Deserialize)]
struct FilesField {
    #[serde(default)]
    files: Option<DataFiles>,
}

/// The final paths of checkpoint `name` in `dir`.
pub(super) struct Paths {
    pub dir: PathBuf,
    pub weights: PathBuf,
    pub sidecar: PathBuf,
    pub optimizer: PathBuf,
}

impl Paths {
    pub fn new(dir: &Path, name: &str) -> Self {
        let (weights, sidecar, optimizer) = super::checkpoint_paths(dir, name);
        Paths {
            dir: dir.to_path_buf(),
            weights,
            sidecar,
            optimizer,
        }
    }
}

/// The temporary name a file is written under before its rename.
pub(super) fn tmp(p: &Path) -> PathBuf {
    let mut s = p.as_os_str().to_os_string();
    s.push(".tmp");
    PathBuf::from(s)
}

/// A checkpoint as found on disk: its checked sidecar and where the data
/// files that sidecar was written with are now.
pub(super) struct Found {
    pub meta: CheckpointMeta,
    /// The sidecar it was read from (final or pending).
    pub sidecar: PathBuf,
    pub weights: PathBuf,
    pub optimizer: Option<PathBuf>,
}

/// FNV-1a 64 of everything `r` yields, and its length.
fn digest_of(mut r: impl Read, path: &Path) -> Result<FileDigest> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut n = 0u64;
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let k = r.read(&mut buf).map_err(io_err(path))?;
        if k == 0 {
            break;
        }
        n += k as u64;
        for b in &buf[..k] {
            h = (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    Ok(FileDigest {
        bytes: n,
        fnv1a64: format!("{h:016x}"),
    })
}

/// Whether `path` is a file with the size and digest of `want`.
fn matches(path: &Path, want: &FileDigest) -> Result<bool> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() && m.len() == want.bytes => {}
        _ => return Ok(false),
    }
    let f = std::fs::File::open(path).map_err(io_err(path))?;
    Ok(digest_of(f, path)? == *want)
}

/// Syncs the file written at `path` to disk and returns its digest.
pub(super) fn sync_and_digest(path: &Path) -> Result<FileDigest> {
    let f = std::fs::File::open(path).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))?;
    digest_of(f, path)
}

/// Writes `bytes` to `path` and syncs it to disk.
pub(super) fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))
}

/// Syncs folder `dir`, so the renames and creations in it are on disk.
pub(super) fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err(dir))?;
    Ok(())
}

/// Reads and checks the sidecar at `path`: at most [`MAX_SIDECAR_BYTES`],
/// JSON, every field in range ([`CheckpointMeta::check`]); errors name the
/// file and the field.
pub(super) fn read_sidecar(path: &Path) -> Result<(CheckpointMeta, Option<DataFiles>)> {
    let bad = |detail: String| TrainError::Checkpoint {
        path: path.to_path_buf(),
        detail,
    };
    let f = std::fs::File::open(path).map_err(io_err(path))?;
    let len = f.metadata().map_err(io_err(path))?.len();
    if len > MAX_SIDECAR_BYTES {
        return Err(bad(format!(
            "sidecar of {len} bytes (at most {MAX_SIDECAR_BYTES})"
        )));
    }
    let mut text = String::new();
    f.take(MAX_SIDECAR_BYTES)
        .read_to_string(&mut text)
        .map_err(io_err(path))?;
    let json_err = |e: serde_json::Error| {
        let at = super::json_path_at(&text, e.line(), e.column());
        let field = if at.is_empty() {
            String::new()
        } else {
            format!(" (at {at})")
        };
        bad(format!("not a valid checkpoint sidecar{field}: {e}"))
    };
    let mut meta: CheckpointMeta = serde_json::from_str(&text).map_err(json_err)?;
    let files = serde_json::from_str::<FilesField>(&text)
        .map_err(json_err)?
        .files;
    // A chunk of 0 means one action per step, as an absent one does.
    meta.chunk = meta.chunk.max(1);
    meta.check().map_err(bad)?;
    Ok((meta, files))
}

/// The checkpoint the sidecar at `sidecar` describes, when its data files
/// are where `p` puts them (or, with `pending`, still under their
/// temporary names) with the recorded digests. `Ok(None)`: they are not.
fn verified(p: &Paths, sidecar: &Path, pending: bool) -> Result<Option<Found>> {
    let (meta, files) = read_sidecar(sidecar)?;
    let Some(files) = files else {
        return Ok(None);
    };
    let locate = |fin: &Path, want: &FileDigest| -> Result<Option<PathBuf>> {
        if matches(fin, want)? {
            return Ok(Some(fin.to_path_buf()));
        }
        let t = tmp(fin);
        Ok((pending && matches(&t, want)?).then_some(t))
    };
    let Some(weights) = locate(&p.weights, &files.weights)? else {
        return Ok(None);
    };
    let optimizer = match &files.optimizer {
        Some(want) => match locate(&p.optimizer, want)? {
            Some(o) => Some(o),
            None => return Ok(None),
        },
        None => None,
    };
    Ok(Some(Found {
        meta,
        sidecar: sidecar.to_path_buf(),
        weights,
        optimizer,
    }))
}

/// Finds the checkpoint `p` names (see the module docs): the committed
/// sidecar if its files match it, else the pending one if its files match
/// it, else a committed sidecar without digests (older checkpoints) as it
/// is. Anything else is an error naming the file.
pub(super) fn find(p: &Paths) -> Result<Found> {
    let committed = match verified(p, &p.sidecar, false) {
        Ok(Some(found)) => return Ok(found),
        other => other,
    };
    let pending = tmp(&p.sidecar);
    if pending.is_file() {
        if let Ok(Some(found)) = verified(p, &pending, true) {
            return Ok(found);
        }
    }
    match committed {
        Ok(_) => {
            let (meta, files) = read_sidecar(&p.sidecar)?;
            match files {
                None => Ok(Found {
                    meta,
                    sidecar: p.sidecar.clone(),
                    weights: p.weights.clone(),
                    optimizer: p.optimizer.is_file().then(|| p.optimizer.clone()),
                }),
                Some(files) => Err(TrainError::Checkpoint {
                    path: p.weights.clone(),
                    detail: format!(
                        "does not match its sidecar {} (files.weights: {} bytes, \
                         fnv1a64 {}{}): missing, replaced or damaged",
                        p.sidecar.display(),
                        files.weights.bytes,
                        files.weights.fnv1a64,
                        if files.optimizer.is_some() {
                            ", or its optimiser file"
                        } else {
                            ""
                        }
                    ),
                }),
            }
        }
        Err(TrainError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            Err(TrainError::Checkpoint {
                path: p.sidecar.clone(),
                detail: "sidecar is missing (not a checkpoint, or not saved yet)".into(),
            })
        }
        Err(e) => Err(e),
    }
}

/// Moves `found`'s files (a pending checkpoint) into place: data files
/// still under temporary names renamed, a stale optimiser file removed when
/// it has none, the sidecar renamed last, the folder synced.
pub(super) fn install(p: &Paths, found: &Found) -> Result<()> {
    let rename = |from: &Path, to: &Path| -> Result<()> {
        if from != to {
            std::fs::rename(from, to).map_err(io_err(to))?;
        }
        Ok(())
    };
    rename(&found.weights, &p.weights)?;
    match &found.optimizer {
        Some(o) => rename(o, &p.optimizer)?,
        None => match std::fs::remove_file(&p.optimizer) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(io_err(&p.optimizer)(e)),
        },
    }
    rename(&found.sidecar, &p.sidecar)?;
    sync_dir(&p.dir)
}

/// Finishes or discards what a save cut short left of checkpoint `p`: a
/// pending sidecar whose files match it while the committed one's do not
/// is installed; any other pending sidecar is removed.
pub(super) fn settle(p: &Paths) -> Result<()> {
    let pending = tmp(&p.sidecar);
    if !pending.exists() {
        return Ok(());
    }
    let committed_ok = matches!(verified(p, &p.sidecar, false), Ok(Some(_)));
    if !committed_ok {
        if let Ok(Some(found)) = verified(p, &pending, true) {
            tracing::info!(
                checkpoint = %p.sidecar.display(),
                "finishing a checkpoint save that was cut short"
            );
            return install(p, &found);
        }
    }
    std::fs::remove_file(&pending).map_err(io_err(&pending))
}
