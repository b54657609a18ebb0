//! Checkpoints on disk: weights as safetensors (`NAME.safetensors`),
//! optimiser moments beside them (`NAME.optim.safetensors`) and a JSON
//! sidecar (`NAME.json`, [`CheckpointMeta`]) with the algorithm,
//! hyper-parameters, observation keys, normalisation statistics, action
//! layout, dataset and filter keys, code version and progress; saving,
//! resolving and loading them.
//!
//! Nothing read from disk is trusted: every sidecar field is checked
//! ([`CheckpointMeta::check`], within [`MAX_CHUNK`], [`MAX_SIDECAR_BYTES`]
//! and the model's bounds in [`super::model`]) and every safetensors header
//! against the shapes the sidecar implies and the file's size before
//! anything is allocated or built; each failure is one
//! [`TrainError::Checkpoint`] naming the file and the field. Saves are
//! durable and all-or-nothing: after a crash at any moment a checkpoint is
//! the complete old one or the complete new one (see `files`).

use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use super::action::{ActionNorm, ActionSpec, ActionTransform, ResidualBase};
use super::config::{Residual, MAX_CHUNK};
use super::demos::DemoSource;
use super::error::{io_err, Result, TrainError};
use super::model::{ActorCritic, Arch};
use super::nn::ObsNorm;
use super::optim::AdamW;

mod files;
mod header;

pub use files::{DataFiles, FileDigest};
pub use header::MAX_HEADER_BYTES;

/// Largest sidecar read (bytes): the observation statistics of a
/// [`super::model::MAX_WIDTH`]-wide observation and the hyper-parameters fit many times.
pub const MAX_SIDECAR_BYTES: u64 = 16 << 20;

/// Version of the code that wrote a checkpoint (the crate's version).
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// Training progress stored in a checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainProgress {
    /// Epochs (BC) or iterations (PPO) completed.
    pub completed: usize,
    /// Environment steps so far (PPO).
    pub env_steps: u64,
    /// Optimiser steps so far.
    pub optimizer_steps: u64,
    /// Current learning rate.
    pub lr: f64,
    /// Best evaluated success rate so far.
    pub best_success: Option<f64>,
    /// Success rate of this checkpoint, if evaluated.
    pub success: Option<f64>,
    /// Current lambda_BC (BC-PPO).
    pub bc_coef: Option<f64>,
    /// PPO with `split_advantages`: the running statistics of each reward
    /// group's discounted return, whose deviation scales that group's rewards.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub return_norm: Option<super::nn::ObsNorm>,
}

/// The JSON sidecar of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// `bc-mse`, `bc-mle`, `ppo` or `bc-ppo`.
    pub algorithm: String,
    /// `dexbridge` version that wrote it.
    pub code_version: String,
    /// Seconds since the Unix epoch when it was written.
    pub created_unix: u64,
    /// Task name.
    pub task: String,
    /// Observation keys, concatenated in this order.
    pub obs_keys: Vec<String>,
    /// Network shapes.
    pub arch: Arch,
    /// Observation normalisation.
    pub obs_norm: ObsNorm,
    /// Action layout.
    pub action: ActionSpec,
    /// Demonstrations used (BC, BC-PPO).
    pub dataset: Option<DemoSource>,
    /// The full configuration of the run.
    pub hyper_parameters: serde_json::Value,
    /// Run seed.
    pub seed: u64,
    /// Progress.
    pub progress: TrainProgress,
    /// BC's action standardisation (already folded into the weights).
    #[serde(default)]
    pub action_norm: Option<ActionNorm>,
    /// Actions per prediction (action chunking, see
    /// [`super::config::BcConfig::chunk`]): the network outputs this many
    /// consecutive actions of the `action` layout, blended by temporal
    /// ensembling where it is deployed.
    #[serde(default = "one_action")]
    pub chunk: usize,
    /// [`crate::sim::SIM_REVISION`] of the simulator it was trained in;
    /// `None` for the toy environment and for checkpoints written before
    /// revisions were recorded (revision 1).
    #[serde(default)]
    pub sim_revision: Option<u32>,
}

fn one_action() -> usize {
    1
}

impl CheckpointMeta {
    /// Checks every field a model, normaliser or action transform is built
    /// from, before anything is: the [`Arch`] within its bounds, `chunk` 1
    /// to [`MAX_CHUNK`], the action layout consistent with the arch
    /// (`arch.act_dim` = joints x `chunk`), the normalisation statistics
    /// as wide as the observation and the action, finite, and in range,
    /// and the progress's rates finite. The error names the field.
    pub fn check(&self) -> std::result::Result<(), String> {
        self.arch.check()?;
        if !(1..=MAX_CHUNK).contains(&self.chunk) {
            return Err(format!(
                "chunk is {} (must be 1 to {MAX_CHUNK})",
                self.chunk
            ));
        }
        self.action.check()?;
        let joints = self.action.lower.len();
        if joints.checked_mul(self.chunk) != Some(self.arch.act_dim) {
            return Err(format!(
                "arch.act_dim is {}, but action has {joints} joints in chunks of {} \
                 (must be joints x chunk)",
                self.arch.act_dim, self.chunk
            ));
        }
        self.obs_norm.check(self.arch.obs_dim)?;
        if let Some(n) = &self.progress.return_norm {
            n.check(self.arch.value_heads)
                .map_err(|e| format!("progress.return_norm: {e}"))?;
        }
        if let Some(an) = &self.action_norm {
            an.check(self.arch.act_dim)?;
        }
        let p = &self.progress;
        if !(p.lr.is_finite() && p.lr >= 0.0) {
            return Err(format!("progress.lr is {} (must be finite and >= 0)", p.lr));
        }
        for (field, v) in [("best_success", p.best_success), ("success", p.success)] {
            if let Some(v) = v.filter(|v| !(0.0..=1.0).contains(v)) {
                return Err(format!("progress.{field} is {v} (must be in [0, 1])"));
            }
        }
        if let Some(c) = p.bc_coef.filter(|c| !(c.is_finite() && *c >= 0.0)) {
            return Err(format!("progress.bc_coef is {c} (must be finite and >= 0)"));
        }
        Ok(())
    }

    /// The transform a BC checkpoint was trained through, from its sidecar
    /// (the `residual` hyper-parameter and the action standardisation), for
    /// a task with joint `limits`.
    pub fn action_transform(&self, limits: &[[f32; 2]]) -> Result<ActionTransform> {
        let residual = match self.hyper_parameters.get("residual") {
            Some(v) => serde_json::from_value::<Residual>(v.clone())
                .map_err(|e| TrainError::Config(format!("checkpoint residual setting: {e}")))?,
            None => Residual::Absolute,
        };
        let base = match residual {
            Residual::Absolute => None,
            _ => {
                // The base's columns depend on the task's observation sizes.
                let task: crate::sim::TaskKind = serde_json::from_value(serde_json::Value::String(
                    self.task.clone(),
                ))
                .map_err(|_| {
                    TrainError::Config(format!(
                        "checkpoint task {:?} is unknown: its residual base cannot be placed",
                        self.task
                    ))
                })?;
                ResidualBase::new(residual, task.obs_keys(), &self.obs_keys, limits)?
                    .map(|b| b.repeat(self.chunk))
            }
        };
        Ok(ActionTransform {
            action_norm: self.action_norm.clone(),
            base,
        })
    }
}

/// Paths of a checkpoint called `name` in `dir`: weights, sidecar,
/// optimiser moments.
pub fn checkpoint_paths(dir: &Path, name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let p = files::Paths::new(dir, name);
    (p.weights, p.sidecar, p.optimizer)
}

/// Reads and checks the sidecar at `path`: at most [`MAX_SIDECAR_BYTES`],
/// JSON, every field in range ([`CheckpointMeta::check`]); errors name the
/// file and the field.
fn read_sidecar(path: &Path) -> Result<(CheckpointMeta, Option<DataFiles>)> {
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
        let at = json_path_at(&text, e.line(), e.column());
        let field = if at.is_empty() {
            String::new()
        } else {
            format!(" (at {at})")
        };
        bad(format!("not a valid checkpoint sidecar{field}: {e}"))
    };
    let mut meta: CheckpointMeta = serde_json::from_str(&text).map_err(json_err)?;
    let files = serde_json::from_str::<files::FilesField>(&text)
        .map_err(json_err)?
        .files;
    // A chunk of 0 means one action per step, as an absent one does.
    meta.chunk = meta.chunk.max(1);
    meta.check().map_err(bad)?;
    Ok((meta, files))
}

/// Writes checkpoint `name` in `dir`: weights, sidecar and (if given)
/// optimiser moments, durably and all-or-nothing: each file goes to a
/// temporary name and is synced, then they are renamed into place with the
/// sidecar last (it records the others' digests) and the folder synced, so
/// a crash at any moment leaves the old checkpoint or the new one (see the
/// `files` module). A save first finishes or discards what an earlier,
/// interrupted one left. `meta` must pass [`CheckpointMeta::check`] and
/// `model` have the tensors of its arch.
pub fn save(
    dir: &Path,
    name: &str,
    model: &ActorCritic,
    meta: &CheckpointMeta,
    opt: Option<&AdamW>,
) -> Result<PathBuf> {
    let p = files::Paths::new(dir, name);
    let refuse = |detail: String| TrainError::Checkpoint {
        path: p.sidecar.clone(),
        detail: format!("refusing to write an invalid checkpoint: {detail}"),
    };
    meta.check().map_err(refuse)?;
    let tensors: Vec<(String, Vec<usize>)> = model
        .store
        .entries()
        .iter()
        .map(|(n, v)| (n.clone(), v.dims().to_vec()))
        .collect();
    if tensors != meta.arch.tensors() {
        return Err(refuse(
            "the model's tensors are not the shapes of the sidecar's arch".into(),
        ));
    }
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    files::settle(&p, &read_sidecar)?;
    let w = files::tmp(&p.weights);
    let weights = files::write_synced(&w, &header::serialize(&model.store.to_map())?)?;
    let optimizer = match opt {
        Some(opt) => {
            let o = files::tmp(&p.optimizer);
            let digest = files::write_synced(&o, &header::serialize(&opt.state_map())?)?;
            Some((o, digest))
        }
        None => None,
    };
    let mut meta = meta.clone();
    meta.created_unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let perr = |e: serde_json::Error| TrainError::Parse {
        path: p.sidecar.clone(),
        detail: e.to_string(),
    };
    let mut value = serde_json::to_value(&meta).map_err(perr)?;
    let record = DataFiles {
        weights,
        optimizer: optimizer.as_ref().map(|(_, d)| d.clone()),
    };
    if let serde_json::Value::Object(m) = &mut value {
        m.insert("files".into(), serde_json::to_value(&record).map_err(perr)?);
    }
    let text = serde_json::to_string_pretty(&value).map_err(perr)?;
    let j = files::tmp(&p.sidecar);
    files::write_synced(&j, text.as_bytes())?;
    // The commit point: the new checkpoint is complete on disk.
    files::sync_dir(dir)?;
    files::install(
        &p,
        &files::Found {
            meta,
            sidecar: j,
            weights: w,
            optimizer: optimizer.map(|(o, _)| o),
        },
    )?;
    Ok(p.weights)
}

/// Resolves a checkpoint argument: `X.safetensors`, `X.json`, or a run
/// folder (its `checkpoints/best`, else `checkpoints/last`). Returns the
/// folder and the name.
pub fn resolve(path: &Path) -> Result<(PathBuf, String)> {
    if path.is_dir() {
        let ck = if path.join("checkpoints").is_dir() {
            path.join("checkpoints")
        } else {
            path.to_path_buf()
        };
        for name in ["best", "last"] {
            if ck.join(format!("{name}.json")).is_file() {
                return Ok((ck, name.to_string()));
            }
        }
        return Err(TrainError::Checkpoint {
            path: path.to_path_buf(),
            detail: "folder holds no best.json or last.json checkpoint".into(),
        });
    }
    let file = path.file_name().and_then(|f| f.to_str()).unwrap_or("");
    let name = file
        .strip_suffix(".optim.safetensors")
        .or_else(|| file.strip_suffix(".safetensors"))
        .or_else(|| file.strip_suffix(".json"))
        .ok_or_else(|| TrainError::Checkpoint {
            path: path.to_path_buf(),
            detail: "expected a .safetensors or .json checkpoint file, or a run folder".into(),
        })?;
    let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    Ok((dir, name.to_string()))
}

/// Reads and checks a checkpoint's sidecar: the committed one, or after a
/// save cut short the one of the complete checkpoint on disk (see
/// [`save`]). Its data files are verified against it, not read.
pub fn load_meta(dir: &Path, name: &str) -> Result<CheckpointMeta> {
    Ok(files::find(&files::Paths::new(dir, name), &read_sidecar, false)?.meta)
}

/// Loads a checkpoint: its sidecar and the model with its weights, the
/// weights file's tensors checked against the sidecar's arch first.
pub fn load(path: &Path, device: &Device) -> Result<(CheckpointMeta, ActorCritic)> {
    let (dir, name) = resolve(path)?;
    let found = files::find(&files::Paths::new(&dir, &name), &read_sidecar, false)?;
    let w = &found.weights;
    let bytes = header::read_checked(w, &found.meta.arch.tensors(), false)?;
    let map = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| {
        TrainError::Checkpoint {
            path: w.clone(),
            detail: e.to_string(),
        }
    })?;
    let model = ActorCritic::new(&found.meta.arch, 0, device)?;
    model.store.load_from(&map, "", w)?;
    Ok((found.meta, model))
}

/// Restores optimiser moments saved with a checkpoint (if it has any); the
/// file's tensors are checked against `opt`'s moments first. An optimiser
/// file the sidecar records but that is missing or another is an error
/// (loading for inference ignores it).
pub fn load_optimizer(
    dir: &Path,
    name: &str,
    opt: &mut AdamW,
    steps: u64,
    device: &Device,
) -> Result<bool> {
    let found = files::find(&files::Paths::new(dir, name), &read_sidecar, true)?;
    let Some(o) = found.optimizer else {
        return Ok(false);
    };
    let mut expected: Vec<(String, Vec<usize>)> = opt
        .state_map()
        .into_iter()
        .map(|(k, t)| (k, t.dims().to_vec()))
        .collect();
    expected.sort();
    let bytes = header::read_checked(&o, &expected, true)?;
    let map = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| {
        TrainError::Checkpoint {
            path: o.clone(),
            detail: e.to_string(),
        }
    })?;
    opt.load_state(&map, steps, &o)?;
    Ok(true)
}

/// The path of the value at byte position (`line`, `column`, 1-based) of
/// JSON `text`, as `obs_norm.clip` or `arch.actor_hidden[1]`: where a
/// parse error points, so its message can name the field. Empty at the top
/// level or when the position is not in `text`.
fn json_path_at(text: &str, line: usize, column: usize) -> String {
    enum Frame {
        Object { key: Option<String>, want_key: bool },
        Array(usize),
    }
    let offset = text
        .split_inclusive('\n')
        .take(line.saturating_sub(1))
        .map(str::len)
        .sum::<usize>()
        + column.saturating_sub(1);
    let bytes = text.as_bytes();
    let end = offset.min(bytes.len());
    let mut stack: Vec<Frame> = Vec::new();
    let mut i = 0;
    while i < end {
        match bytes[i] {
            b'{' => stack.push(Frame::Object {
                key: None,
                want_key: true,
            }),
            b'[' => stack.push(Frame::Array(0)),
            b'}' | b']' => {
                stack.pop();
            }
            b',' => match stack.last_mut() {
                Some(Frame::Array(n)) => *n += 1,
                Some(Frame::Object { want_key, .. }) => *want_key = true,
                None => {}
            },
            b':' => {
                if let Some(Frame::Object { want_key, .. }) = stack.last_mut() {
                    *want_key = false;
                }
            }
            b'"' => {
                let start = i + 1;
                i += 1;
                while i < bytes.len() && bytes[i] != b'"' {
                    i += if bytes[i] == b'\\' { 2 } else { 1 };
                }
                if let Some(Frame::Object {
                    key,
                    want_key: true,
                }) = stack.last_mut()
                {
                    *key = text.get(start..i.min(bytes.len())).map(String::from);
                }
            }
            _ => {}
        }
        i += 1;
    }
    let mut out = String::new();
    for f in &stack {
        match f {
            Frame::Object { key: Some(k), .. } => {
                if !out.is_empty() {
                    out.push('.');
                }
                out.push_str(k);
            }
            Frame::Object { key: None, .. } => {}
            Frame::Array(n) => out.push_str(&format!("[{n}]")),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::json_path_at;

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Outer {
        a: Inner,
        c: bool,
    }

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Inner {
        b: Vec<u32>,
    }

    #[test]
    fn a_parse_error_names_the_field_it_is_in() {
        for (text, want) in [
            ("{\"a\": {\"b\": [1, \"x\"]}, \"c\": true}", "a.b[1]"),
            ("{\n  \"a\": {\n    \"b\": [1, 2}\n}", "a.b[1]"),
            ("{\"a\": {\"b\": []}, \"c\": 3}", "c"),
            ("{\"a\": 5, \"c\": true}", "a"),
            (
                "{\"a\": {\"b\\\"q\": 1, \"b\": [-1]}, \"c\": true}",
                "a.b[0]",
            ),
            ("[1]", "[0]"),
        ] {
            let e = serde_json::from_str::<Outer>(text).unwrap_err();
            assert_eq!(
                json_path_at(text, e.line(), e.column()),
                want,
                "{text}: {e}"
            );
        }
    }
}
