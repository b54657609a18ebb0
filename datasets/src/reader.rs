//! The reader: typed, streaming access to a dataset's episodes and keys.
//! Opening reads only the manifest (index, masks, env args); episode data
//! is read one key of one demo at a time.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use crate::checked;
use crate::error::Ctx;
use crate::schema::{demo_index, demo_name, EnvArgs, Episode, EpisodeMeta, Matrix};
pub use crate::store::Layout;
use crate::store::{self, IndexRow, Manifest};
use crate::{DatasetError, Result};

/// One episode as listed in the index.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoInfo {
    /// `demo_<index>`.
    pub name: String,
    /// The integer of the name.
    pub index: u64,
    /// Steps.
    pub num_samples: u64,
    /// Metadata (tags as in the index).
    pub meta: EpisodeMeta,
    /// Per-component minimum of the normalised actions.
    pub action_min: Vec<f32>,
    /// Per-component maximum of the normalised actions.
    pub action_max: Vec<f32>,
}

impl From<&IndexRow> for DemoInfo {
    fn from(r: &IndexRow) -> Self {
        Self {
            name: demo_name(r.demo),
            index: r.demo,
            num_samples: r.num_samples,
            meta: r.meta.clone(),
            action_min: r.action_min.clone(),
            action_max: r.action_max.clone(),
        }
    }
}

/// An observation key and its per-step width.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ObsKeyInfo {
    /// Key under `obs/`.
    pub name: String,
    /// Per-step dimension.
    pub dim: usize,
}

/// An open demo group (and, for a manifest, its episode file).
pub struct DemoGroup {
    group: hdf5::Group,
    _file: Option<hdf5::File>,
}

impl std::ops::Deref for DemoGroup {
    type Target = hdf5::Group;
    fn deref(&self) -> &hdf5::Group {
        &self.group
    }
}

/// An open dataset (a consistent snapshot of the manifest at open time).
pub struct Dataset {
    path: PathBuf,
    file: hdf5::File,
    manifest: Manifest,
    demos: Vec<DemoInfo>,
    stamp: Option<(u64, SystemTime)>,
}

/// Inode and mtime of a file, to notice when it was replaced.
fn stamp(path: &Path) -> Option<(u64, SystemTime)> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path).ok()?;
    Some((m.ino(), m.modified().ok()?))
}

impl Dataset {
    /// Opens a dataset, checking the signature, kind and format version.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let st = stamp(&path);
        let (file, manifest) = store::load(&path)?;
        let demos = manifest.rows.iter().map(DemoInfo::from).collect();
        Ok(Self {
            path,
            file,
            manifest,
            demos,
            stamp: st,
        })
    }

    /// Whether the file on disk was replaced (e.g. a recorder appended) since open.
    pub fn changed_on_disk(&self) -> bool {
        stamp(&self.path) != self.stamp
    }

    /// Reopens the file, returning a fresh snapshot.
    pub fn reopen(&self) -> Result<Self> {
        Self::open(&self.path)
    }

    /// The path opened.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Manifest (with sidecar folder) or packed.
    pub fn layout(&self) -> Layout {
        self.manifest.layout
    }

    /// Parsed env args.
    pub fn env_args(&self) -> &EnvArgs {
        &self.manifest.env_args
    }

    /// The env args JSON as stored.
    pub fn env_args_json(&self) -> &str {
        &self.manifest.env_args_json
    }

    /// Episodes sorted by their integer.
    pub fn demos(&self) -> &[DemoInfo] {
        &self.demos
    }

    /// Sum of `num_samples`.
    pub fn total(&self) -> u64 {
        self.manifest.total()
    }

    /// The episode listed at position `i`.
    pub fn demo(&self, i: usize) -> Option<&DemoInfo> {
        self.demos.get(i)
    }

    /// Looks up a demo by name.
    pub fn find(&self, demo: &str) -> Result<&DemoInfo> {
        demo_index(demo)
            .and_then(|n| self.demos.binary_search_by_key(&n, |d| d.index).ok())
            .map(|i| &self.demos[i])
            .ok_or_else(|| DatasetError::UnknownDemo {
                path: self.path.clone(),
                demo: demo.to_string(),
            })
    }

    /// Metadata of the episode at position `i`.
    pub fn episode_meta(&self, i: usize) -> Option<&EpisodeMeta> {
        self.demos.get(i).map(|d| &d.meta)
    }

    /// Filter key names.
    pub fn mask_names(&self) -> Vec<String> {
        self.manifest.masks.keys().cloned().collect()
    }

    /// All filter keys.
    pub fn masks(&self) -> &BTreeMap<String, Vec<String>> {
        &self.manifest.masks
    }

    /// The demo names of filter key `name`.
    pub fn mask(&self, name: &str) -> Result<&[String]> {
        self.manifest
            .masks
            .get(name)
            .map(|v| v.as_slice())
            .ok_or_else(|| DatasetError::UnknownMask {
                path: self.path.clone(),
                name: name.to_string(),
                available: if self.manifest.masks.is_empty() {
                    "none".into()
                } else {
                    self.mask_names().join(", ")
                },
            })
    }

    /// Opens a demo's group. For a manifest the episode file is opened
    /// directly (same target as the external link, but with our file access
    /// settings, i.e. without HDF5 file locking).
    pub fn demo_group(&self, demo: &str) -> Result<DemoGroup> {
        let d = self.find(demo)?;
        match self.manifest.layout {
            Layout::Manifest => {
                let p = store::episode_file(&self.path, d.index);
                let f = store::open_hdf5(&p)?;
                let group = f
                    .group(store::EPISODE_GROUP)
                    .ctx(&p, "open episode group")?;
                Ok(DemoGroup {
                    group,
                    _file: Some(f),
                })
            }
            Layout::Packed => Ok(DemoGroup {
                group: self
                    .file
                    .group(&format!("data/{demo}"))
                    .ctx(&self.path, &format!("open data/{demo}"))?,
                _file: None,
            }),
        }
    }

    fn open_key(&self, demo: &str, key: &str) -> Result<hdf5::Dataset> {
        let g = self.demo_group(demo)?;
        g.dataset(key).map_err(|_| DatasetError::UnknownKey {
            path: self.path.clone(),
            demo: demo.to_string(),
            key: key.to_string(),
        })
    }

    /// Checks the shape of per-step key `key` (dataset `ds`) of a demo:
    /// within what the file stores (see [`MAX_ELEMENTS`](crate::MAX_ELEMENTS))
    /// and one row per step, as the index counts them. Returns it with its
    /// row width.
    fn step_key(
        &self,
        demo: &str,
        key: &str,
        ds: hdf5::Dataset,
    ) -> Result<(checked::Checked<'_>, usize)> {
        let ds = checked::check(ds, &self.path, &format!("data/{demo}/{key}"))?;
        let steps = self.find(demo)?.num_samples;
        if ds.shape.dims.is_empty() {
            return Err(ds.bad_shape("is a scalar, not one row per step"));
        }
        if ds.rows() != steps {
            return Err(DatasetError::RowMismatch {
                path: self.path.clone(),
                object: ds.object().to_string(),
                rows: ds.rows(),
                expected: steps,
                counted_by: format!("index/num_samples of {demo}"),
            });
        }
        let width = ds
            .shape
            .row_width()
            .ok_or_else(|| ds.bad_shape("has more elements than 64 bits can count"))?;
        Ok((ds, width))
    }

    /// Reads an f32 key of one demo (`actions`, `rewards`, `obs/eef_pose`, ...)
    /// as a matrix (1-D keys give one column). The key must have one row per
    /// step of the demo.
    pub fn read_key(&self, demo: &str, key: &str) -> Result<Matrix> {
        let (ds, cols) = self.step_key(demo, key, self.open_key(demo, key)?)?;
        Ok(Matrix::new(cols, ds.numbers::<f32>()?))
    }

    /// Reads a u8 key of one demo (`dones`, flags such as `tracking_stale`),
    /// one value per step.
    pub fn read_u8(&self, demo: &str, key: &str) -> Result<Vec<u8>> {
        self.step_key(demo, key, self.open_key(demo, key)?)?
            .0
            .numbers::<u8>()
    }

    /// Whether a demo has a key.
    pub fn has_key(&self, demo: &str, key: &str) -> bool {
        self.open_key(demo, key).is_ok()
    }

    /// Top-level dataset names of a demo (e.g. flags), sorted.
    pub fn keys(&self, demo: &str) -> Result<Vec<String>> {
        self.find(demo)?;
        let g = self.demo_group(demo)?;
        checked::dataset_names(&g, &self.path, &format!("data/{demo}"))
    }

    /// Observation keys and widths, read from the first demo (none if empty).
    pub fn obs_keys(&self) -> Result<Vec<ObsKeyInfo>> {
        let Some(first) = self.demos.first() else {
            return Ok(Vec::new());
        };
        let demo = &first.name;
        let object = format!("data/{demo}/obs");
        let dg = self.demo_group(demo)?;
        let g = checked::group(&dg, "obs", &self.path, &object)?;
        let mut out = Vec::new();
        for name in checked::dataset_names(&g, &self.path, &object)? {
            let key = format!("obs/{name}");
            let ds = g
                .dataset(&name)
                .ctx(&self.path, &format!("open data/{demo}/{key}"))?;
            let (_, dim) = self.step_key(demo, &key, ds)?;
            out.push(ObsKeyInfo { name, dim });
        }
        Ok(out)
    }

    /// Reads a whole episode back (raw actions, obs, flags, ...).
    pub fn read_episode(&self, demo: &str) -> Result<Episode> {
        let info = self.find(demo)?.clone();
        let mut ep = Episode {
            meta: Some(info.meta),
            actions_raw: self.read_key(demo, "actions_raw")?,
            rewards: self.read_key(demo, "rewards")?.data,
            dones: self.read_u8(demo, "dones")?,
            states: self.read_key(demo, "states")?,
            ..Default::default()
        };
        for group in ["obs", "next_obs"] {
            let object = format!("data/{demo}/{group}");
            let dg = self.demo_group(demo)?;
            let g = checked::group(&dg, group, &self.path, &object)?;
            for name in checked::member_names(&g, &self.path, &object)? {
                let m = self.read_key(demo, &format!("{group}/{name}"))?;
                if group == "obs" {
                    ep.obs.insert(name, m);
                } else {
                    ep.next_obs.insert(name, m);
                }
            }
        }
        if self.has_key(demo, "tracking") {
            ep.tracking = Some(self.read_key(demo, "tracking")?);
        }
        for k in self.keys(demo)? {
            if !crate::schema::RESERVED_KEYS.contains(&k.as_str()) {
                ep.flags.insert(k.clone(), self.read_u8(demo, &k)?);
            }
        }
        Ok(ep)
    }

    /// The underlying HDF5 file (for tools that need raw access).
    pub fn hdf5(&self) -> &hdf5::File {
        &self.file
    }

    pub(crate) fn manifest(&self) -> &Manifest {
        &self.manifest
    }
}
