//! Low-level storage: atomic file replacement, the writer lock, HDF5
//! attribute helpers, episode files and the manifest (index, masks, links).
use std::collections::BTreeMap;
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};

use hdf5::types::{FixedAscii, VarLenUnicode};

use crate::checked::{self, MAX_ELEMENTS};
use crate::error::Ctx;
use crate::schema::{demo_index, demo_name, EnvArgs, Episode, EpisodeMeta, Matrix, Source};
use crate::{DatasetError, Result, FORMAT_VERSION};

/// Root attribute holding the format version.
pub(crate) const VERSION_ATTR: &str = "dexbridge_format_version";
/// Root attribute naming the file kind (`manifest`, `packed`, `episode`).
pub(crate) const KIND_ATTR: &str = "dexbridge_kind";
/// The group inside an episode file.
pub(crate) const EPISODE_GROUP: &str = "demo";
/// Fixed width of mask strings (`demo_<u64>` fits).
pub(crate) type MaskStr = FixedAscii<32>;

/// The sidecar folder of a manifest: `DATA.h5` → `DATA.h5.d`.
pub(crate) fn sidecar_dir(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".d");
    PathBuf::from(s)
}

/// The sidecar folder name relative to the manifest's folder.
pub(crate) fn sidecar_name(path: &Path) -> String {
    let base = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!("{base}.d")
}

/// The episode file of demo `n`.
pub(crate) fn episode_file(path: &Path, n: u64) -> PathBuf {
    sidecar_dir(path).join(format!("{}.h5", demo_name(n)))
}

/// A temporary sibling of `dest`, hidden and unique to this process.
pub(crate) fn tmp_sibling(dest: &Path) -> PathBuf {
    let name = dest
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let dir = dest.parent().unwrap_or(Path::new("."));
    dir.join(format!(".{name}.tmp-{}", std::process::id()))
}

/// Whether a file name is one of our temporaries.
pub(crate) fn is_tmp_name(name: &str) -> bool {
    name.starts_with('.') && name.contains(".tmp-")
}

/// fsyncs a folder so that a rename in it is durable.
fn sync_dir(dir: &Path) -> Result<()> {
    let d = fs::File::open(dir).ctx(dir, "open folder for fsync")?;
    d.sync_all().ctx(dir, "fsync folder")
}

/// fsyncs `tmp`, renames it over `dest` and fsyncs the folder.
pub(crate) fn commit(tmp: &Path, dest: &Path) -> Result<()> {
    let f = fs::File::open(tmp).ctx(tmp, "open for fsync")?;
    f.sync_all().ctx(tmp, "fsync")?;
    drop(f);
    fs::rename(tmp, dest).ctx(dest, "rename into place")?;
    sync_dir(
        dest.parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new(".")),
    )
}

/// Removes a temporary file on drop unless disarmed (used on error paths).
pub(crate) struct TmpGuard(pub Option<PathBuf>);

impl TmpGuard {
    /// Stops the guard from removing the file.
    pub fn disarm(&mut self) {
        self.0 = None;
    }
}

impl Drop for TmpGuard {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = fs::remove_file(p);
        }
    }
}

/// How long a writer waits for another writer's commit.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(10);

/// An exclusive advisory lock on a dataset, held by a writer for one commit
/// (recorder append, curation edit) so that commits never interleave.
pub(crate) struct WriterLock {
    _file: fs::File,
}

impl WriterLock {
    /// Takes the lock of a manifest dataset (in its sidecar folder, created if
    /// needed) or of a packed file (a hidden sibling); waits up to 10 s for
    /// another writer, then fails with [`DatasetError::Locked`].
    pub fn acquire(path: &Path, layout: Layout) -> Result<Self> {
        let lp = match layout {
            Layout::Manifest => {
                let dir = sidecar_dir(path);
                fs::create_dir_all(&dir).ctx(&dir, "create episode folder")?;
                dir.join(".lock")
            }
            Layout::Packed => {
                let mut t = tmp_sibling(path);
                t.set_file_name(format!(
                    ".{}.lock",
                    path.file_name()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default()
                ));
                t
            }
        };
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lp)
            .ctx(&lp, "open lock file")?;
        // Writers hold the lock for milliseconds (one commit); wait a while.
        let start = std::time::Instant::now();
        loop {
            match file.try_lock() {
                Ok(()) => return Ok(Self { _file: file }),
                Err(fs::TryLockError::WouldBlock) if start.elapsed() < LOCK_WAIT => {
                    std::thread::sleep(std::time::Duration::from_millis(5));
                }
                Err(fs::TryLockError::WouldBlock) => {
                    return Err(DatasetError::Locked {
                        path: path.to_path_buf(),
                    })
                }
                Err(fs::TryLockError::Error(e)) => return Err(e).ctx(&lp, "lock"),
            }
        }
    }
}

/// Creates (truncates) an HDF5 file with the v1.8 object formats: compact and
/// indexed ("new-style") groups make thousands of links cheap, and any HDF5
/// from 1.8 on (every h5py in use) reads them.
///
/// HDF5's own file locking is off for every file we open: we never modify
/// a file in place (see the crate docs), and its `flock` would otherwise be
/// inherited by any child process forked while a file is open, locking
/// readers out of a freshly renamed manifest for that child's lifetime.
pub(crate) fn create_h5(path: &Path) -> hdf5::Result<hdf5::File> {
    hdf5::File::with_options()
        .with_fapl(|p| p.libver_v18().file_locking(false))
        .create(path)
}

/// Opens an HDF5 file without HDF5 file locking (see [`create_h5`]).
pub(crate) fn open_h5(path: &Path, rw: bool) -> hdf5::Result<hdf5::File> {
    let mut b = hdf5::File::with_options();
    b.with_fapl(|p| p.file_locking(false));
    if rw {
        b.open_rw(path)
    } else {
        b.open(path)
    }
}

/// Opens an HDF5 file read-only, classifying failures (missing, not HDF5, truncated).
pub(crate) fn open_hdf5(path: &Path) -> Result<hdf5::File> {
    let mut f = match fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(DatasetError::NotFound {
                path: path.to_path_buf(),
            })
        }
        Err(e) => return Err(e).ctx(path, "open"),
    };
    if f.metadata().map(|m| m.is_dir()).unwrap_or(false) {
        return Err(DatasetError::NotHdf5 {
            path: path.to_path_buf(),
        });
    }
    let mut sig = [0u8; 8];
    let n = f.read(&mut sig).ctx(path, "read")?;
    if n < 8 || &sig != b"\x89HDF\r\n\x1a\n" {
        return Err(DatasetError::NotHdf5 {
            path: path.to_path_buf(),
        });
    }
    open_h5(path, false).map_err(|e| DatasetError::Corrupt {
        path: path.to_path_buf(),
        detail: first_line(&e.to_string()),
    })
}

/// The first line of an error message, trimmed.
fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or("").trim().to_string()
}

/// Checks the version attribute; returns the file kind.
pub(crate) fn check_version(file: &hdf5::File, path: &Path) -> Result<String> {
    if !file
        .attr_names()
        .ctx(path, "list attributes")?
        .iter()
        .any(|a| a == VERSION_ATTR)
    {
        let reason = if file.link_exists("data") {
            "no dexbridge_format_version attribute; a robomimic file from another tool?".to_string()
        } else {
            "no dexbridge_format_version attribute".to_string()
        };
        return Err(DatasetError::Foreign {
            path: path.to_path_buf(),
            reason,
        });
    }
    let found: u32 = match checked::attr_num::<u32>(file, VERSION_ATTR, path, "") {
        Ok(v) => v,
        Err(DatasetError::Hdf5 { source, .. }) => {
            return Err(DatasetError::Foreign {
                path: path.to_path_buf(),
                reason: format!(
                    "unreadable {VERSION_ATTR}: {}",
                    first_line(&source.to_string())
                ),
            })
        }
        Err(e) => return Err(e),
    };
    if found != FORMAT_VERSION {
        return Err(DatasetError::Version {
            path: path.to_path_buf(),
            found,
            supported: FORMAT_VERSION,
        });
    }
    checked::attr_str(file, KIND_ATTR, path, "")
}

/// Writes a scalar string attribute.
pub(crate) fn write_str_attr(loc: &hdf5::Location, name: &str, value: &str) -> hdf5::Result<()> {
    let v: VarLenUnicode = value
        .parse()
        .map_err(|e: hdf5::types::StringError| hdf5::Error::from(e.to_string()))?;
    loc.new_attr::<VarLenUnicode>()
        .create(name)?
        .write_scalar(&v)
}

/// Writes a scalar attribute of any HDF5 type.
pub(crate) fn write_attr<T: hdf5::H5Type>(
    loc: &hdf5::Location,
    name: &str,
    value: &T,
) -> hdf5::Result<()> {
    loc.new_attr::<T>().create(name)?.write_scalar(value)
}

/// Writes a chunked, compressed 2-D f32 dataset.
fn write_matrix(g: &hdf5::Group, name: &str, m: &Matrix) -> hdf5::Result<()> {
    let rows = m.rows();
    let chunk_rows = (16384 / m.cols.max(1)).clamp(1, rows.max(1));
    let mut b = g
        .new_dataset::<f32>()
        .shape((rows, m.cols))
        .chunk((chunk_rows, m.cols));
    if hdf5::filters::deflate_available() {
        b = b.shuffle().deflate(4);
    }
    b.create(name)?.write_raw(&m.data)
}

/// Writes a chunked, compressed 1-D dataset.
fn write_vec<T: hdf5::H5Type>(g: &hdf5::Group, name: &str, v: &[T]) -> hdf5::Result<()> {
    let chunk = v.len().clamp(1, 16384);
    let mut b = g.new_dataset::<T>().shape(v.len()).chunk(chunk);
    if hdf5::filters::deflate_available() {
        b = b.shuffle().deflate(4);
    }
    b.create(name)?.write_raw(v)
}

/// One row of the manifest index.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct IndexRow {
    /// The demo number N of `demo_N`.
    pub demo: u64,
    /// Steps.
    pub num_samples: u64,
    /// Metadata (tags authoritative here).
    pub meta: EpisodeMeta,
    /// Per-component minimum of the normalised actions.
    pub action_min: Vec<f32>,
    /// Per-component maximum of the normalised actions.
    pub action_max: Vec<f32>,
}

/// Per-column min and max of a matrix.
pub(crate) fn col_ranges(m: &Matrix) -> (Vec<f32>, Vec<f32>) {
    let mut lo = vec![f32::INFINITY; m.cols];
    let mut hi = vec![f32::NEG_INFINITY; m.cols];
    for r in 0..m.rows() {
        for (j, v) in m.row(r).iter().enumerate() {
            lo[j] = lo[j].min(*v);
            hi[j] = hi[j].max(*v);
        }
    }
    (lo, hi)
}

/// Writes the per-demo attributes of an episode group.
fn write_meta_attrs(g: &hdf5::Group, meta: &EpisodeMeta, num_samples: u64) -> hdf5::Result<()> {
    write_attr(g, "num_samples", &(num_samples as i64))?;
    write_attr(g, "success", &meta.success)?;
    write_str_attr(g, "source", meta.source.as_str())?;
    write_attr(g, "seed", &meta.seed)?;
    write_str_attr(g, "operator", &meta.operator)?;
    write_str_attr(g, "created", &meta.created)?;
    write_attr(g, "duration_s", &meta.duration_s)?;
    write_tags_attr(g, &meta.tags)
}

/// Writes (or replaces) the `tags` attribute, a JSON array of strings.
pub(crate) fn write_tags_attr(g: &hdf5::Group, tags: &[String]) -> hdf5::Result<()> {
    if g.attr_names()?.iter().any(|a| a == "tags") {
        g.delete_attr("tags")?;
    }
    let json = serde_json::to_string(tags).unwrap_or_else(|_| "[]".into());
    write_str_attr(g, "tags", &json)
}

/// Writes an episode file at `dest` atomically and returns its index row.
pub(crate) fn write_episode_file(
    dest: &Path,
    demo: u64,
    env: &EnvArgs,
    ep: &Episode,
) -> Result<IndexRow> {
    ep.validate(env)?;
    let meta = ep
        .meta
        .clone()
        .ok_or_else(|| DatasetError::Invalid("episode: no metadata".into()))?;
    let layout = &env.env_kwargs.action_layout;
    let mut norm = Matrix::new(layout.len(), vec![0.0; ep.actions_raw.data.len()]);
    layout.normalise(&ep.actions_raw.data, &mut norm.data);
    let (action_min, action_max) = col_ranges(&norm);
    let tmp = tmp_sibling(dest);
    let mut guard = TmpGuard(Some(tmp.clone()));
    {
        let f = create_h5(&tmp).ctx(&tmp, "create episode file")?;
        let w = || -> hdf5::Result<()> {
            write_attr(&f, VERSION_ATTR, &FORMAT_VERSION)?;
            write_str_attr(&f, KIND_ATTR, "episode")?;
            let g = f.create_group(EPISODE_GROUP)?;
            write_meta_attrs(&g, &meta, ep.len() as u64)?;
            write_matrix(&g, "actions", &norm)?;
            write_matrix(&g, "actions_raw", &ep.actions_raw)?;
            write_vec(&g, "rewards", &ep.rewards)?;
            write_vec(&g, "dones", &ep.dones)?;
            write_matrix(&g, "states", &ep.states)?;
            let o = g.create_group("obs")?;
            for (k, m) in &ep.obs {
                write_matrix(&o, k, m)?;
            }
            let o = g.create_group("next_obs")?;
            for (k, m) in &ep.next_obs {
                write_matrix(&o, k, m)?;
            }
            if let Some(t) = &ep.tracking {
                write_matrix(&g, "tracking", t)?;
            }
            for (k, v) in &ep.flags {
                write_vec(&g, k, v)?;
            }
            Ok(())
        };
        w().ctx(&tmp, "write episode")?;
        f.close().ctx(&tmp, "close episode file")?;
    }
    commit(&tmp, dest)?;
    guard.disarm();
    Ok(IndexRow {
        demo,
        num_samples: ep.len() as u64,
        meta,
        action_min,
        action_max,
    })
}

/// Largest demo number a file may list (2^63 - 1), so that the next one never overflows.
pub(crate) const MAX_DEMO: u64 = i64::MAX as u64;

/// A `source` string read from `object` as a [`Source`].
fn parse_source(s: &str, path: &Path, object: &str) -> Result<Source> {
    s.parse().map_err(|_| DatasetError::BadValue {
        path: path.to_path_buf(),
        object: object.to_string(),
        value: format!("{s:?}"),
        expected: "teleop, synthetic or policy".into(),
    })
}

/// A step count read from `object`, at most [`MAX_ELEMENTS`].
fn check_steps(n: i128, path: &Path, object: &str) -> Result<u64> {
    if (0..=i128::from(MAX_ELEMENTS)).contains(&n) {
        Ok(n as u64)
    } else {
        Err(DatasetError::BadValue {
            path: path.to_path_buf(),
            object: object.to_string(),
            value: n.to_string(),
            expected: format!("a step count from 0 to {MAX_ELEMENTS}"),
        })
    }
}

/// Reads an episode group's metadata and action ranges (used to adopt
/// orphans); `path` is the episode file, `g` its `demo` group.
pub(crate) fn read_row_from_group(g: &hdf5::Group, demo: u64, path: &Path) -> Result<IndexRow> {
    let o = EPISODE_GROUP;
    let num_samples = check_steps(
        checked::attr_num::<i64>(g, "num_samples", path, o)?.into(),
        path,
        &format!("{o} attribute num_samples"),
    )?;
    let tags_json = checked::attr_str(g, "tags", path, o)?;
    let meta = EpisodeMeta {
        success: checked::attr_bool(g, "success", path, o)?,
        source: parse_source(
            &checked::attr_str(g, "source", path, o)?,
            path,
            &format!("{o} attribute source"),
        )?,
        seed: checked::attr_num::<u64>(g, "seed", path, o)?,
        operator: checked::attr_str(g, "operator", path, o)?,
        created: checked::attr_str(g, "created", path, o)?,
        duration_s: checked::attr_num::<f64>(g, "duration_s", path, o)?,
        tags: serde_json::from_str(&tags_json).unwrap_or_default(),
    };
    let actions = checked::dataset(g, "actions", path, &format!("{o}/actions"))?;
    let &[rows, cols] = actions.shape.dims.as_slice() else {
        return Err(actions.bad_shape("is not steps x action components"));
    };
    if rows as u64 != num_samples {
        return Err(DatasetError::RowMismatch {
            path: path.to_path_buf(),
            object: actions.object().to_string(),
            rows: rows as u64,
            expected: num_samples,
            counted_by: format!("{o} attribute num_samples"),
        });
    }
    let (action_min, action_max) = col_ranges(&Matrix::new(cols, actions.numbers::<f32>()?));
    Ok(IndexRow {
        demo,
        num_samples,
        meta,
        action_min,
        action_max,
    })
}

/// How the demos of a file are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Small manifest with external links into `DATA.h5.d/`.
    Manifest,
    /// One self-contained file.
    Packed,
}

impl Layout {
    fn as_str(self) -> &'static str {
        match self {
            Layout::Manifest => "manifest",
            Layout::Packed => "packed",
        }
    }
}

/// The in-memory form of everything a manifest holds besides the demo data.
#[derive(Debug, Clone)]
pub(crate) struct Manifest {
    /// Parsed env args.
    pub env_args: EnvArgs,
    /// The env args JSON exactly as stored.
    pub env_args_json: String,
    /// Index rows, sorted by demo number.
    pub rows: Vec<IndexRow>,
    /// Filter keys: name → demo names.
    pub masks: BTreeMap<String, Vec<String>>,
    /// Manifest or packed.
    pub layout: Layout,
}

impl Manifest {
    /// An empty manifest.
    pub fn new(env_args: EnvArgs) -> Self {
        Self {
            env_args_json: env_args.to_json(),
            env_args,
            rows: Vec::new(),
            masks: BTreeMap::new(),
            layout: Layout::Manifest,
        }
    }

    /// Sum of `num_samples`.
    pub fn total(&self) -> u64 {
        self.rows.iter().map(|r| r.num_samples).sum()
    }

    /// Next free demo number.
    pub fn next_demo(&self) -> u64 {
        self.rows.last().map(|r| r.demo + 1).unwrap_or(0)
    }

    /// Inserts a row keeping the order.
    pub fn insert(&mut self, row: IndexRow) {
        let pos = self.rows.partition_point(|r| r.demo < row.demo);
        if self.rows.get(pos).map(|r| r.demo) == Some(row.demo) {
            self.rows[pos] = row;
        } else {
            self.rows.insert(pos, row);
        }
    }
}

/// Writes `data` attrs, `index/*` and `mask/*` (not the demos) into `f`.
pub(crate) fn write_meta_groups(f: &hdf5::File, m: &Manifest) -> hdf5::Result<hdf5::Group> {
    write_attr(f, VERSION_ATTR, &FORMAT_VERSION)?;
    write_str_attr(f, KIND_ATTR, m.layout.as_str())?;
    let data = f.create_group("data")?;
    write_attr(&data, "total", &(m.total() as i64))?;
    write_str_attr(&data, "env_args", &m.env_args_json)?;
    write_index(f, m)?;
    write_masks(f, m)?;
    Ok(data)
}

/// Writes the `index` group.
pub(crate) fn write_index(f: &hdf5::File, m: &Manifest) -> hdf5::Result<()> {
    let idx = f.create_group("index")?;
    let n = m.rows.len();
    write_attr(&idx, "count", &(n as u64))?;
    if n == 0 {
        return Ok(());
    }
    let a = m.env_args.env_kwargs.action_layout.len();
    let s = |v: &str| v.parse::<VarLenUnicode>().unwrap_or_default();
    let col_u64 = |name: &str, v: Vec<u64>| write_vec(&idx, name, &v);
    col_u64("demo", m.rows.iter().map(|r| r.demo).collect())?;
    col_u64(
        "num_samples",
        m.rows.iter().map(|r| r.num_samples).collect(),
    )?;
    col_u64("seed", m.rows.iter().map(|r| r.meta.seed).collect())?;
    write_vec(
        &idx,
        "success",
        &m.rows
            .iter()
            .map(|r| r.meta.success as u8)
            .collect::<Vec<_>>(),
    )?;
    write_vec(
        &idx,
        "duration_s",
        &m.rows.iter().map(|r| r.meta.duration_s).collect::<Vec<_>>(),
    )?;
    let strs = |name: &str, f2: &dyn Fn(&IndexRow) -> String| -> hdf5::Result<()> {
        let v: Vec<VarLenUnicode> = m.rows.iter().map(|r| s(&f2(r))).collect();
        idx.new_dataset::<VarLenUnicode>()
            .shape(n)
            .create(name)?
            .write_raw(&v)
    };
    strs("source", &|r| r.meta.source.as_str().to_string())?;
    strs("operator", &|r| r.meta.operator.clone())?;
    strs("created", &|r| r.meta.created.clone())?;
    strs("tags", &|r| {
        serde_json::to_string(&r.meta.tags).unwrap_or_else(|_| "[]".into())
    })?;
    let mut lo = Vec::with_capacity(n * a);
    let mut hi = Vec::with_capacity(n * a);
    for r in &m.rows {
        let mut l = r.action_min.clone();
        let mut h = r.action_max.clone();
        l.resize(a, 0.0);
        h.resize(a, 0.0);
        lo.extend(l);
        hi.extend(h);
    }
    write_matrix(&idx, "action_min", &Matrix::new(a, lo))?;
    write_matrix(&idx, "action_max", &Matrix::new(a, hi))
}

/// Writes the `mask` group.
pub(crate) fn write_masks(f: &hdf5::File, m: &Manifest) -> hdf5::Result<()> {
    let g = f.create_group("mask")?;
    for (name, demos) in &m.masks {
        let v: Vec<MaskStr> = demos
            .iter()
            .map(|d| MaskStr::from_ascii(d.as_bytes()).unwrap_or_default())
            .collect();
        g.new_dataset::<MaskStr>()
            .shape(v.len())
            .create(name.as_str())?
            .write_raw(&v)?;
    }
    Ok(())
}

/// Writes a fresh manifest file for `path` (links into its sidecar) atomically.
pub(crate) fn write_manifest(path: &Path, m: &Manifest) -> Result<()> {
    let tmp = tmp_sibling(path);
    let mut guard = TmpGuard(Some(tmp.clone()));
    let side = sidecar_name(path);
    {
        let f = create_h5(&tmp).ctx(&tmp, "create manifest")?;
        let w = || -> hdf5::Result<()> {
            let data = write_meta_groups(&f, m)?;
            for r in &m.rows {
                let name = demo_name(r.demo);
                data.link_external(&format!("{side}/{name}.h5"), EPISODE_GROUP, &name)?;
            }
            Ok(())
        };
        w().ctx(&tmp, "write manifest")?;
        f.close().ctx(&tmp, "close manifest")?;
    }
    commit(&tmp, path)?;
    guard.disarm();
    Ok(())
}

/// Reads the manifest part of an open, version-checked file.
pub(crate) fn read_manifest(f: &hdf5::File, path: &Path, kind: &str) -> Result<Manifest> {
    let layout = match kind {
        "manifest" => Layout::Manifest,
        "packed" => Layout::Packed,
        other => {
            return Err(DatasetError::Foreign {
                path: path.to_path_buf(),
                reason: format!("file kind {other:?} is not a dataset (an episode file?)"),
            })
        }
    };
    let foreign = |reason: &str| DatasetError::Foreign {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    };
    let data = f.group("data").map_err(|_| foreign("no data group"))?;
    let env_args_json = checked::attr_str(&data, "env_args", path, "data")?;
    let env_args: EnvArgs = serde_json::from_str(&env_args_json)
        .map_err(|e| foreign(&format!("env_args is not dexbridge env args: {e}")))?;
    env_args.validate().map_err(|e| match e {
        DatasetError::Invalid(msg) => foreign(&format!("env_args: {msg}")),
        other => other,
    })?;
    let idx = f.group("index").map_err(|_| foreign("no index group"))?;
    let count = checked::attr_num::<u64>(&idx, "count", path, "index")?;
    let a = env_args.env_kwargs.action_layout.len();
    let mut rows = read_index(&idx, path, count, a)?;
    rows.sort_by_key(|r| r.demo);
    if let Some(w) = rows.windows(2).find(|w| w[0].demo == w[1].demo) {
        return Err(DatasetError::BadValue {
            path: path.to_path_buf(),
            object: "index/demo".into(),
            value: format!("{} twice", demo_name(w[0].demo)),
            expected: "each demo listed once".into(),
        });
    }
    let mut masks = BTreeMap::new();
    if let Ok(mg) = f.group("mask") {
        for name in checked::member_names(&mg, path, "mask")? {
            let object = format!("mask/{name}");
            let ds = checked::dataset(&mg, &name, path, &object)?;
            if ds.shape.dims.len() != 1 {
                return Err(ds.bad_shape("is not a list of demo names"));
            }
            let v = ds.strings::<MaskStr>(|s| s.as_bytes(), |i| format!("{object} element {i}"))?;
            masks.insert(name, v);
        }
    }
    Ok(Manifest {
        env_args,
        env_args_json,
        rows,
        masks,
        layout,
    })
}

/// Reads the `index` group's `count` rows (columns of `a` action components
/// for the action ranges), checking every column's shape against `count`
/// before anything is allocated for the rows.
fn read_index(idx: &hdf5::Group, path: &Path, count: u64, a: usize) -> Result<Vec<IndexRow>> {
    if count == 0 && !idx.link_exists("demo") {
        // An empty index has no columns.
        return Ok(Vec::new());
    }
    // Opens a column and checks its rows (and width) against the count.
    let column = |name: &str, width: Option<usize>| -> Result<checked::Checked> {
        let ds = checked::dataset(idx, name, path, &format!("index/{name}"))?;
        let dims = &ds.shape.dims;
        let shape_ok = match width {
            None => dims.len() == 1,
            Some(w) => dims.len() == 2 && dims[1] == w,
        };
        if !shape_ok {
            return Err(ds.bad_shape(match width {
                Some(w) => format!("is not demos x {w} action components"),
                None => "is not one value per demo".into(),
            }));
        }
        if ds.rows() != count {
            return Err(DatasetError::RowMismatch {
                path: path.to_path_buf(),
                object: ds.object().to_string(),
                rows: ds.rows(),
                expected: count,
                counted_by: "index attribute count".into(),
            });
        }
        Ok(ds)
    };
    let u64s = |name: &str| -> Result<Vec<u64>> { column(name, None)?.numbers::<u64>() };
    let demo = u64s("demo")?;
    // Names a row by its demo in messages.
    let of = |col: &str, i: usize| match demo.get(i) {
        Some(&d) => format!("index/{col} of {}", demo_name(d)),
        None => format!("index/{col} row {i}"),
    };
    if let Some(i) = demo.iter().position(|&d| d > MAX_DEMO) {
        return Err(DatasetError::BadValue {
            path: path.to_path_buf(),
            object: format!("index/demo row {i}"),
            value: demo[i].to_string(),
            expected: format!("a demo number up to {MAX_DEMO}"),
        });
    }
    let ns = u64s("num_samples")?;
    for (i, &n) in ns.iter().enumerate() {
        check_steps(n.into(), path, &of("num_samples", i))?;
    }
    let seed = u64s("seed")?;
    let success = column("success", None)?.flags(|i| of("success", i))?;
    let dur = column("duration_s", None)?.numbers::<f64>()?;
    let strs = |name: &str| -> Result<Vec<String>> {
        column(name, None)?.strings::<VarLenUnicode>(|s| s.as_bytes(), |i| of(name, i))
    };
    let source = strs("source")?;
    let operator = strs("operator")?;
    let created = strs("created")?;
    let tags = strs("tags")?;
    let ranges = |name: &str| -> Result<Vec<f32>> { column(name, Some(a))?.numbers::<f32>() };
    let amin = ranges("action_min")?;
    let amax = ranges("action_max")?;
    let mut rows = Vec::with_capacity(demo.len());
    for i in 0..demo.len() {
        rows.push(IndexRow {
            demo: demo[i],
            num_samples: ns[i],
            meta: EpisodeMeta {
                success: success[i],
                source: parse_source(&source[i], path, &of("source", i))?,
                seed: seed[i],
                operator: operator[i].clone(),
                created: created[i].clone(),
                duration_s: dur[i],
                tags: serde_json::from_str(&tags[i]).unwrap_or_default(),
            },
            action_min: amin[i * a..(i + 1) * a].to_vec(),
            action_max: amax[i * a..(i + 1) * a].to_vec(),
        });
    }
    Ok(rows)
}

/// Opens, checks and reads a manifest or packed file.
pub(crate) fn load(path: &Path) -> Result<(hdf5::File, Manifest)> {
    let f = open_hdf5(path)?;
    let kind = check_version(&f, path)?;
    let m = read_manifest(&f, path, &kind)?;
    Ok((f, m))
}

/// Adopts complete but unlisted episode files and removes stale temporaries.
/// Call only with the writer lock held. Returns the number adopted.
pub(crate) fn recover(path: &Path, m: &mut Manifest) -> Result<usize> {
    if let Some(dir) = path.parent() {
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        let prefix = format!(
            ".{}.tmp-",
            path.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        );
        if let Ok(rd) = fs::read_dir(dir) {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    tracing::info!(file = %e.path().display(), "removing stale temporary manifest");
                    let _ = fs::remove_file(e.path());
                }
            }
        }
    }
    if m.layout != Layout::Manifest {
        return Ok(0);
    }
    let side = sidecar_dir(path);
    let Ok(rd) = fs::read_dir(&side) else {
        return Ok(0);
    };
    let listed: std::collections::HashSet<u64> = m.rows.iter().map(|r| r.demo).collect();
    let mut adopted = 0;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if is_tmp_name(&name) {
            tracing::info!(file = %e.path().display(), "removing stale temporary episode");
            let _ = fs::remove_file(e.path());
            continue;
        }
        let Some(n) = name
            .strip_suffix(".h5")
            .and_then(demo_index)
            .filter(|&n| n <= MAX_DEMO)
        else {
            continue;
        };
        if listed.contains(&n) {
            continue;
        }
        let p = e.path();
        let row = (|| -> Result<IndexRow> {
            let f = open_hdf5(&p)?;
            let kind = check_version(&f, &p)?;
            if kind != "episode" {
                return Err(DatasetError::Foreign {
                    path: p.clone(),
                    reason: "not an episode file".into(),
                });
            }
            let g = f.group(EPISODE_GROUP).ctx(&p, "open episode group")?;
            read_row_from_group(&g, n, &p)
        })();
        match row {
            Ok(row) => {
                tracing::warn!(demo = n, "recovered an episode committed before a crash");
                m.insert(row);
                adopted += 1;
            }
            Err(e) => tracing::warn!("ignoring unreadable episode file: {e}"),
        }
    }
    Ok(adopted)
}
