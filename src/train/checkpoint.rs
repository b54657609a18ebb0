//! Checkpoints on disk: weights as safetensors (`NAME.safetensors`),
//! optimiser moments beside them (`NAME.optim.safetensors`) and a JSON
//! sidecar (`NAME.json`, [`CheckpointMeta`]) with the algorithm,
//! hyper-parameters, observation keys, normalisation statistics, action
//! layout, dataset and filter keys, code version and progress; saving,
//! resolving and loading them.

use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use super::action::{ActionNorm, ActionSpec, ActionTransform, ResidualBase};
use super::config::Residual;
use super::demos::DemoSource;
use super::error::{io_err, Result, TrainError};
use super::model::{ActorCritic, Arch};
use super::nn::ObsNorm;
use super::optim::AdamW;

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
}

fn one_action() -> usize {
    1
}

impl CheckpointMeta {
    /// The transform a BC checkpoint was trained through, from its sidecar
    /// (the `residual` hyper-parameter and the action standardisation), for
    /// a task with joint `limits`.
    pub fn action_transform(&self, limits: &[[f32; 2]]) -> Result<ActionTransform> {
        let residual = match self.hyper_parameters.get("residual") {
            Some(v) => serde_json::from_value::<Residual>(v.clone())
                .map_err(|e| TrainError::Config(format!("checkpoint residual setting: {e}")))?,
            None => Residual::Absolute,
        };
        Ok(ActionTransform {
            action_norm: self.action_norm.clone(),
            base: ResidualBase::new(residual, &self.obs_keys, limits)?
                .map(|b| b.repeat(self.chunk)),
        })
    }
}

/// Paths of a checkpoint called `name` in `dir`.
pub fn checkpoint_paths(dir: &Path, name: &str) -> (PathBuf, PathBuf, PathBuf) {
    (
        dir.join(format!("{name}.safetensors")),
        dir.join(format!("{name}.json")),
        dir.join(format!("{name}.optim.safetensors")),
    )
}

/// Writes weights, sidecar and (if given) optimiser moments; each file is
/// written to a temporary name and renamed, so a crash never leaves half a
/// checkpoint under the final name.
pub fn save(
    dir: &Path,
    name: &str,
    model: &ActorCritic,
    meta: &CheckpointMeta,
    opt: Option<&AdamW>,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let (w, j, o) = checkpoint_paths(dir, name);
    let tmp = |p: &Path| PathBuf::from(format!("{}.tmp", p.display()));
    model.store.save(&tmp(&w))?;
    std::fs::rename(tmp(&w), &w).map_err(io_err(&w))?;
    if let Some(opt) = opt {
        candle_core::safetensors::save(&opt.state_map(), tmp(&o))?;
        std::fs::rename(tmp(&o), &o).map_err(io_err(&o))?;
    }
    let mut meta = meta.clone();
    meta.created_unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let text = serde_json::to_string_pretty(&meta).map_err(|e| TrainError::Parse {
        path: j.clone(),
        detail: e.to_string(),
    })?;
    std::fs::write(tmp(&j), text).map_err(io_err(&j))?;
    std::fs::rename(tmp(&j), &j).map_err(io_err(&j))?;
    Ok(w)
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

/// Reads a checkpoint's sidecar.
pub fn load_meta(dir: &Path, name: &str) -> Result<CheckpointMeta> {
    let (_, j, _) = checkpoint_paths(dir, name);
    let text = std::fs::read_to_string(&j).map_err(io_err(&j))?;
    let mut meta: CheckpointMeta =
        serde_json::from_str(&text).map_err(|e| TrainError::Checkpoint {
            path: j,
            detail: e.to_string(),
        })?;
    // A chunk of 0 means one action per step, as an absent one does.
    meta.chunk = meta.chunk.max(1);
    Ok(meta)
}

/// Loads a checkpoint: its sidecar and the model with its weights.
pub fn load(path: &Path, device: &Device) -> Result<(CheckpointMeta, ActorCritic)> {
    let (dir, name) = resolve(path)?;
    let meta = load_meta(&dir, &name)?;
    let (w, _, _) = checkpoint_paths(&dir, &name);
    if !w.is_file() {
        return Err(TrainError::Checkpoint {
            path: w,
            detail: "weights file is missing".into(),
        });
    }
    let model = ActorCritic::new(&meta.arch, 0, device)?;
    let map = candle_core::safetensors::load(&w, device).map_err(|e| TrainError::Checkpoint {
        path: w.clone(),
        detail: e.to_string(),
    })?;
    model.store.load_from(&map, "", &w)?;
    Ok((meta, model))
}

/// Restores optimiser moments saved with a checkpoint (if any).
pub fn load_optimizer(
    dir: &Path,
    name: &str,
    opt: &mut AdamW,
    steps: u64,
    device: &Device,
) -> Result<bool> {
    let (_, _, o) = checkpoint_paths(dir, name);
    if !o.is_file() {
        return Ok(false);
    }
    let map = candle_core::safetensors::load(&o, device).map_err(|e| TrainError::Checkpoint {
        path: o.clone(),
        detail: e.to_string(),
    })?;
    opt.load_state(&map, steps, &o)?;
    Ok(true)
}
