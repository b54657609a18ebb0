//! HDF5 dataset → LeRobotDataset v3.0 directory.
use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    StringArray, UInt64Array,
};
use arrow_schema::{DataType, Field};

use super::{
    bad, batch, names, write_json, write_parquet, Extra, Feature, Info, StateKey, Stats,
    CHUNKS_SIZE, CODEBASE_VERSION, DATA_FILE_MB, DATA_PATH, QUANTILES, VIDEO_FILE_MB,
};
use crate::error::Ctx;
use crate::reader::Dataset;
use crate::schema::Episode;
use crate::{DatasetError, Result};

/// Options of [`export`].
#[derive(Debug, Clone, Default)]
pub struct ExportOptions {
    /// Export only the episodes of this filter key (default: all).
    pub filter_key: Option<String>,
    /// Frames per second written as `fps` and used for timestamps
    /// (default: the env args' control rate, which must then be whole).
    pub fps: Option<u32>,
    /// The task text of every episode (default: the env args' task name).
    pub task_text: Option<String>,
}

/// What [`export`] wrote.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ExportReport {
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: u64,
    /// Data Parquet files written.
    pub data_files: usize,
    /// LeRobot `splits` written (name → `start:end` episode range).
    pub splits: BTreeMap<String, String>,
    /// Per-step keys of the HDF5 episodes that LeRobot's layout does not carry
    /// (tracking frames, flags), not exported.
    pub not_exported: Vec<String>,
}

/// One frame column, accumulated over episodes.
#[derive(Debug, Clone)]
enum Col {
    /// `dim` float32 values per frame (a fixed-size list column).
    F32s { dim: usize, data: Vec<f32> },
    /// One float32 per frame.
    F32(Vec<f32>),
    /// One int64 per frame.
    I64(Vec<i64>),
    /// One boolean per frame.
    Bool(Vec<bool>),
}

impl Col {
    fn empty_like(&self) -> Col {
        match self {
            Col::F32s { dim, .. } => Col::F32s {
                dim: *dim,
                data: Vec::new(),
            },
            Col::F32(_) => Col::F32(Vec::new()),
            Col::I64(_) => Col::I64(Vec::new()),
            Col::Bool(_) => Col::Bool(Vec::new()),
        }
    }

    fn extend(&mut self, other: &Col) {
        match (self, other) {
            (Col::F32s { data, .. }, Col::F32s { data: o, .. }) => data.extend_from_slice(o),
            (Col::F32(v), Col::F32(o)) => v.extend_from_slice(o),
            (Col::I64(v), Col::I64(o)) => v.extend_from_slice(o),
            (Col::Bool(v), Col::Bool(o)) => v.extend_from_slice(o),
            _ => {}
        }
    }

    /// Bytes of column data (for the data file size limit).
    fn bytes(&self) -> usize {
        match self {
            Col::F32s { data, .. } => data.len() * 4,
            Col::F32(v) => v.len() * 4,
            Col::I64(v) => v.len() * 8,
            Col::Bool(v) => v.len(),
        }
    }

    fn stats(&self) -> Stats {
        match self {
            Col::F32s { dim, data } => {
                let v: Vec<f64> = data.iter().map(|&x| f64::from(x)).collect();
                Stats::of(&v, *dim)
            }
            Col::F32(v) => Stats::of(&v.iter().map(|&x| f64::from(x)).collect::<Vec<_>>(), 1),
            Col::I64(v) => Stats::of(&v.iter().map(|&x| x as f64).collect::<Vec<_>>(), 1),
            Col::Bool(v) => Stats::of(
                &v.iter()
                    .map(|&x| f64::from(u8::from(x)))
                    .collect::<Vec<_>>(),
                1,
            ),
        }
    }

    fn into_arrow(self, path: &Path) -> Result<ArrayRef> {
        Ok(match self {
            Col::F32s { dim, data } => {
                let item = Arc::new(Field::new("item", DataType::Float32, true));
                let values = Arc::new(Float32Array::from(data));
                let width = i32::try_from(dim)
                    .map_err(|_| bad(path, format!("feature width {dim} is too large")))?;
                Arc::new(
                    FixedSizeListArray::try_new(item, width, values, None)
                        .ctx(path, "build list column")?,
                )
            }
            Col::F32(v) => Arc::new(Float32Array::from(v)),
            Col::I64(v) => Arc::new(Int64Array::from(v)),
            Col::Bool(v) => Arc::new(BooleanArray::from(v)),
        })
    }
}

/// One frame feature: its name, `info.json` entry and the episode's column.
struct FeatureSpec {
    name: &'static str,
    feature: Feature,
}

fn float_feature(name: &'static str, dim: usize, labels: Option<Vec<String>>) -> FeatureSpec {
    FeatureSpec {
        name,
        feature: Feature {
            dtype: "float32".into(),
            shape: vec![dim as u64],
            names: labels.map(|l| l.into()),
        },
    }
}

fn scalar_feature(name: &'static str, dtype: &str) -> FeatureSpec {
    FeatureSpec {
        name,
        feature: Feature {
            dtype: dtype.into(),
            shape: vec![1],
            names: None,
        },
    }
}

/// Row-major concatenation of several matrices with equal row counts.
fn concat_rows(parts: &[&crate::Matrix], rows: usize) -> Vec<f32> {
    let width: usize = parts.iter().map(|m| m.cols).sum();
    let mut out = Vec::with_capacity(rows * width);
    for i in 0..rows {
        for m in parts {
            out.extend_from_slice(m.row(i));
        }
    }
    out
}

/// The data file currently being filled.
struct DataFile {
    chunk: u64,
    file: u64,
    cols: Vec<Col>,
}

/// Writes data file `f` of `specs` columns under `out`.
fn flush(out: &Path, specs: &[FeatureSpec], f: DataFile) -> Result<()> {
    let rel = DATA_PATH
        .replace("{chunk_index:03d}", &format!("{:03}", f.chunk))
        .replace("{file_index:03d}", &format!("{:03}", f.file));
    let dest = out.join(rel);
    if let Some(dir) = dest.parent() {
        fs::create_dir_all(dir).ctx(dir, "create folder")?;
    }
    let mut columns = Vec::with_capacity(specs.len());
    for (s, c) in specs.iter().zip(f.cols) {
        columns.push((s.name.to_string(), c.into_arrow(&dest)?));
    }
    write_parquet(&dest, &batch(&dest, columns)?)
}

/// Refuses an output folder that exists and is not empty.
fn refuse_existing(out: &Path) -> Result<()> {
    match fs::read_dir(out) {
        Ok(mut rd) => {
            if rd.next().is_some() {
                return Err(DatasetError::Exists {
                    path: out.to_path_buf(),
                });
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => Err(DatasetError::Exists {
            path: out.to_path_buf(),
        }),
        Err(e) => Err(e).ctx(out, "read folder"),
    }
}

/// Episode order and LeRobot splits: the selected episodes, those of the
/// train/valid filter keys (`train`/`valid`, or `K_train`/`K_valid` under
/// filter key K) first and in that order, so that each is one contiguous
/// `start:end` range as LeRobot's `splits` require.
fn order_and_splits(
    ds: &Dataset,
    selected: &[String],
    filter_key: Option<&str>,
) -> (Vec<String>, BTreeMap<String, String>) {
    let (tk, vk) = match filter_key {
        Some(k) => (format!("{k}_train"), format!("{k}_valid")),
        None => ("train".to_string(), "valid".to_string()),
    };
    let mut splits = BTreeMap::new();
    let (Ok(train), Ok(valid)) = (ds.mask(&tk), ds.mask(&vk)) else {
        splits.insert("train".to_string(), format!("0:{}", selected.len()));
        return (selected.to_vec(), splits);
    };
    let (train, valid): (BTreeSet<&String>, BTreeSet<&String>) =
        (train.iter().collect(), valid.iter().collect());
    let mut order: Vec<String> = selected
        .iter()
        .filter(|d| train.contains(d))
        .cloned()
        .collect();
    let a = order.len();
    order.extend(
        selected
            .iter()
            .filter(|d| valid.contains(d) && !train.contains(d))
            .cloned(),
    );
    let b = order.len();
    order.extend(
        selected
            .iter()
            .filter(|d| !train.contains(d) && !valid.contains(d))
            .cloned(),
    );
    splits.insert("train".to_string(), format!("0:{a}"));
    if b > a {
        splits.insert("valid".to_string(), format!("{a}:{b}"));
    }
    (order, splits)
}

/// Exports HDF5 dataset `data` as a LeRobotDataset v3.0 directory `out`
/// (which must not exist, or be empty). Every file is written to a
/// temporary name and renamed into place; `meta/info.json` comes last, so a
/// directory without it is an interrupted export.
pub fn export(data: &Path, out: &Path, opts: &ExportOptions) -> Result<ExportReport> {
    refuse_existing(out)?;
    let ds = Dataset::open(data)?;
    let env = ds.env_args().clone();
    let selected: Vec<String> = match &opts.filter_key {
        Some(k) => {
            let m: BTreeSet<&String> = ds.mask(k)?.iter().collect();
            ds.demos()
                .iter()
                .filter(|d| m.contains(&d.name))
                .map(|d| d.name.clone())
                .collect()
        }
        None => ds.demos().iter().map(|d| d.name.clone()).collect(),
    };
    if selected.is_empty() {
        return Err(DatasetError::Invalid(format!(
            "{}: no episodes to export",
            data.display()
        )));
    }
    let fps = match opts.fps {
        Some(0) => return Err(DatasetError::Invalid("--fps must be positive".into())),
        Some(f) => f,
        None => {
            let hz = env.env_kwargs.control_rate_hz;
            if !(hz >= 1.0 && hz.fract() == 0.0 && hz <= f64::from(u32::MAX)) {
                return Err(DatasetError::Invalid(format!(
                    "{}: control rate {hz} Hz is not a whole number of frames per second (pass --fps)",
                    data.display()
                )));
            }
            hz as u32
        }
    };
    let task = opts
        .task_text
        .clone()
        .unwrap_or_else(|| env.env_kwargs.task.clone());
    let (order, splits) = order_and_splits(&ds, &selected, opts.filter_key.as_deref());

    // The widths come from the first episode; every other must match.
    let first = ds.read_episode(&order[0])?;
    let state_keys: Vec<StateKey> = first
        .obs
        .iter()
        .map(|(k, m)| StateKey {
            key: k.clone(),
            dim: m.cols,
        })
        .collect();
    let state_dim: usize = state_keys.iter().map(|k| k.dim).sum();
    let state_names: Vec<String> = state_keys
        .iter()
        .flat_map(|k| {
            (0..k.dim).map(move |i| {
                if k.dim == 1 {
                    k.key.clone()
                } else {
                    format!("{}.{i}", k.key)
                }
            })
        })
        .collect();
    let layout = &env.env_kwargs.action_layout;
    let specs = vec![
        float_feature(names::STATE, state_dim, Some(state_names.clone())),
        float_feature(names::ENV_STATE, first.states.cols, None),
        float_feature(names::NEXT_STATE, state_dim, Some(state_names)),
        float_feature(names::ACTION, layout.len(), Some(layout.names.clone())),
        scalar_feature(names::REWARD, "float32"),
        scalar_feature(names::DONE, "bool"),
        scalar_feature(names::SUCCESS, "bool"),
        scalar_feature(names::TIMESTAMP, "float32"),
        scalar_feature(names::FRAME_INDEX, "int64"),
        scalar_feature(names::EPISODE_INDEX, "int64"),
        scalar_feature(names::INDEX, "int64"),
        scalar_feature(names::TASK_INDEX, "int64"),
    ];
    let mut not_exported = BTreeSet::new();
    let mut episodes = EpisodeRows::default();
    let mut stats_all: Vec<Vec<Stats>> = vec![Vec::new(); specs.len()];
    let mut cur: Option<DataFile> = None;
    let (mut chunk, mut file, mut data_files) = (0u64, 0u64, 0usize);
    let mut index = 0u64;
    let limit = (DATA_FILE_MB * 1024 * 1024) as usize;
    for (e, demo) in order.iter().enumerate() {
        let ep = if e == 0 {
            first.clone()
        } else {
            ds.read_episode(demo)?
        };
        if ep.tracking.is_some() {
            not_exported.insert("tracking".to_string());
        }
        not_exported.extend(ep.flags.keys().cloned());
        let cols = episode_columns(data, demo, &ep, &state_keys, &first, e, index, fps)?;
        let t = ep.len() as u64;
        let f = cur.get_or_insert_with(|| DataFile {
            chunk,
            file,
            cols: cols.iter().map(Col::empty_like).collect(),
        });
        for (acc, c) in f.cols.iter_mut().zip(&cols) {
            acc.extend(c);
        }
        let ep_stats: Vec<Stats> = cols.iter().map(Col::stats).collect();
        let meta = ep
            .meta
            .clone()
            .ok_or_else(|| DatasetError::Invalid(format!("{demo}: no metadata")))?;
        episodes.push(EpisodeRow {
            demo: demo.clone(),
            length: t,
            chunk: f.chunk,
            file: f.file,
            from: index,
            meta,
        });
        for (k, s) in ep_stats.into_iter().enumerate() {
            stats_all[k].push(s);
        }
        index += t;
        if f.cols.iter().map(Col::bytes).sum::<usize>() >= limit {
            if let Some(full) = cur.take() {
                flush(out, &specs, full)?;
            }
            data_files += 1;
            (chunk, file) = if file + 1 == CHUNKS_SIZE {
                (chunk + 1, 0)
            } else {
                (chunk, file + 1)
            };
        }
    }
    if let Some(f) = cur {
        flush(out, &specs, f)?;
        data_files += 1;
    }

    let meta_dir = out.join("meta");
    fs::create_dir_all(&meta_dir).ctx(&meta_dir, "create folder")?;
    let global: Vec<Stats> = stats_all.iter().map(|s| Stats::aggregate(s)).collect();
    let stats_json: serde_json::Map<String, serde_json::Value> = specs
        .iter()
        .zip(&global)
        .map(|(s, g)| (s.name.to_string(), g.to_json()))
        .collect();
    write_json(&meta_dir.join("stats.json"), &stats_json.into())?;
    write_tasks(&meta_dir.join("tasks.parquet"), &task)?;
    let ep_dir = meta_dir.join("episodes/chunk-000");
    fs::create_dir_all(&ep_dir).ctx(&ep_dir, "create folder")?;
    let ep_file = ep_dir.join("file-000.parquet");
    episodes.write(&ep_file, &task, &specs, &stats_all)?;

    // Filter keys as exported episode indices, for the import back.
    let position: BTreeMap<&String, u64> = order
        .iter()
        .enumerate()
        .map(|(i, d)| (d, i as u64))
        .collect();
    let masks = ds
        .masks()
        .iter()
        .map(|(k, v)| {
            let mut idx: Vec<u64> = v.iter().filter_map(|d| position.get(d).copied()).collect();
            idx.sort_unstable();
            (k.clone(), idx)
        })
        .collect();
    let info = Info {
        codebase_version: CODEBASE_VERSION.into(),
        robot_type: Some(env.env_kwargs.robot.clone()),
        total_episodes: order.len() as u64,
        total_frames: index,
        total_tasks: 1,
        chunks_size: CHUNKS_SIZE,
        data_files_size_in_mb: DATA_FILE_MB,
        video_files_size_in_mb: VIDEO_FILE_MB,
        fps: f64::from(fps),
        splits: splits.clone(),
        data_path: DATA_PATH.into(),
        video_path: None,
        features: specs
            .iter()
            .map(|s| (s.name.to_string(), s.feature.clone()))
            .collect(),
        dexbridge: Some(Extra {
            env_args: env,
            state_keys,
            masks,
        }),
    };
    let mut info_json = serde_json::to_value(&info)
        .map_err(|e| DatasetError::Invalid(format!("info.json: {e}")))?;
    // LeRobot reads `fps` as an integer.
    info_json["fps"] = fps.into();
    write_json(&meta_dir.join("info.json"), &info_json)?;
    tracing::info!(out = %out.display(), episodes = order.len(), frames = index, "exported");
    Ok(ExportReport {
        episodes: order.len(),
        frames: index,
        data_files,
        splits,
        not_exported: not_exported.into_iter().collect(),
    })
}

/// The frame columns of episode `e` (first frame at global `index`), in the
/// order of the export's feature list; its widths must match the first
/// episode's.
#[allow(clippy::too_many_arguments)]
fn episode_columns(
    data: &Path,
    demo: &str,
    ep: &Episode,
    state_keys: &[StateKey],
    first: &Episode,
    e: usize,
    index: u64,
    fps: u32,
) -> Result<Vec<Col>> {
    let t = ep.len();
    let same_obs = ep.obs.len() == state_keys.len()
        && state_keys
            .iter()
            .all(|k| ep.obs.get(&k.key).is_some_and(|m| m.cols == k.dim));
    if !same_obs || ep.states.cols != first.states.cols {
        return Err(DatasetError::Invalid(format!(
            "{}: {demo} has other observation keys, widths or state width than the first exported episode",
            data.display()
        )));
    }
    let obs: Vec<&crate::Matrix> = state_keys.iter().map(|k| &ep.obs[&k.key]).collect();
    let next: Vec<&crate::Matrix> = state_keys
        .iter()
        .filter_map(|k| ep.next_obs.get(&k.key))
        .collect();
    let success = ep.meta.as_ref().is_some_and(|m| m.success);
    let state_dim: usize = state_keys.iter().map(|k| k.dim).sum();
    Ok(vec![
        Col::F32s {
            dim: state_dim,
            data: concat_rows(&obs, t),
        },
        Col::F32s {
            dim: ep.states.cols,
            data: ep.states.data.clone(),
        },
        Col::F32s {
            dim: state_dim,
            data: concat_rows(&next, t),
        },
        Col::F32s {
            dim: ep.actions_raw.cols,
            data: ep.actions_raw.data.clone(),
        },
        Col::F32(ep.rewards.clone()),
        Col::Bool(ep.dones.iter().map(|&d| d != 0).collect()),
        Col::Bool((0..t).map(|i| success && i + 1 == t).collect()),
        Col::F32((0..t).map(|i| i as f32 / fps as f32).collect()),
        Col::I64((0..t as i64).collect()),
        Col::I64(vec![e as i64; t]),
        Col::I64((0..t as i64).map(|i| index as i64 + i).collect()),
        Col::I64(vec![0; t]),
    ])
}

/// `meta/tasks.parquet`: one row, `task_index` 0, the task text as the
/// pandas index (LeRobot reads it with `pd.read_parquet`).
fn write_tasks(dest: &Path, task: &str) -> Result<()> {
    let columns: Vec<(String, ArrayRef)> = vec![
        ("task_index".into(), Arc::new(Int64Array::from(vec![0i64]))),
        (
            "__index_level_0__".into(),
            Arc::new(StringArray::from(vec![task])),
        ),
    ];
    let pandas = serde_json::json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "dexbridge", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.0.0"
    });
    // pyarrow takes pandas' metadata from the Arrow schema stored in the file.
    let b = batch(dest, columns)?;
    let schema = b.schema().as_ref().clone().with_metadata(
        [("pandas".to_string(), pandas.to_string())]
            .into_iter()
            .collect::<std::collections::HashMap<_, _>>(),
    );
    let b = b
        .with_schema(Arc::new(schema))
        .ctx(dest, "attach pandas metadata")?;
    write_parquet(dest, &b)
}

/// One exported episode, for the episodes table.
struct EpisodeRow {
    demo: String,
    length: u64,
    chunk: u64,
    file: u64,
    from: u64,
    meta: crate::EpisodeMeta,
}

/// The episodes table being built.
#[derive(Default)]
struct EpisodeRows(Vec<EpisodeRow>);

impl EpisodeRows {
    fn push(&mut self, r: EpisodeRow) {
        self.0.push(r);
    }

    /// Writes `meta/episodes/chunk-000/file-000.parquet`: LeRobot's columns,
    /// `stats/<feature>/<stat>` per episode, and `dexbridge/*` metadata.
    fn write(
        &self,
        dest: &Path,
        task: &str,
        specs: &[FeatureSpec],
        stats: &[Vec<Stats>],
    ) -> Result<()> {
        let rows = &self.0;
        let i64s = |f: &dyn Fn(usize, &EpisodeRow) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from(
                rows.iter()
                    .enumerate()
                    .map(|(i, r)| f(i, r))
                    .collect::<Vec<_>>(),
            ))
        };
        let strs = |f: &dyn Fn(&EpisodeRow) -> &str| -> ArrayRef {
            Arc::new(StringArray::from(rows.iter().map(f).collect::<Vec<_>>()))
        };
        let mut tasks = ListBuilder::new(StringBuilder::new());
        let mut tags = ListBuilder::new(StringBuilder::new());
        for r in rows {
            tasks.values().append_value(task);
            tasks.append(true);
            for t in &r.meta.tags {
                tags.values().append_value(t);
            }
            tags.append(true);
        }
        let mut columns: Vec<(String, ArrayRef)> = vec![
            ("episode_index".into(), i64s(&|i, _| i as i64)),
            ("tasks".into(), Arc::new(tasks.finish())),
            ("length".into(), i64s(&|_, r| r.length as i64)),
            ("data/chunk_index".into(), i64s(&|_, r| r.chunk as i64)),
            ("data/file_index".into(), i64s(&|_, r| r.file as i64)),
            ("dataset_from_index".into(), i64s(&|_, r| r.from as i64)),
            (
                "dataset_to_index".into(),
                i64s(&|_, r| (r.from + r.length) as i64),
            ),
            ("meta/episodes/chunk_index".into(), i64s(&|_, _| 0)),
            ("meta/episodes/file_index".into(), i64s(&|_, _| 0)),
        ];
        for (s, per_ep) in specs.iter().zip(stats) {
            let list = |f: &dyn Fn(&Stats) -> &Vec<f64>| -> ArrayRef {
                let mut b = ListBuilder::new(Float64Builder::new());
                for st in per_ep {
                    b.values().append_slice(f(st));
                    b.append(true);
                }
                Arc::new(b.finish())
            };
            let p = |stat: &str| format!("stats/{}/{stat}", s.name);
            columns.push((p("min"), list(&|st| &st.min)));
            columns.push((p("max"), list(&|st| &st.max)));
            columns.push((p("mean"), list(&|st| &st.mean)));
            columns.push((p("std"), list(&|st| &st.std)));
            let mut count = ListBuilder::new(Int64Builder::new());
            for st in per_ep {
                count.values().append_value(st.count as i64);
                count.append(true);
            }
            columns.push((p("count"), Arc::new(count.finish())));
            for (k, (name, _)) in QUANTILES.iter().enumerate() {
                columns.push((p(name), list(&|st| &st.quantiles[k])));
            }
        }
        columns.extend([
            ("dexbridge/demo".to_string(), strs(&|r| &r.demo)),
            (
                "dexbridge/source".to_string(),
                strs(&|r| r.meta.source.as_str()),
            ),
            (
                "dexbridge/seed".to_string(),
                Arc::new(UInt64Array::from(
                    rows.iter().map(|r| r.meta.seed).collect::<Vec<_>>(),
                )) as ArrayRef,
            ),
            (
                "dexbridge/operator".to_string(),
                strs(&|r| &r.meta.operator),
            ),
            ("dexbridge/created".to_string(), strs(&|r| &r.meta.created)),
            (
                "dexbridge/duration_s".to_string(),
                Arc::new(Float64Array::from(
                    rows.iter().map(|r| r.meta.duration_s).collect::<Vec<_>>(),
                )) as ArrayRef,
            ),
            ("dexbridge/tags".to_string(), Arc::new(tags.finish())),
        ]);
        write_parquet(dest, &batch(dest, columns)?)
    }
}
