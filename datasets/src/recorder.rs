//! The crash-safe recorder: appends episodes one at a time to a manifest
//! dataset (see the crate docs for the commit protocol).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::schema::{EnvArgs, Episode, EpisodeMeta, Matrix};
use crate::store::{self, Layout, Manifest, WriterLock};
use crate::{DatasetError, Result};

/// Appends episodes to a dataset. Each append takes the writer lock, re-reads
/// the manifest (so filter keys and tags written meanwhile by curation
/// commands or the TUI are kept), commits, and releases the lock.
pub struct Recorder {
    path: PathBuf,
    manifest: Manifest,
}

impl Recorder {
    /// Creates a new, empty dataset at `path` (and its `path.d/` folder).
    pub fn create(path: impl AsRef<Path>, env_args: EnvArgs) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        env_args.validate()?;
        if path.exists() {
            return Err(DatasetError::Exists { path });
        }
        let side = store::sidecar_dir(&path);
        if std::fs::read_dir(&side)
            .map(|mut rd| {
                rd.any(|e| {
                    e.map(|e| e.file_name().to_string_lossy().ends_with(".h5"))
                        .unwrap_or(false)
                })
            })
            .unwrap_or(false)
        {
            return Err(DatasetError::Exists { path: side });
        }
        let _lock = WriterLock::acquire(&path, Layout::Manifest)?;
        if path.exists() {
            return Err(DatasetError::Exists { path });
        }
        let manifest = Manifest::new(env_args);
        store::write_manifest(&path, &manifest)?;
        tracing::info!(path = %path.display(), "created dataset");
        Ok(Self { path, manifest })
    }

    /// Opens an existing dataset for appending, adopting any episode that was
    /// committed to disk but not yet listed when a previous writer died.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let (_, m) = store::load(&path)?;
        if m.layout != Layout::Manifest {
            return Err(DatasetError::Invalid(format!(
                "{}: packed datasets are read-only; record into a new file and merge",
                path.display()
            )));
        }
        let m = Self::reload(&path)?;
        Ok(Self { path, manifest: m })
    }

    /// Takes the writer lock and re-reads the manifest, adopting orphaned episodes.
    fn reload(path: &Path) -> Result<Manifest> {
        let _lock = WriterLock::acquire(path, Layout::Manifest)?;
        Self::reload_locked(path)
    }

    /// Re-reads the manifest, adopting orphaned episodes; the caller holds the lock.
    fn reload_locked(path: &Path) -> Result<Manifest> {
        let (_, mut m) = store::load(path)?;
        if store::recover(path, &mut m)? > 0 {
            store::write_manifest(path, &m)?;
        }
        Ok(m)
    }

    /// Opens `path` if it exists, else creates it; refuses different env args.
    pub fn open_or_create(path: impl AsRef<Path>, env_args: EnvArgs) -> Result<Self> {
        let p = path.as_ref();
        if !p.exists() {
            return Self::create(p, env_args);
        }
        let r = Self::open(p)?;
        if r.manifest.env_args != env_args {
            return Err(DatasetError::Invalid(format!(
                "{}: recorded with different env_args",
                p.display()
            )));
        }
        Ok(r)
    }

    /// The env args of the dataset.
    pub fn env_args(&self) -> &EnvArgs {
        &self.manifest.env_args
    }

    /// Number of episodes committed.
    pub fn len(&self) -> usize {
        self.manifest.rows.len()
    }

    /// The demo number the next [`Recorder::append`] will use.
    pub fn next_demo(&self) -> u64 {
        self.manifest.next_demo()
    }

    /// Whether no episode is committed.
    pub fn is_empty(&self) -> bool {
        self.manifest.rows.is_empty()
    }

    /// Commits one episode; returns its demo number. When this returns, the
    /// episode is durable and listed.
    pub fn append(&mut self, ep: &Episode) -> Result<u64> {
        Ok(self.append_batch(std::slice::from_ref(ep))?[0])
    }
}

impl Recorder {
    /// Commits several episodes with a single manifest rewrite (bulk import);
    /// returns their demo numbers. A crash leaves a prefix of them, adopted
    /// by the next writer.
    pub fn append_batch(&mut self, eps: &[Episode]) -> Result<Vec<u64>> {
        for ep in eps {
            ep.validate(&self.manifest.env_args)?;
        }
        let _lock = WriterLock::acquire(&self.path, Layout::Manifest)?;
        let mut m = Self::reload_locked(&self.path)?;
        if m.env_args != self.manifest.env_args {
            return Err(DatasetError::Invalid(format!(
                "{}: env_args changed on disk since the recorder opened it",
                self.path.display()
            )));
        }
        let mut out = Vec::with_capacity(eps.len());
        for ep in eps {
            let n = m.next_demo();
            let dest = store::episode_file(&self.path, n);
            if dest.exists() {
                return Err(DatasetError::Exists { path: dest });
            }
            let row = store::write_episode_file(&dest, n, &m.env_args, ep)?;
            m.insert(row);
            out.push(n);
        }
        // On failure here the episode files stay and the next writer adopts them.
        store::write_manifest(&self.path, &m)?;
        tracing::debug!(episodes = eps.len(), first = out.first(), "committed");
        self.manifest = m;
        Ok(out)
    }
}

/// Collects an episode step by step before [`Recorder::append`].
#[derive(Debug, Clone, Default)]
pub struct EpisodeBuffer {
    ep: Episode,
}

impl EpisodeBuffer {
    /// An empty buffer.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one step. `obs` and `next_obs` are (key, values) pairs; `flags`
    /// are per-step u8 values such as `tracking_stale`.
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        action_raw: &[f32],
        reward: f32,
        done: bool,
        state: &[f32],
        obs: &[(&str, &[f32])],
        next_obs: &[(&str, &[f32])],
        tracking: Option<&[f32]>,
        flags: &[(&str, u8)],
    ) {
        fn push_m(m: &mut Matrix, v: &[f32]) {
            m.cols = v.len();
            m.data.extend_from_slice(v);
        }
        push_m(&mut self.ep.actions_raw, action_raw);
        self.ep.rewards.push(reward);
        self.ep.dones.push(done as u8);
        push_m(&mut self.ep.states, state);
        let put = |map: &mut BTreeMap<String, Matrix>, kv: &[(&str, &[f32])]| {
            for (k, v) in kv {
                push_m(map.entry((*k).to_string()).or_default(), v);
            }
        };
        put(&mut self.ep.obs, obs);
        put(&mut self.ep.next_obs, next_obs);
        if let Some(t) = tracking {
            push_m(self.ep.tracking.get_or_insert_with(Matrix::default), t);
        }
        for (k, v) in flags {
            self.ep.flags.entry((*k).to_string()).or_default().push(*v);
        }
    }

    /// Steps so far.
    pub fn len(&self) -> usize {
        self.ep.len()
    }

    /// Whether no step was pushed.
    pub fn is_empty(&self) -> bool {
        self.ep.is_empty()
    }

    /// Finishes the episode with its metadata (the buffer is emptied).
    pub fn finish(&mut self, meta: EpisodeMeta) -> Episode {
        let mut ep = std::mem::take(&mut self.ep);
        ep.meta = Some(meta);
        ep
    }
}
