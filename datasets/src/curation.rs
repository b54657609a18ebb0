//! Curation: summaries, filter keys, trajectory-wise splits, merge, tags and
//! pack. Nothing here deletes or rewrites recorded episode data: edits touch
//! the manifest (masks, index) and, for tags, the episode's attributes, each
//! through an atomic replace, so an interrupted command leaves the file as it was.
use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::Ctx;
use crate::reader::{Dataset, DemoInfo, ObsKeyInfo};
use crate::schema::{demo_index, demo_name, valid_name, Source};
use crate::store::{self, Layout, Manifest, TmpGuard, WriterLock, EPISODE_GROUP};
use crate::{DatasetError, Result, FORMAT_VERSION};

/// Which episodes a filter key selects; all given conditions must hold.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FilterSpec {
    /// Only successful episodes.
    pub success_only: bool,
    /// At least this many steps.
    pub min_len: Option<u64>,
    /// At most this many steps.
    pub max_len: Option<u64>,
    /// Only this source.
    pub source: Option<Source>,
    /// Only episodes with this tag.
    pub tag: Option<String>,
    /// No episode with this tag.
    pub exclude_tag: Option<String>,
}

impl FilterSpec {
    /// Whether an episode passes.
    pub fn matches(&self, d: &DemoInfo) -> bool {
        (!self.success_only || d.meta.success)
            && self.min_len.is_none_or(|m| d.num_samples >= m)
            && self.max_len.is_none_or(|m| d.num_samples <= m)
            && self.source.is_none_or(|s| d.meta.source == s)
            && self.tag.as_ref().is_none_or(|t| d.meta.tags.contains(t))
            && self
                .exclude_tag
                .as_ref()
                .is_none_or(|t| !d.meta.tags.contains(t))
    }

    /// Names of the passing episodes, in order.
    pub fn select(&self, demos: &[DemoInfo]) -> Vec<String> {
        demos
            .iter()
            .filter(|d| self.matches(d))
            .map(|d| d.name.clone())
            .collect()
    }
}

/// Length statistics in steps.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct LenStats {
    /// Shortest.
    pub min: u64,
    /// Longest.
    pub max: u64,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
}

/// What `dataset info` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Info {
    /// The file.
    pub path: String,
    /// `manifest` or `packed`.
    pub layout: String,
    /// Format version.
    pub format_version: u32,
    /// Environment name.
    pub env_name: String,
    /// Task.
    pub task: String,
    /// Robot.
    pub robot: String,
    /// Control rate, Hz.
    pub control_rate_hz: f64,
    /// Number of episodes.
    pub episodes: usize,
    /// Number of steps (`total`).
    pub steps: u64,
    /// Fraction of successful episodes (0 when empty).
    pub success_rate: f64,
    /// Episode length statistics.
    pub length: LenStats,
    /// Total recorded duration, seconds.
    pub duration_s: f64,
    /// Episodes per source.
    pub sources: BTreeMap<String, usize>,
    /// Episodes per tag.
    pub tags: BTreeMap<String, usize>,
    /// Action component names.
    pub action_names: Vec<String>,
    /// Per-component minimum of the normalised actions.
    pub action_min: Vec<f32>,
    /// Per-component maximum of the normalised actions.
    pub action_max: Vec<f32>,
    /// Filter keys and their episode counts.
    pub filter_keys: BTreeMap<String, usize>,
    /// Observation keys and widths.
    pub obs_keys: Vec<ObsKeyInfo>,
}

/// Summarises an open dataset (reads the index, and one demo for obs shapes).
pub fn info(ds: &Dataset) -> Result<Info> {
    let demos = ds.demos();
    let mut lens: Vec<u64> = demos.iter().map(|d| d.num_samples).collect();
    lens.sort_unstable();
    let n = lens.len();
    let length = if n == 0 {
        LenStats::default()
    } else {
        LenStats {
            min: lens[0],
            max: lens[n - 1],
            mean: lens.iter().sum::<u64>() as f64 / n as f64,
            median: if n % 2 == 1 {
                lens[n / 2] as f64
            } else {
                (lens[n / 2 - 1] + lens[n / 2]) as f64 / 2.0
            },
        }
    };
    let env = ds.env_args();
    let a = env.env_kwargs.action_layout.len();
    let mut amin = vec![f32::INFINITY; a];
    let mut amax = vec![f32::NEG_INFINITY; a];
    let mut sources = BTreeMap::new();
    let mut tags = BTreeMap::new();
    for d in demos {
        for j in 0..a.min(d.action_min.len()).min(d.action_max.len()) {
            amin[j] = amin[j].min(d.action_min[j]);
            amax[j] = amax[j].max(d.action_max[j]);
        }
        *sources.entry(d.meta.source.to_string()).or_insert(0) += 1;
        for t in &d.meta.tags {
            *tags.entry(t.clone()).or_insert(0) += 1;
        }
    }
    if n == 0 {
        amin.fill(0.0);
        amax.fill(0.0);
    }
    Ok(Info {
        path: ds.path().display().to_string(),
        layout: match ds.layout() {
            Layout::Manifest => "manifest".into(),
            Layout::Packed => "packed".into(),
        },
        format_version: FORMAT_VERSION,
        env_name: env.env_name.clone(),
        task: env.env_kwargs.task.clone(),
        robot: env.env_kwargs.robot.clone(),
        control_rate_hz: env.env_kwargs.control_rate_hz,
        episodes: n,
        steps: ds.total(),
        success_rate: if n == 0 {
            0.0
        } else {
            demos.iter().filter(|d| d.meta.success).count() as f64 / n as f64
        },
        length,
        duration_s: demos.iter().map(|d| d.meta.duration_s).sum(),
        sources,
        tags,
        action_names: env.env_kwargs.action_layout.names.clone(),
        action_min: amin,
        action_max: amax,
        filter_keys: ds
            .masks()
            .iter()
            .map(|(k, v)| (k.clone(), v.len()))
            .collect(),
        obs_keys: ds.obs_keys()?,
    })
}

/// Runs `f` on the manifest under the writer lock and writes the result
/// atomically. `tags_of` names a demo whose tags must be mirrored.
fn edit<R>(path: &Path, f: impl FnOnce(&mut Manifest) -> Result<(R, Option<u64>)>) -> Result<R> {
    let (_, m) = store::load(path)?;
    let _lock = WriterLock::acquire(path, m.layout)?;
    let (_, mut m) = store::load(path)?;
    store::recover(path, &mut m)?;
    let (r, tag_demo) = f(&mut m)?;
    match m.layout {
        Layout::Manifest => {
            if let Some(n) = tag_demo {
                mirror_tags(&store::episode_file(path, n), &m, n)?;
            }
            store::write_manifest(path, &m)?;
        }
        Layout::Packed => rewrite_packed(path, &m, tag_demo)?,
    }
    Ok(r)
}

fn tags_of(m: &Manifest, n: u64) -> Vec<String> {
    m.rows
        .iter()
        .find(|r| r.demo == n)
        .map(|r| r.meta.tags.clone())
        .unwrap_or_default()
}

/// Rewrites the `tags` attribute of an episode file by copy, edit, atomic rename.
fn mirror_tags(file: &Path, m: &Manifest, n: u64) -> Result<()> {
    let tmp = store::tmp_sibling(file);
    let mut guard = TmpGuard(Some(tmp.clone()));
    fs::copy(file, &tmp).ctx(file, "copy episode file")?;
    {
        let f = store::open_h5(&tmp, true).ctx(&tmp, "open copy")?;
        let g = f.group(EPISODE_GROUP).ctx(&tmp, "open episode group")?;
        store::write_tags_attr(&g, &tags_of(m, n)).ctx(&tmp, "write tags")?;
        drop(g);
        f.close().ctx(&tmp, "close copy")?;
    }
    store::commit(&tmp, file)?;
    guard.disarm();
    Ok(())
}

/// Rewrites index and masks (and one demo's tags) of a packed file by copy,
/// edit, atomic rename.
fn rewrite_packed(path: &Path, m: &Manifest, tag_demo: Option<u64>) -> Result<()> {
    let tmp = store::tmp_sibling(path);
    let mut guard = TmpGuard(Some(tmp.clone()));
    fs::copy(path, &tmp).ctx(path, "copy dataset")?;
    {
        let f = store::open_h5(&tmp, true).ctx(&tmp, "open copy")?;
        let w = || -> hdf5::Result<()> {
            f.unlink("index")?;
            if f.link_exists("mask") {
                f.unlink("mask")?;
            }
            store::write_index(&f, m)?;
            store::write_masks(&f, m)?;
            if let Some(n) = tag_demo {
                let g = f.group(&format!("data/{}", demo_name(n)))?;
                store::write_tags_attr(&g, &tags_of(m, n))?;
            }
            Ok(())
        };
        w().ctx(&tmp, "rewrite metadata")?;
        f.close().ctx(&tmp, "close copy")?;
    }
    store::commit(&tmp, path)?;
    guard.disarm();
    Ok(())
}

/// Checks a filter key name.
fn check_mask_name(name: &str) -> Result<()> {
    if !valid_name(name) {
        return Err(DatasetError::Invalid(format!(
            "filter key name {name:?} must be 1-64 letters, digits, '_', '-' or '.'"
        )));
    }
    Ok(())
}

/// Writes `mask/<name>` with the episodes passing `spec`; returns them.
pub fn filter(path: &Path, name: &str, spec: &FilterSpec) -> Result<Vec<String>> {
    check_mask_name(name)?;
    edit(path, |m| {
        let demos: Vec<DemoInfo> = m.rows.iter().map(DemoInfo::from).collect();
        let sel = spec.select(&demos);
        m.masks.insert(name.to_string(), sel.clone());
        Ok((sel, None))
    })
}

/// Writes `mask/<name>` with the given demo names (each must exist).
pub fn write_mask(path: &Path, name: &str, demos: &[String]) -> Result<()> {
    write_masks(path, &[(name.to_string(), demos.to_vec())])
}

/// Writes several filter keys in one atomic edit (e.g. a train/valid pair).
pub fn write_masks(path: &Path, masks: &[(String, Vec<String>)]) -> Result<()> {
    for (name, _) in masks {
        check_mask_name(name)?;
    }
    edit(path, |m| {
        let have: BTreeSet<u64> = m.rows.iter().map(|r| r.demo).collect();
        for (name, demos) in masks {
            let mut v: Vec<(u64, String)> = Vec::new();
            for d in demos {
                match demo_index(d) {
                    Some(n) if have.contains(&n) => v.push((n, d.clone())),
                    _ => {
                        return Err(DatasetError::UnknownDemo {
                            path: path.to_path_buf(),
                            demo: d.clone(),
                        })
                    }
                }
            }
            v.sort();
            v.dedup();
            m.masks
                .insert(name.clone(), v.into_iter().map(|(_, s)| s).collect());
        }
        Ok(((), None))
    })
}

/// The outcome of [`split`].
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Split {
    /// Name of the training filter key.
    pub train_key: String,
    /// Name of the validation filter key.
    pub valid_key: String,
    /// Training demos, sorted by integer.
    pub train: Vec<String>,
    /// Validation demos, sorted by integer.
    pub valid: Vec<String>,
}

/// SplitMix64: a tiny, stable PRNG so splits reproduce across versions.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// Chooses a trajectory-wise split of `demos` (no file access): deterministic
/// in `seed`, disjoint, each side non-empty.
pub fn choose_split(
    demos: &[String],
    val_ratio: f64,
    seed: u64,
) -> Result<(Vec<String>, Vec<String>)> {
    if !(val_ratio.is_finite() && val_ratio > 0.0 && val_ratio < 1.0) {
        return Err(DatasetError::Invalid(format!(
            "validation ratio {val_ratio} is outside (0, 1)"
        )));
    }
    let n = demos.len();
    if n < 2 {
        return Err(DatasetError::Invalid(format!(
            "a split needs at least 2 episodes, have {n}"
        )));
    }
    let mut sorted: Vec<(u64, String)> = demos
        .iter()
        .map(|d| (demo_index(d).unwrap_or(u64::MAX), d.clone()))
        .collect();
    sorted.sort();
    let mut rng = SplitMix(seed);
    for i in (1..n).rev() {
        let j = (rng.next() % (i as u64 + 1)) as usize;
        sorted.swap(i, j);
    }
    let n_val = ((n as f64 * val_ratio).round() as usize).clamp(1, n - 1);
    let mut valid: Vec<(u64, String)> = sorted[..n_val].to_vec();
    let mut train: Vec<(u64, String)> = sorted[n_val..].to_vec();
    valid.sort();
    train.sort();
    Ok((
        train.into_iter().map(|x| x.1).collect(),
        valid.into_iter().map(|x| x.1).collect(),
    ))
}

/// Writes `mask/train` and `mask/valid` (or `KEY_train`/`KEY_valid` when
/// splitting the episodes of filter key `KEY`).
pub fn split(path: &Path, val_ratio: f64, seed: u64, filter_key: Option<&str>) -> Result<Split> {
    // Validate the ratio before touching anything.
    if !(val_ratio.is_finite() && val_ratio > 0.0 && val_ratio < 1.0) {
        return Err(DatasetError::Invalid(format!(
            "validation ratio {val_ratio} is outside (0, 1)"
        )));
    }
    edit(path, |m| {
        let base: Vec<String> = match filter_key {
            None => m.rows.iter().map(|r| demo_name(r.demo)).collect(),
            Some(k) => m
                .masks
                .get(k)
                .cloned()
                .ok_or_else(|| DatasetError::UnknownMask {
                    path: path.to_path_buf(),
                    name: k.to_string(),
                    available: if m.masks.is_empty() {
                        "none".into()
                    } else {
                        m.masks.keys().cloned().collect::<Vec<_>>().join(", ")
                    },
                })?,
        };
        let (train, valid) = choose_split(&base, val_ratio, seed)?;
        let (tk, vk) = match filter_key {
            None => ("train".to_string(), "valid".to_string()),
            Some(k) => (format!("{k}_train"), format!("{k}_valid")),
        };
        check_mask_name(&tk)?;
        check_mask_name(&vk)?;
        m.masks.insert(tk.clone(), train.clone());
        m.masks.insert(vk.clone(), valid.clone());
        Ok((
            Split {
                train_key: tk,
                valid_key: vk,
                train,
                valid,
            },
            None,
        ))
    })
}

/// Adds and removes tags of demo `n`; returns its tags afterwards.
pub fn tag(path: &Path, n: u64, add: &[String], remove: &[String]) -> Result<Vec<String>> {
    for t in add {
        if t.is_empty() || t.len() > 64 || t.chars().any(char::is_control) {
            return Err(DatasetError::Invalid(format!(
                "tag {t:?} must be 1-64 printable characters"
            )));
        }
    }
    edit(path, |m| {
        let row =
            m.rows
                .iter_mut()
                .find(|r| r.demo == n)
                .ok_or_else(|| DatasetError::UnknownDemo {
                    path: path.to_path_buf(),
                    demo: demo_name(n),
                })?;
        for t in add {
            if !row.meta.tags.contains(t) {
                row.meta.tags.push(t.clone());
            }
        }
        row.meta.tags.retain(|t| !remove.contains(t));
        Ok((row.meta.tags.clone(), Some(n)))
    })
}

/// The first difference between two env args, if any.
pub fn env_args_difference(a: &crate::EnvArgs, b: &crate::EnvArgs) -> Option<String> {
    if a.env_name != b.env_name {
        return Some(format!("env_name {:?} vs {:?}", a.env_name, b.env_name));
    }
    if a.env_type != b.env_type {
        return Some(format!("env type {} vs {}", a.env_type, b.env_type));
    }
    let (ka, kb) = (
        serde_json::to_value(&a.env_kwargs).unwrap_or_default(),
        serde_json::to_value(&b.env_kwargs).unwrap_or_default(),
    );
    if let (Some(oa), Some(ob)) = (ka.as_object(), kb.as_object()) {
        let keys: BTreeSet<&String> = oa.keys().chain(ob.keys()).collect();
        for k in keys {
            if oa.get(k) != ob.get(k) {
                let show = |v: Option<&serde_json::Value>| {
                    let s = v.map(|v| v.to_string()).unwrap_or_else(|| "absent".into());
                    if s.len() > 60 {
                        format!(
                            "{}...",
                            &s[..s.char_indices().nth(57).map(|c| c.0).unwrap_or(s.len())]
                        )
                    } else {
                        s
                    }
                };
                return Some(format!(
                    "env_kwargs.{k} differs: {} vs {}",
                    show(oa.get(k)),
                    show(ob.get(k))
                ));
            }
        }
    }
    None
}

/// Copies demo group `src` into a new episode file at `dest` (atomically),
/// with `tags` as its tags attribute.
fn copy_episode(src: &hdf5::Group, dest: &Path, tags: &[String]) -> Result<()> {
    let tmp = store::tmp_sibling(dest);
    let mut guard = TmpGuard(Some(tmp.clone()));
    {
        let f = store::create_h5(&tmp).ctx(&tmp, "create episode file")?;
        let w = || -> hdf5::Result<()> {
            store::write_attr(&f, store::VERSION_ATTR, &FORMAT_VERSION)?;
            store::write_str_attr(&f, store::KIND_ATTR, "episode")?;
            src.copy_to(&f, EPISODE_GROUP)?;
            store::write_tags_attr(&f.group(EPISODE_GROUP)?, tags)
        };
        w().ctx(&tmp, "copy episode")?;
        f.close().ctx(&tmp, "close episode file")?;
    }
    store::commit(&tmp, dest)?;
    guard.disarm();
    Ok(())
}

/// The outcome of [`merge`].
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct MergeReport {
    /// Episodes written.
    pub episodes: usize,
    /// Steps written.
    pub steps: u64,
    /// Per input: (path, first new demo number, episode count).
    pub inputs: Vec<(String, u64, usize)>,
}

fn refuse_existing(out: &Path) -> Result<()> {
    if out.exists() {
        return Err(DatasetError::Exists {
            path: out.to_path_buf(),
        });
    }
    Ok(())
}

/// Merges datasets into a new manifest dataset `out`, renumbering episodes
/// in input order; filter keys are carried over (renamed, same-name keys
/// united). Refuses inputs whose env args differ.
pub fn merge(inputs: &[PathBuf], out: &Path) -> Result<MergeReport> {
    if inputs.is_empty() {
        return Err(DatasetError::Invalid(
            "merge needs at least one input".into(),
        ));
    }
    refuse_existing(out)?;
    let side = store::sidecar_dir(out);
    refuse_existing(&side)?;
    let sets: Vec<Dataset> = inputs.iter().map(Dataset::open).collect::<Result<_>>()?;
    let first = &sets[0];
    for (ds, p) in sets.iter().zip(inputs).skip(1) {
        if let Some(reason) = env_args_difference(first.env_args(), ds.env_args()) {
            return Err(DatasetError::Incompatible {
                a: inputs[0].clone(),
                b: p.clone(),
                reason,
            });
        }
    }
    let _lock = WriterLock::acquire(out, Layout::Manifest)?;
    let mut m = Manifest::new(first.env_args().clone());
    m.env_args_json = first.env_args_json().to_string();
    let mut report = MergeReport {
        episodes: 0,
        steps: 0,
        inputs: Vec::new(),
    };
    let mut next = 0u64;
    for (ds, p) in sets.iter().zip(inputs) {
        let start = next;
        let mut rename = BTreeMap::new();
        for d in ds.demos() {
            let src = ds.demo_group(&d.name)?;
            copy_episode(&src, &store::episode_file(out, next), &d.meta.tags)?;
            let row = ds
                .manifest()
                .rows
                .iter()
                .find(|r| r.demo == d.index)
                .cloned()
                .ok_or_else(|| DatasetError::UnknownDemo {
                    path: p.clone(),
                    demo: d.name.clone(),
                })?;
            rename.insert(d.name.clone(), demo_name(next));
            m.insert(store::IndexRow { demo: next, ..row });
            report.steps += d.num_samples;
            next += 1;
        }
        for (k, v) in ds.masks() {
            let e = m.masks.entry(k.clone()).or_default();
            e.extend(v.iter().filter_map(|d| rename.get(d).cloned()));
        }
        report
            .inputs
            .push((p.display().to_string(), start, ds.demos().len()));
    }
    report.episodes = next as usize;
    store::write_manifest(out, &m)?;
    Ok(report)
}

/// Writes a self-contained copy of a dataset (demos inline, same layout) to `out`.
pub fn pack(path: &Path, out: &Path) -> Result<()> {
    refuse_existing(out)?;
    let ds = Dataset::open(path)?;
    let mut m = ds.manifest().clone();
    m.layout = Layout::Packed;
    let tmp = store::tmp_sibling(out);
    let mut guard = TmpGuard(Some(tmp.clone()));
    {
        let f = store::create_h5(&tmp).ctx(&tmp, "create packed file")?;
        let data = store::write_meta_groups(&f, &m).ctx(&tmp, "pack")?;
        for r in &m.rows {
            let name = demo_name(r.demo);
            let src = ds.demo_group(&name)?;
            let w = || -> hdf5::Result<()> {
                src.copy_to(&data, &name)?;
                store::write_tags_attr(&data.group(&name)?, &r.meta.tags)
            };
            w().ctx(&tmp, &format!("pack {name}"))?;
        }
        drop(data);
        f.close().ctx(&tmp, "close packed file")?;
    }
    store::commit(&tmp, out)?;
    guard.disarm();
    Ok(())
}
