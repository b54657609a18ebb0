//! LeRobotDataset v3.0 directory → HDF5 dataset (state/action datasets).
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type, UInt64Type};
use arrow_array::{Array, ArrayRef, GenericListArray, OffsetSizeTrait, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::{bad, names, Info, CODEBASE_VERSION};
use crate::error::Ctx;
use crate::recorder::Recorder;
use crate::schema::{demo_name, ActionLayout, EnvArgs, Episode, EpisodeMeta, Matrix, Source};
use crate::{curation, DatasetError, Result};

/// Episodes handed to the recorder per manifest rewrite.
const BATCH_EPISODES: usize = 64;

/// What [`import`] wrote.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ImportReport {
    /// Episodes written.
    pub episodes: usize,
    /// Steps written.
    pub steps: u64,
    /// Filter keys written, with their episode counts.
    pub filter_keys: BTreeMap<String, usize>,
}

/// The features import understands; any other is refused by name.
const KNOWN: &[&str] = &[
    names::STATE,
    names::ENV_STATE,
    names::NEXT_STATE,
    names::ACTION,
    names::REWARD,
    names::DONE,
    names::SUCCESS,
    names::TIMESTAMP,
    names::FRAME_INDEX,
    names::EPISODE_INDEX,
    names::INDEX,
    names::TASK_INDEX,
];

/// Reads and checks `meta/info.json`: version 3.0, no camera features,
/// nothing but the features of [`KNOWN`], and `observation.state` and `action`.
fn read_info(dir: &Path) -> Result<Info> {
    let p = dir.join("meta/info.json");
    let text = match fs::read_to_string(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(bad(
                dir,
                "not a LeRobotDataset (no meta/info.json; an interrupted export leaves none)",
            ))
        }
        Err(e) => return Err(e).ctx(&p, "read"),
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(&p, format!("not JSON: {e}")))?;
    let version = v["codebase_version"].as_str().unwrap_or("none");
    if !version.starts_with("v3.") {
        return Err(bad(
            dir,
            format!(
                "LeRobotDataset {version}; this build reads {CODEBASE_VERSION} (convert it with lerobot's convert_dataset_v21_to_v30)"
            ),
        ));
    }
    let info: Info = serde_json::from_value(v).map_err(|e| bad(&p, e.to_string()))?;
    let cameras: Vec<String> = info
        .features
        .iter()
        .filter(|(_, f)| f.dtype == "video" || f.dtype == "image")
        .map(|(k, f)| format!("{k} ({})", f.dtype))
        .collect();
    if !cameras.is_empty() {
        return Err(bad(
            dir,
            format!(
                "cannot import camera features (dexbridge datasets are state-only): {}",
                cameras.join(", ")
            ),
        ));
    }
    let unknown: Vec<String> = info
        .features
        .iter()
        .filter(|(k, _)| !KNOWN.contains(&k.as_str()))
        .map(|(k, f)| format!("{k} ({} {:?})", f.dtype, f.shape))
        .collect();
    if !unknown.is_empty() {
        return Err(bad(
            dir,
            format!(
                "cannot import features other than {}: {}",
                KNOWN.join(", "),
                unknown.join(", ")
            ),
        ));
    }
    for need in [names::STATE, names::ACTION] {
        match info.features.get(need) {
            Some(f) if f.shape.len() == 1 && f.shape[0] > 0 => {}
            Some(f) => {
                return Err(bad(
                    dir,
                    format!(
                        "feature {need} has shape {:?}, expected one dimension",
                        f.shape
                    ),
                ))
            }
            None => return Err(bad(dir, format!("no feature {need}"))),
        }
    }
    if info.fps.is_nan() || info.fps <= 0.0 {
        return Err(bad(&p, format!("fps {} is not positive", info.fps)));
    }
    Ok(info)
}

/// The Parquet files of a `*/*.parquet` folder tree, sorted.
fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let rd = match fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(e).ctx(dir, "list folder"),
    };
    for chunk in rd {
        let chunk = chunk.ctx(dir, "list folder")?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in fs::read_dir(&chunk).ctx(&chunk, "list folder")? {
            let f = f.ctx(&chunk, "list folder")?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Reads every record batch of a Parquet file.
fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    let f = fs::File::open(path).ctx(path, "open")?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .ctx(path, "read Parquet footer")?
        .with_batch_size(16 * 1024)
        .build()
        .ctx(path, "read Parquet")?;
    reader.map(|b| b.ctx(path, "read Parquet rows")).collect()
}

/// Column `name` of a batch, if present.
fn column<'a>(b: &'a RecordBatch, name: &str) -> Option<&'a ArrayRef> {
    b.schema().index_of(name).ok().map(|i| b.column(i))
}

fn no_nulls(path: &Path, name: &str, a: &dyn Array) -> Result<()> {
    if a.null_count() > 0 {
        return Err(bad(path, format!("column {name} has null values")));
    }
    Ok(())
}

/// A list column's values and each row's (start, length) in them.
fn list_spans<O: OffsetSizeTrait>(l: &GenericListArray<O>) -> (ArrayRef, Vec<(usize, usize)>) {
    let spans = l
        .offsets()
        .windows(2)
        .map(|w| (w[0].as_usize(), (w[1] - w[0]).as_usize()))
        .collect();
    (l.values().clone(), spans)
}

/// A column of `dim`-wide float vectors (fixed-size or variable lists of
/// float32 or float64), row-major.
fn float_rows(path: &Path, name: &str, a: &ArrayRef, dim: usize) -> Result<Vec<f32>> {
    no_nulls(path, name, a.as_ref())?;
    let (values, offsets): (ArrayRef, Vec<(usize, usize)>) = match a.data_type() {
        DataType::FixedSizeList(_, n) => {
            let l = a.as_fixed_size_list();
            let n = *n as usize;
            let o = (0..l.len()).map(|i| (l.value_offset_at(i), n)).collect();
            (l.values().clone(), o)
        }
        DataType::List(_) => list_spans(a.as_list::<i32>()),
        DataType::LargeList(_) => list_spans(a.as_list::<i64>()),
        t => {
            return Err(bad(
                path,
                format!("column {name} is {t}, expected a list of floats"),
            ))
        }
    };
    no_nulls(path, name, values.as_ref())?;
    let flat: Vec<f32> = match values.data_type() {
        DataType::Float32 => values.as_primitive::<Float32Type>().values().to_vec(),
        DataType::Float64 => values
            .as_primitive::<Float64Type>()
            .values()
            .iter()
            .map(|&v| v as f32)
            .collect(),
        t => {
            return Err(bad(
                path,
                format!("column {name} holds {t}, expected floats"),
            ))
        }
    };
    let mut out = Vec::with_capacity(offsets.len() * dim);
    for (start, len) in offsets {
        if len != dim {
            return Err(bad(
                path,
                format!("column {name} has a row of {len} values, expected {dim}"),
            ));
        }
        out.extend_from_slice(&flat[start..start + len]);
    }
    Ok(out)
}

/// A column of scalars as f64 (floats, integers or booleans).
fn scalars(path: &Path, name: &str, a: &ArrayRef) -> Result<Vec<f64>> {
    no_nulls(path, name, a.as_ref())?;
    Ok(match a.data_type() {
        DataType::Float32 => a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| f64::from(v))
            .collect(),
        DataType::Float64 => a.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Int64 => a
            .as_primitive::<Int64Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Int32 => a
            .as_primitive::<Int32Type>()
            .values()
            .iter()
            .map(|&v| f64::from(v))
            .collect(),
        DataType::UInt64 => a
            .as_primitive::<UInt64Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Boolean => {
            let b = a.as_boolean();
            (0..b.len())
                .map(|i| f64::from(u8::from(b.value(i))))
                .collect()
        }
        t => return Err(bad(path, format!("column {name} is {t}, expected numbers"))),
    })
}

/// A column of strings.
fn strings(path: &Path, name: &str, a: &ArrayRef) -> Result<Vec<String>> {
    no_nulls(path, name, a.as_ref())?;
    match a.data_type() {
        DataType::Utf8 => Ok(a
            .as_string::<i32>()
            .iter()
            .map(|s| s.unwrap_or("").to_string())
            .collect()),
        DataType::LargeUtf8 => Ok(a
            .as_string::<i64>()
            .iter()
            .map(|s| s.unwrap_or("").to_string())
            .collect()),
        t => Err(bad(path, format!("column {name} is {t}, expected strings"))),
    }
}

/// A column of string lists.
fn string_lists(path: &Path, name: &str, a: &ArrayRef) -> Result<Vec<Vec<String>>> {
    no_nulls(path, name, a.as_ref())?;
    let l = match a.data_type() {
        DataType::List(_) => a.as_list::<i32>(),
        t => {
            return Err(bad(
                path,
                format!("column {name} is {t}, expected lists of strings"),
            ))
        }
    };
    (0..l.len())
        .map(|i| strings(path, name, &l.value(i)))
        .collect()
}

/// One episode as the episodes table lists it.
struct EpisodeEntry {
    index: u64,
    length: u64,
    /// `dexbridge/*` metadata, when exported by dexbridge.
    meta: Option<EpisodeMeta>,
}

/// Reads the episodes table (`meta/episodes/*/*.parquet`).
fn read_episodes(dir: &Path) -> Result<Vec<EpisodeEntry>> {
    let files = parquet_files(&dir.join("meta/episodes"))?;
    if files.is_empty() {
        return Err(bad(dir, "no meta/episodes/*/*.parquet"));
    }
    let mut out = Vec::new();
    for p in files {
        for b in read_batches(&p)? {
            let need = |n: &str| column(&b, n).ok_or_else(|| bad(&p, format!("no column {n}")));
            let index = scalars(&p, "episode_index", need("episode_index")?)?;
            let length = scalars(&p, "length", need("length")?)?;
            let meta = match column(&b, "dexbridge/source") {
                Some(src) => {
                    let get = |n: &str| need(&format!("dexbridge/{n}"));
                    let source = strings(&p, "dexbridge/source", src)?;
                    let seed = scalars(&p, "dexbridge/seed", get("seed")?)?;
                    let operator = strings(&p, "dexbridge/operator", get("operator")?)?;
                    let created = strings(&p, "dexbridge/created", get("created")?)?;
                    let duration = scalars(&p, "dexbridge/duration_s", get("duration_s")?)?;
                    let tags = string_lists(&p, "dexbridge/tags", get("tags")?)?;
                    let seeds = match get("seed")?.data_type() {
                        DataType::UInt64 => {
                            get("seed")?.as_primitive::<UInt64Type>().values().to_vec()
                        }
                        _ => seed.iter().map(|&s| s as u64).collect(),
                    };
                    let mut v = Vec::with_capacity(source.len());
                    for i in 0..source.len() {
                        v.push(Some(EpisodeMeta {
                            success: false,
                            source: source[i]
                                .parse::<Source>()
                                .map_err(|e| bad(&p, e.to_string()))?,
                            seed: seeds[i],
                            operator: operator[i].clone(),
                            created: created[i].clone(),
                            duration_s: duration[i],
                            tags: tags[i].clone(),
                        }));
                    }
                    v
                }
                None => vec![None; index.len()],
            };
            for ((i, l), m) in index.into_iter().zip(length).zip(meta) {
                out.push(EpisodeEntry {
                    index: i as u64,
                    length: l as u64,
                    meta: m,
                });
            }
        }
    }
    out.sort_by_key(|e| e.index);
    Ok(out)
}

/// The first task text of `meta/tasks.parquet` (the pandas index column).
fn first_task(dir: &Path) -> Result<Option<String>> {
    let p = dir.join("meta/tasks.parquet");
    if !p.exists() {
        return Ok(None);
    }
    for b in read_batches(&p)? {
        for name in ["__index_level_0__", "task"] {
            if let Some(c) = column(&b, name) {
                return Ok(strings(&p, name, c)?.into_iter().next());
            }
        }
    }
    Ok(None)
}

/// Env args for a dataset that dexbridge did not export: the robot type,
/// the first task, fps as the control rate, one observation key `state`,
/// and action limits from `stats.json`'s action min and max.
fn foreign_env_args(dir: &Path, info: &Info) -> Result<EnvArgs> {
    let action = &info.features[names::ACTION];
    let dim = action.shape[0] as usize;
    let labels: Option<Vec<String>> = match &action.names {
        Some(serde_json::Value::Array(a)) => {
            a.iter().map(|v| v.as_str().map(String::from)).collect()
        }
        Some(serde_json::Value::Object(o)) => o.values().next().and_then(|v| {
            v.as_array()
                .and_then(|a| a.iter().map(|v| v.as_str().map(String::from)).collect())
        }),
        _ => None,
    };
    let names = labels
        .filter(|l| l.len() == dim)
        .unwrap_or_else(|| (0..dim).map(|i| format!("action_{i}")).collect());
    let sp = dir.join("meta/stats.json");
    let stats: serde_json::Value = fs::read_to_string(&sp)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .ok_or_else(|| {
            bad(
                dir,
                "meta/stats.json is missing or not JSON (action limits come from it)",
            )
        })?;
    let vec_of = |k: &str| -> Result<Vec<f32>> {
        stats[names::ACTION][k]
            .as_array()
            .and_then(|a| {
                a.iter()
                    .map(|v| v.as_f64().map(|x| x as f32))
                    .collect::<Option<Vec<f32>>>()
            })
            .filter(|v| v.len() == dim)
            .ok_or_else(|| bad(&sp, format!("no {dim} numbers at action.{k}")))
    };
    let lower = vec_of("min")?;
    let mut upper = vec_of("max")?;
    for (lo, hi) in lower.iter().zip(upper.iter_mut()) {
        if *hi <= *lo {
            *hi = *lo + 1e-3;
        }
    }
    let robot = info.robot_type.clone().unwrap_or_else(|| "unknown".into());
    let task = first_task(dir)?.unwrap_or_else(|| "lerobot".into());
    Ok(EnvArgs::new(
        "LeRobot",
        &task,
        &robot,
        info.fps,
        vec!["state".into()],
        ActionLayout {
            names,
            lower,
            upper,
        },
    ))
}

/// Frames of one episode being collected from the data files.
#[derive(Default)]
struct Frames {
    state: Vec<f32>,
    env_state: Vec<f32>,
    next_state: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    done: Vec<u8>,
    success: bool,
    len: usize,
}

/// Removes a dataset this import created (manifest and sidecar folder)
/// unless disarmed, so that a failed import leaves nothing behind.
struct Unfinished(Option<PathBuf>);

impl Drop for Unfinished {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = fs::remove_file(&p);
            let _ = fs::remove_dir_all(crate::store::sidecar_dir(&p));
        }
    }
}

/// Imports LeRobotDataset v3.0 directory `dir` as a new HDF5 dataset `out`
/// (which must not exist; removed again if the import fails). Filter keys come from the `dexbridge` object of
/// `info.json` when dexbridge exported it, else from `splits`.
pub fn import(dir: &Path, out: &Path) -> Result<ImportReport> {
    let info = read_info(dir)?;
    if out.exists() {
        return Err(DatasetError::Exists {
            path: out.to_path_buf(),
        });
    }
    let entries = read_episodes(dir)?;
    let (env, state_keys) = match &info.dexbridge {
        Some(x) => (
            x.env_args.clone(),
            x.state_keys
                .iter()
                .map(|k| (k.key.clone(), k.dim))
                .collect(),
        ),
        None => (
            foreign_env_args(dir, &info)?,
            vec![(
                "state".to_string(),
                info.features[names::STATE].shape[0] as usize,
            )],
        ),
    };
    env.validate().map_err(|e| bad(dir, e.to_string()))?;
    let sdim = info.features[names::STATE].shape[0] as usize;
    if state_keys.iter().map(|(_, d)| d).sum::<usize>() != sdim {
        return Err(bad(
            dir,
            "dexbridge.state_keys do not add up to observation.state",
        ));
    }
    let adim = info.features[names::ACTION].shape[0] as usize;
    if adim != env.env_kwargs.action_layout.len() {
        return Err(bad(
            dir,
            format!(
                "action has {adim} components, the action layout {}",
                env.env_kwargs.action_layout.len()
            ),
        ));
    }
    let edim = info
        .features
        .get(names::ENV_STATE)
        .map(|f| f.shape.iter().product::<u64>() as usize);
    let has = |n: &str| info.features.contains_key(n);

    let mut rec = Recorder::create(out, env.clone())?;
    let mut unfinished = Unfinished(Some(out.to_path_buf()));
    let mut pending: Vec<Episode> = Vec::new();
    let mut done_eps = 0usize;
    let mut steps = 0u64;
    let mut cur: Option<(u64, Frames)> = None;
    let finish =
        |e: u64, f: Frames, pending: &mut Vec<Episode>, done_eps: &mut usize| -> Result<()> {
            let entry = entries
                .get(*done_eps)
                .filter(|x| x.index == e)
                .ok_or_else(|| {
                    bad(
                        dir,
                        format!("episode {e} of the data files is not next in meta/episodes"),
                    )
                })?;
            if entry.length != f.len as u64 {
                return Err(bad(
                    dir,
                    format!(
                        "episode {e} has {} frames, meta/episodes says {}",
                        f.len, entry.length
                    ),
                ));
            }
            pending.push(to_episode(&info, &state_keys, entry, f));
            *done_eps += 1;
            Ok(())
        };
    for p in parquet_files(&dir.join("data"))? {
        for b in read_batches(&p)? {
            let need = |n: &str| column(&b, n).ok_or_else(|| bad(&p, format!("no column {n}")));
            let ep_idx = scalars(&p, names::EPISODE_INDEX, need(names::EPISODE_INDEX)?)?;
            let frame_idx = scalars(&p, names::FRAME_INDEX, need(names::FRAME_INDEX)?)?;
            let state = float_rows(&p, names::STATE, need(names::STATE)?, sdim)?;
            let action = float_rows(&p, names::ACTION, need(names::ACTION)?, adim)?;
            let env_state = match edim {
                Some(d) => Some(float_rows(
                    &p,
                    names::ENV_STATE,
                    need(names::ENV_STATE)?,
                    d,
                )?),
                None => None,
            };
            let next_state = if has(names::NEXT_STATE) {
                Some(float_rows(
                    &p,
                    names::NEXT_STATE,
                    need(names::NEXT_STATE)?,
                    sdim,
                )?)
            } else {
                None
            };
            let opt = |n: &str| -> Result<Option<Vec<f64>>> {
                if has(n) {
                    Ok(Some(scalars(&p, n, need(n)?)?))
                } else {
                    Ok(None)
                }
            };
            let (reward, done, success) =
                (opt(names::REWARD)?, opt(names::DONE)?, opt(names::SUCCESS)?);
            for r in 0..b.num_rows() {
                let e = ep_idx[r] as u64;
                if cur.as_ref().is_some_and(|(c, _)| *c != e) {
                    if let Some((c, f)) = cur.take() {
                        finish(c, f, &mut pending, &mut done_eps)?;
                    }
                    if pending.len() >= BATCH_EPISODES {
                        steps += pending.iter().map(|e| e.len() as u64).sum::<u64>();
                        rec.append_batch(&pending)?;
                        pending.clear();
                    }
                }
                let (_, f) = cur.get_or_insert_with(|| (e, Frames::default()));
                if frame_idx[r] as usize != f.len {
                    return Err(bad(
                        &p,
                        format!(
                            "episode {e}: frame_index {} where {} was due (frames out of order)",
                            frame_idx[r], f.len
                        ),
                    ));
                }
                f.state.extend_from_slice(&state[r * sdim..(r + 1) * sdim]);
                f.action
                    .extend_from_slice(&action[r * adim..(r + 1) * adim]);
                if let (Some(es), Some(d)) = (&env_state, edim) {
                    f.env_state.extend_from_slice(&es[r * d..(r + 1) * d]);
                }
                if let Some(ns) = &next_state {
                    f.next_state
                        .extend_from_slice(&ns[r * sdim..(r + 1) * sdim]);
                }
                f.reward.push(reward.as_ref().map_or(0.0, |v| v[r] as f32));
                if let Some(d) = &done {
                    f.done.push(u8::from(d[r] != 0.0));
                }
                f.success |= success.as_ref().is_some_and(|v| v[r] != 0.0);
                f.len += 1;
            }
        }
    }
    if let Some((c, f)) = cur.take() {
        finish(c, f, &mut pending, &mut done_eps)?;
    }
    steps += pending.iter().map(|e| e.len() as u64).sum::<u64>();
    rec.append_batch(&pending)?;
    if done_eps != entries.len() {
        return Err(bad(
            dir,
            format!(
                "the data files hold {done_eps} episodes, meta/episodes lists {}",
                entries.len()
            ),
        ));
    }

    // Filter keys: dexbridge's own, else LeRobot's splits ("start:end").
    let position: BTreeMap<u64, usize> = entries
        .iter()
        .enumerate()
        .map(|(i, e)| (e.index, i))
        .collect();
    let masks: Vec<(String, Vec<u64>)> = match &info.dexbridge {
        Some(x) => x
            .masks
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
        None => info
            .splits
            .iter()
            .map(|(k, r)| {
                let range = r
                    .split_once(':')
                    .and_then(|(a, b)| {
                        Some((a.trim().parse::<u64>().ok()?, b.trim().parse::<u64>().ok()?))
                    })
                    .ok_or_else(|| bad(dir, format!("split {k} is {r:?}, expected start:end")))?;
                Ok((k.clone(), (range.0..range.1).collect()))
            })
            .collect::<Result<_>>()?,
    };
    let mut written = Vec::new();
    for (k, v) in masks {
        let demos = v
            .iter()
            .map(|i| {
                position
                    .get(i)
                    .map(|&p| demo_name(p as u64))
                    .ok_or_else(|| {
                        bad(
                            dir,
                            format!(
                                "filter key {k} lists episode {i}, which is not in the dataset"
                            ),
                        )
                    })
            })
            .collect::<Result<Vec<_>>>()?;
        written.push((k, demos));
    }
    if !written.is_empty() {
        curation::write_masks(out, &written)?;
    }
    unfinished.0 = None;
    tracing::info!(out = %out.display(), episodes = done_eps, steps, "imported");
    Ok(ImportReport {
        episodes: done_eps,
        steps,
        filter_keys: written.iter().map(|(k, v)| (k.clone(), v.len())).collect(),
    })
}

/// An episode from its frames: observation keys split out of
/// `observation.state`; without `next.observation.state` the next
/// observation is the following frame's (the last frame's repeated);
/// without `observation.environment_state` the simulator state is
/// `observation.state`; without `next.done` the last frame is done.
fn to_episode(
    info: &Info,
    state_keys: &[(String, usize)],
    entry: &EpisodeEntry,
    f: Frames,
) -> Episode {
    let t = f.len;
    let sdim: usize = state_keys.iter().map(|(_, d)| d).sum();
    let next_state = if f.next_state.is_empty() {
        let mut v = f.state[sdim.min(f.state.len())..].to_vec();
        v.extend_from_slice(&f.state[f.state.len().saturating_sub(sdim)..]);
        v
    } else {
        f.next_state
    };
    let split = |flat: &[f32]| -> BTreeMap<String, Matrix> {
        let mut out = BTreeMap::new();
        let mut off = 0;
        for (k, d) in state_keys {
            let mut data = Vec::with_capacity(t * d);
            for i in 0..t {
                data.extend_from_slice(&flat[i * sdim + off..i * sdim + off + d]);
            }
            out.insert(k.clone(), Matrix::new(*d, data));
            off += d;
        }
        out
    };
    let (states, scols) = if f.env_state.is_empty() {
        (f.state.clone(), sdim)
    } else {
        let c = f.env_state.len() / t.max(1);
        (f.env_state, c)
    };
    let mut dones = f.done;
    if dones.is_empty() {
        dones = vec![0; t];
        if let Some(d) = dones.last_mut() {
            *d = 1;
        }
    }
    let mut meta = entry.meta.clone().unwrap_or_else(|| EpisodeMeta {
        success: false,
        source: Source::Teleop,
        seed: 0,
        operator: String::new(),
        created: String::new(),
        duration_s: t as f64 / info.fps,
        tags: Vec::new(),
    });
    meta.success = f.success;
    Episode {
        meta: Some(meta),
        actions_raw: Matrix::new(info.features[names::ACTION].shape[0] as usize, f.action),
        rewards: f.reward,
        dones,
        states: Matrix::new(scols, states),
        obs: split(&f.state),
        next_obs: split(&next_state),
        tracking: None,
        flags: BTreeMap::new(),
    }
}
