//! LeRobotDataset v3.0 export and import (state and action only: the
//! simulator renders no camera, so no video or image features).
//!
//! # Layout written and read
//!
//! ```text
//! DIR/meta/info.json                          schema, fps, totals, splits (written last)
//! DIR/meta/stats.json                         global min/max/mean/std/count/q01..q99
//! DIR/meta/tasks.parquet                      task text -> task_index (a pandas frame)
//! DIR/meta/episodes/chunk-000/file-000.parquet  one row per episode: boundaries, stats/*
//! DIR/data/chunk-CCC/file-FFF.parquet         one row per frame, many episodes per file
//! ```
//!
//! Frame features: `observation.state` (the observation keys concatenated
//! in name order), `observation.environment_state` (the simulator state),
//! `next.observation.state`, `action` (raw joint targets in radians, named
//! by the action layout), `next.reward`, `next.done`, `next.success` (true
//! on the last frame of a successful episode), and LeRobot's `timestamp`,
//! `frame_index`, `episode_index`, `index`, `task_index`.
//!
//! What LeRobot has no place for travels in a `dexbridge` object of
//! `info.json` (env args, the widths of the keys inside
//! `observation.state`, every filter key) and in `dexbridge/*` columns of
//! the episodes table (demo name, source, seed, operator, creation time,
//! duration, tags), so that export then import gives the same dataset.
//! Tracking frames and per-step flags (teleop) are not exported.
use std::fs;
use std::path::Path;
use std::sync::Arc;

use arrow_array::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};

use crate::error::Ctx;
use crate::schema::EnvArgs;
use crate::store::{self, TmpGuard};
use crate::{DatasetError, Result};

mod export;
mod import;

pub use export::{export, ExportOptions, ExportReport};
pub use import::{import, ImportReport};

/// The `codebase_version` written into and accepted from `info.json`.
pub const CODEBASE_VERSION: &str = "v3.0";
/// `info.json`'s `data_path` template.
const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Files per chunk folder (LeRobot's default `chunks_size`).
const CHUNKS_SIZE: u64 = 1000;
/// Data files are closed at the first episode boundary past this size, in MB
/// of in-memory column data (LeRobot's default `data_files_size_in_mb`).
const DATA_FILE_MB: u64 = 100;
/// LeRobot's default `video_files_size_in_mb` (no videos are written).
const VIDEO_FILE_MB: u64 = 200;
/// The quantiles LeRobot's stats carry, with their keys.
const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Feature names (LeRobot's, and ours for what it has no name for).
mod names {
    pub const STATE: &str = "observation.state";
    pub const ENV_STATE: &str = "observation.environment_state";
    pub const NEXT_STATE: &str = "next.observation.state";
    pub const ACTION: &str = "action";
    pub const REWARD: &str = "next.reward";
    pub const DONE: &str = "next.done";
    pub const SUCCESS: &str = "next.success";
    pub const TIMESTAMP: &str = "timestamp";
    pub const FRAME_INDEX: &str = "frame_index";
    pub const EPISODE_INDEX: &str = "episode_index";
    pub const INDEX: &str = "index";
    pub const TASK_INDEX: &str = "task_index";
}

/// `meta/info.json` as far as export writes and import reads it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Info {
    codebase_version: String,
    #[serde(default)]
    robot_type: Option<String>,
    total_episodes: u64,
    total_frames: u64,
    #[serde(default)]
    total_tasks: u64,
    #[serde(default = "default_chunks_size")]
    chunks_size: u64,
    #[serde(default)]
    data_files_size_in_mb: u64,
    #[serde(default)]
    video_files_size_in_mb: u64,
    fps: f64,
    #[serde(default)]
    splits: std::collections::BTreeMap<String, String>,
    data_path: String,
    #[serde(default)]
    video_path: Option<String>,
    features: std::collections::BTreeMap<String, Feature>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    dexbridge: Option<Extra>,
}

fn default_chunks_size() -> u64 {
    CHUNKS_SIZE
}

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Feature {
    dtype: String,
    shape: Vec<u64>,
    #[serde(default)]
    names: Option<serde_json::Value>,
}

/// What dexbridge keeps in `info.json` beyond LeRobot's keys.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Extra {
    /// The dataset's env args.
    env_args: EnvArgs,
    /// The observation keys inside `observation.state`, in order, with widths.
    state_keys: Vec<StateKey>,
    /// Filter keys as lists of exported episode indices.
    masks: std::collections::BTreeMap<String, Vec<u64>>,
}

/// One observation key inside `observation.state`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StateKey {
    key: String,
    dim: usize,
}

/// min/max/mean/std/count and quantiles of one feature, per component.
#[derive(Debug, Clone, PartialEq)]
struct Stats {
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    std: Vec<f64>,
    count: u64,
    /// One vector per entry of [`QUANTILES`].
    quantiles: Vec<Vec<f64>>,
}

impl Stats {
    /// Stats of `rows` rows of `dim` values each (row-major), as numpy
    /// computes them: population std, linearly interpolated quantiles.
    fn of(values: &[f64], dim: usize) -> Self {
        let rows = values.len().checked_div(dim).unwrap_or(0);
        let mut s = Stats {
            min: Vec::with_capacity(dim),
            max: Vec::with_capacity(dim),
            mean: Vec::with_capacity(dim),
            std: Vec::with_capacity(dim),
            count: rows as u64,
            quantiles: vec![Vec::with_capacity(dim); QUANTILES.len()],
        };
        let mut col = Vec::with_capacity(rows);
        for j in 0..dim {
            col.clear();
            col.extend((0..rows).map(|i| values[i * dim + j]));
            col.sort_by(f64::total_cmp);
            let n = col.len().max(1) as f64;
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
            s.min.push(col.first().copied().unwrap_or(0.0));
            s.max.push(col.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (k, (_, q)) in QUANTILES.iter().enumerate() {
                s.quantiles[k].push(quantile(&col, *q));
            }
        }
        s
    }

    /// Combines per-episode stats as LeRobot's `aggregate_stats` does:
    /// exact pooled mean and std, min of mins, max of maxes, and
    /// count-weighted means of the quantiles.
    fn aggregate(parts: &[Stats]) -> Self {
        let Some(first) = parts.first() else {
            return Stats::of(&[], 0);
        };
        let dim = first.mean.len();
        let total: u64 = parts.iter().map(|p| p.count).sum();
        let n = total.max(1) as f64;
        let mut s = Stats {
            min: first.min.clone(),
            max: first.max.clone(),
            mean: vec![0.0; dim],
            std: vec![0.0; dim],
            count: total,
            quantiles: vec![vec![0.0; dim]; QUANTILES.len()],
        };
        for p in parts {
            let w = p.count as f64;
            for j in 0..dim {
                s.min[j] = s.min[j].min(p.min[j]);
                s.max[j] = s.max[j].max(p.max[j]);
                s.mean[j] += w * p.mean[j] / n;
                for (k, q) in p.quantiles.iter().enumerate() {
                    s.quantiles[k][j] += w * q[j] / n;
                }
            }
        }
        for p in parts {
            let w = p.count as f64;
            for j in 0..dim {
                let d = p.mean[j] - s.mean[j];
                s.std[j] += w * (p.std[j] * p.std[j] + d * d) / n;
            }
        }
        for v in &mut s.std {
            *v = v.sqrt();
        }
        s
    }

    /// The stats as `stats.json` holds them (`{"min": [...], ..., "count": [n]}`).
    fn to_json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("min".into(), self.min.clone().into());
        m.insert("max".into(), self.max.clone().into());
        m.insert("mean".into(), self.mean.clone().into());
        m.insert("std".into(), self.std.clone().into());
        m.insert("count".into(), vec![self.count].into());
        for (k, (name, _)) in QUANTILES.iter().enumerate() {
            m.insert((*name).into(), self.quantiles[k].clone().into());
        }
        serde_json::Value::Object(m)
    }
}

/// numpy's default (linear) quantile `q` of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    match sorted.len() {
        0 => 0.0,
        n => {
            let pos = q * (n - 1) as f64;
            let lo = pos.floor() as usize;
            let hi = (lo + 1).min(n - 1);
            sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
        }
    }
}

/// A LeRobot-format error about `path`.
fn bad(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::LeRobot {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Writes `batch` as the Parquet file `dest` (snappy), atomically: a
/// temporary sibling, fsynced and renamed into place.
fn write_parquet(dest: &Path, batch: &RecordBatch) -> Result<()> {
    let tmp = store::tmp_sibling(dest);
    let mut guard = TmpGuard(Some(tmp.clone()));
    let file = fs::File::create(&tmp).ctx(&tmp, "create")?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props)).ctx(&tmp, "start")?;
    w.write(batch).ctx(&tmp, "write")?;
    w.close().ctx(&tmp, "finish")?;
    store::commit(&tmp, dest)?;
    guard.disarm();
    Ok(())
}

/// Writes pretty JSON to `dest` atomically.
fn write_json(dest: &Path, value: &serde_json::Value) -> Result<()> {
    let tmp = store::tmp_sibling(dest);
    let mut guard = TmpGuard(Some(tmp.clone()));
    // Serialising a `Value` cannot fail.
    let text = serde_json::to_string_pretty(value).unwrap_or_default();
    fs::write(&tmp, text + "\n").ctx(&tmp, "write")?;
    store::commit(&tmp, dest)?;
    guard.disarm();
    Ok(())
}

/// Builds a record batch from named columns (all nullable, as pyarrow's).
fn batch(path: &Path, columns: Vec<(String, arrow_array::ArrayRef)>) -> Result<RecordBatch> {
    let fields: Vec<arrow_schema::Field> = columns
        .iter()
        .map(|(n, a)| arrow_schema::Field::new(n, a.data_type().clone(), true))
        .collect();
    let schema = Arc::new(arrow_schema::Schema::new(fields));
    RecordBatch::try_new(schema, columns.into_iter().map(|(_, a)| a).collect())
        .ctx(path, "assemble columns")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerobot_stats_match_numpy_and_aggregate_exactly() {
        // Two components; numpy: mean [2.5, 25], std sqrt(1.25)*[1, 10], q50 [2.5, 25].
        let v = [1.0, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0];
        let s = Stats::of(&v, 2);
        assert_eq!(s.count, 4);
        assert_eq!(s.min, [1.0, 10.0]);
        assert_eq!(s.max, [4.0, 40.0]);
        assert_eq!(s.mean, [2.5, 25.0]);
        assert!((s.std[0] - 1.25f64.sqrt()).abs() < 1e-12);
        assert_eq!(s.quantiles[2], [2.5, 25.0]);
        assert!((s.quantiles[0][0] - 1.03).abs() < 1e-12);
        // Pooling two halves gives the whole's mean and std.
        let a = Stats::aggregate(&[Stats::of(&v[..4], 2), Stats::of(&v[4..], 2)]);
        assert_eq!(a.count, 4);
        assert_eq!(a.mean, s.mean);
        assert!((a.std[1] - s.std[1]).abs() < 1e-12);
        assert_eq!(
            (a.min.clone(), a.max.clone()),
            (s.min.clone(), s.max.clone())
        );
    }
}
