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

/// The `files` field of a sidecar, read beside the rest of it.
#[derive(Deserialize)]
pub(super) struct FilesField {
    /// The data files, when recorded.
    #[serde(default)]
    pub files: Option<DataFiles>,
}

/// Reads and checks a sidecar: its contents (`M`) and its `files` field.
pub(super) type ReadSidecar<'a, M> = &'a dyn Fn(&Path) -> Result<(M, Option<DataFiles>)>;

/// The final paths of checkpoint `name` in `dir`.
pub(super) struct Paths {
    /// The folder, synced after renames.
    pub dir: PathBuf,
    /// `NAME.safetensors`.
    pub weights: PathBuf,
    /// `NAME.json`.
    pub sidecar: PathBuf,
    /// `NAME.optim.safetensors`.
    pub optimizer: PathBuf,
}

impl Paths {
    /// `NAME.safetensors`, `NAME.json` and `NAME.optim.safetensors` in `dir`.
    pub fn new(dir: &Path, name: &str) -> Self {
        Paths {
            dir: dir.to_path_buf(),
            weights: dir.join(format!("{name}.safetensors")),
            sidecar: dir.join(format!("{name}.json")),
            optimizer: dir.join(format!("{name}.optim.safetensors")),
        }
    }
}

/// The temporary name a file is written under before its rename.
pub(super) fn tmp(p: &Path) -> PathBuf {
    let mut s = p.as_os_str().to_os_string();
    s.push(".tmp");
    PathBuf::from(s)
}

/// A checkpoint as found on disk: its checked sidecar (`M`) and where the
/// data files that sidecar was written with are now.
pub(super) struct Found<M> {
    /// The sidecar's contents.
    pub meta: M,
    /// The sidecar it was read from (final or pending).
    pub sidecar: PathBuf,
    /// The weights file (final or temporary name).
    pub weights: PathBuf,
    /// The optimiser file, when the checkpoint has a usable one.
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

/// Writes `bytes` to `path`, syncs it to disk and returns its digest.
pub(super) fn write_synced(path: &Path, bytes: &[u8]) -> Result<FileDigest> {
    let mut f = std::fs::File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))?;
    digest_of(bytes, path)
}

/// Syncs folder `dir`, so the renames and creations in it are on disk.
pub(super) fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err(dir))?;
    Ok(())
}

/// How the files on disk stand to one sidecar.
enum Check<M> {
    /// The data files it records, with their digests.
    Match(Found<M>),
    /// Its weights, but not its optimiser file (missing or other): good for
    /// inference, not for resuming.
    WeightsOnly(Found<M>),
    /// A sidecar without digests (written before they existed).
    Unverifiable(M),
    /// A data file that is not the one it records.
    Mismatch(PathBuf, FileDigest),
}

/// How the data files stand to the sidecar at `sidecar`: where `p` puts
/// them or, with `pending`, still under their temporary names.
fn check<M>(p: &Paths, read: ReadSidecar<M>, sidecar: &Path, pending: bool) -> Result<Check<M>> {
    let (meta, files) = read(sidecar)?;
    let Some(files) = files else {
        return Ok(Check::Unverifiable(meta));
    };
    let locate = |fin: &Path, want: &FileDigest| -> Result<Option<PathBuf>> {
        if matches(fin, want)? {
            return Ok(Some(fin.to_path_buf()));
        }
        let t = tmp(fin);
        Ok((pending && matches(&t, want)?).then_some(t))
    };
    let Some(weights) = locate(&p.weights, &files.weights)? else {
        return Ok(Check::Mismatch(p.weights.clone(), files.weights));
    };
    let mut found = Found {
        meta,
        sidecar: sidecar.to_path_buf(),
        weights,
        optimizer: None,
    };
    if let Some(want) = &files.optimizer {
        match locate(&p.optimizer, want)? {
            Some(o) => found.optimizer = Some(o),
            None => return Ok(Check::WeightsOnly(found)),
        }
    }
    Ok(Check::Match(found))
}

/// Finds the checkpoint `p` names (see the module docs): the committed
/// sidecar if its files match it, else the pending one if its files match
/// it, else the committed one with its weights alone (its optimiser file
/// then counts as absent, an error with `need_optimizer`), or without
/// digests (older checkpoints) as it is. Anything else is an error naming
/// the file.
pub(super) fn find<M>(p: &Paths, read: ReadSidecar<M>, need_optimizer: bool) -> Result<Found<M>> {
    let committed = match check(p, read, &p.sidecar, false) {
        Ok(Check::Match(found)) => return Ok(found),
        other => other,
    };
    let pending = tmp(&p.sidecar);
    if pending.is_file() {
        if let Ok(Check::Match(found)) = check(p, read, &pending, true) {
            return Ok(found);
        }
    }
    let mismatch = |path: PathBuf, want: FileDigest| TrainError::Checkpoint {
        detail: format!(
            "does not match its sidecar {} ({} bytes, fnv1a64 {} recorded): missing, \
             replaced or damaged",
            p.sidecar.display(),
            want.bytes,
            want.fnv1a64
        ),
        path,
    };
    match committed {
        Ok(Check::Match(found)) => Ok(found),
        Ok(Check::WeightsOnly(found)) if !need_optimizer => Ok(found),
        Ok(Check::WeightsOnly(_)) => {
            let (_, files) = read(&p.sidecar)?;
            let want = files
                .and_then(|f| f.optimizer)
                .ok_or_else(|| TrainError::Checkpoint {
                    path: p.sidecar.clone(),
                    detail: "changed while being read".into(),
                })?;
            Err(mismatch(p.optimizer.clone(), want))
        }
        Ok(Check::Unverifiable(meta)) => Ok(Found {
            meta,
            sidecar: p.sidecar.clone(),
            weights: p.weights.clone(),
            optimizer: p.optimizer.is_file().then(|| p.optimizer.clone()),
        }),
        Ok(Check::Mismatch(path, want)) => Err(mismatch(path, want)),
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
pub(super) fn install<M>(p: &Paths, found: &Found<M>) -> Result<()> {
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
pub(super) fn settle<M>(p: &Paths, read: ReadSidecar<M>) -> Result<()> {
    let pending = tmp(&p.sidecar);
    if !pending.exists() {
        return Ok(());
    }
    let committed_ok = matches!(check(p, read, &p.sidecar, false), Ok(Check::Match(_)));
    if !committed_ok {
        if let Ok(Check::Match(found)) = check(p, read, &pending, true) {
            tracing::info!(
                checkpoint = %p.sidecar.display(),
                "finishing a checkpoint save that was cut short"
            );
            return install(p, &found);
        }
    }
    std::fs::remove_file(&pending).map_err(io_err(&pending))
}
