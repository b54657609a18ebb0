//! The actor-critic model and its checkpoints: weights as safetensors
//! (`NAME.safetensors`), optimiser moments beside them
//! (`NAME.optim.safetensors`) and a JSON sidecar (`NAME.json`) with the
//! algorithm, hyper-parameters, observation keys, normalisation statistics,
//! action layout, dataset and filter keys, code version and progress; and
//! [`Policy`], the inference-only view `eval` uses.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::config::{Activation, Residual};
use super::demos::DemoSource;
use super::nn::{self, GaussianPolicy, Mlp, ObsNorm, ParamStore};
use super::optim::AdamW;
use super::{io_err, Result, TrainError};
use crate::sim::{Observation, OBS_KEYS};
use dexbridge_bridge::robot::{ACTION_DIM, ARM_DOF, HAND_DOF};

/// Network shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Arch {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Actor hidden sizes.
    pub actor_hidden: Vec<usize>,
    /// Critic hidden sizes (empty = no critic).
    pub critic_hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Initial action standard deviation.
    pub init_std: f64,
}

/// A Gaussian policy and (for PPO) a critic, sharing one parameter store
/// (`actor.*`, `critic.*`).
#[derive(Clone)]
pub struct ActorCritic {
    /// All parameters.
    pub store: ParamStore,
    /// The policy.
    pub policy: GaussianPolicy,
    /// The value network.
    pub critic: Option<Mlp>,
    /// Shapes.
    pub arch: Arch,
    /// Where the tensors live.
    pub device: Device,
}

impl ActorCritic {
    /// A freshly initialised model; `seed` fixes the initial weights.
    pub fn new(arch: &Arch, seed: u64, device: &Device) -> Result<Self> {
        if arch.obs_dim == 0 || arch.act_dim == 0 {
            return Err(TrainError::Dimension(
                "observation and action widths must be positive".into(),
            ));
        }
        let mut rng = nn::rng(seed);
        let mut store = ParamStore::new();
        let policy = GaussianPolicy::new(
            &mut store,
            arch.obs_dim,
            &arch.actor_hidden,
            arch.act_dim,
            arch.activation,
            arch.init_std,
            &mut rng,
            device,
        )?;
        let critic = if arch.critic_hidden.is_empty() {
            None
        } else {
            Some(Mlp::new(
                &mut store,
                "critic",
                arch.obs_dim,
                &arch.critic_hidden,
                1,
                arch.activation,
                &mut rng,
                device,
            )?)
        };
        Ok(ActorCritic {
            store,
            policy,
            critic,
            arch: arch.clone(),
            device: device.clone(),
        })
    }

    /// A copy with weights of its own (`clone` shares them).
    pub fn duplicate(&self) -> Result<Self> {
        let copy = ActorCritic::new(&self.arch, 0, &self.device)?;
        copy.store
            .load_from(&self.store.to_map(), "", Path::new("<copy>"))?;
        Ok(copy)
    }

    /// One step of an exponential moving average of `other`'s weights:
    /// each weight becomes `decay * own + (1 - decay) * other's`.
    pub fn average_towards(&self, other: &ActorCritic, decay: f64) -> Result<()> {
        if self.arch != other.arch {
            return Err(TrainError::Dimension(
                "averaging weights of models with other shapes".into(),
            ));
        }
        for ((_, own), (_, theirs)) in self.store.entries().iter().zip(other.store.entries()) {
            let t = ((own.as_tensor() * decay)? + (theirs.as_tensor() * (1.0 - decay))?)?;
            own.set(&t)?;
        }
        Ok(())
    }

    /// Values of a batch of normalised observations, shape `(batch,)`.
    pub fn value(&self, obs: &Tensor) -> Result<Tensor> {
        let c = self
            .critic
            .as_ref()
            .ok_or_else(|| TrainError::Config("this model has no critic".into()))?;
        Ok(c.forward(obs)?.squeeze(1)?)
    }
}

/// The action layout a policy's normalised outputs map onto.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSpec {
    /// Joint names.
    pub names: Vec<String>,
    /// Lower limits (rad), mapped from -1.
    pub lower: Vec<f32>,
    /// Upper limits (rad), mapped from +1.
    pub upper: Vec<f32>,
}

impl ActionSpec {
    /// The simulator's 21 action joints and limits.
    pub fn from_limits(limits: &[[f32; 2]]) -> Self {
        ActionSpec {
            names: dexbridge_bridge::robot::action_joints()
                .map(String::from)
                .collect(),
            lower: limits.iter().map(|l| l[0]).collect(),
            upper: limits.iter().map(|l| l[1]).collect(),
        }
    }

    /// Limits as pairs.
    pub fn limits(&self) -> Vec<[f32; 2]> {
        self.lower
            .iter()
            .zip(&self.upper)
            .map(|(l, u)| [*l, *u])
            .collect()
    }
}

/// Per-dimension standardisation of the normalised actions BC trains on:
/// the network predicts `(a - mean) / std`. Checkpoints store the weights
/// with it folded back into the last layer and the log std, so every
/// checkpoint maps observations to actions in [-1, 1]; this record only
/// lets `--resume` unfold them again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionNorm {
    /// Mean of each action component.
    pub mean: Vec<f32>,
    /// Standard deviation of each action component (floored).
    pub std: Vec<f32>,
}

impl ActionNorm {
    /// Statistics of row-major actions `act_dim` wide; std floored at `min_std`.
    pub fn from_actions(actions: &[f32], act_dim: usize, min_std: f64) -> Self {
        let n = (actions.len() / act_dim.max(1)).max(1) as f64;
        let mut mean = vec![0f64; act_dim];
        for r in actions.chunks_exact(act_dim) {
            for (m, a) in mean.iter_mut().zip(r) {
                *m += f64::from(*a) / n;
            }
        }
        let mut var = vec![0f64; act_dim];
        for r in actions.chunks_exact(act_dim) {
            for ((v, a), m) in var.iter_mut().zip(r).zip(&mean) {
                *v += (f64::from(*a) - m).powi(2) / n;
            }
        }
        ActionNorm {
            mean: mean.iter().map(|m| *m as f32).collect(),
            std: var.iter().map(|v| v.sqrt().max(min_std) as f32).collect(),
        }
    }

    /// Standardises rows in place.
    pub fn apply(&self, rows: &mut [f32]) {
        let d = self.mean.len();
        for r in rows.chunks_exact_mut(d) {
            for ((x, m), s) in r.iter_mut().zip(&self.mean).zip(&self.std) {
                *x = (*x - m) / s;
            }
        }
    }

    /// Undoes [`ActionNorm::apply`] in place.
    pub fn invert(&self, rows: &mut [f32]) {
        let d = self.mean.len();
        for r in rows.chunks_exact_mut(d) {
            for ((x, m), s) in r.iter_mut().zip(&self.mean).zip(&self.std) {
                *x = *x * s + m;
            }
        }
    }
}

/// A copy of `model` whose policy outputs `std * y + mean` where `model`
/// outputs `y` (`unfold`: the inverse), with the log std shifted by `ln std`.
pub fn fold_action_norm(model: &ActorCritic, an: &ActionNorm, unfold: bool) -> Result<ActorCritic> {
    let dev = &model.device;
    let last = model.arch.actor_hidden.len();
    let (wn, bn) = (format!("actor.{last}.weight"), format!("actor.{last}.bias"));
    let mut map = model.store.to_map();
    let s = Tensor::from_vec(an.std.clone(), (1, an.std.len()), dev)?;
    let m = Tensor::from_vec(an.mean.clone(), an.mean.len(), dev)?;
    let ln_s = Tensor::from_vec(
        an.std.iter().map(|v| v.ln()).collect::<Vec<f32>>(),
        an.std.len(),
        dev,
    )?;
    let get = |map: &std::collections::HashMap<String, Tensor>, k: &str| {
        map.get(k)
            .cloned()
            .ok_or_else(|| TrainError::Dimension(format!("model has no {k}")))
    };
    let (w, b, ls) = (
        get(&map, &wn)?,
        get(&map, &bn)?,
        get(&map, "actor.log_std")?,
    );
    let s1 = s.squeeze(0)?;
    let (w2, b2, ls2) = if unfold {
        (w.broadcast_div(&s)?, (b - &m)?.div(&s1)?, (ls - &ln_s)?)
    } else {
        (w.broadcast_mul(&s)?, (b.mul(&s1)? + &m)?, (ls + &ln_s)?)
    };
    map.insert(wn, w2);
    map.insert(bn, b2);
    map.insert("actor.log_std".into(), ls2);
    let out = ActorCritic::new(&model.arch, 0, dev)?;
    out.store.load_from(&map, "", Path::new("<fold>"))?;
    Ok(out)
}

/// The residual parameterisation of BC: the network predicts each action
/// component relative to a joint position it observes (in the normalised
/// action units of the joint limits), and checkpoints carry that skip
/// connection inside the weights (see [`fold_residual`]), so they map
/// observations to absolute actions in [-1, 1] like any other.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResidualBase {
    /// For each action component, the column of the flattened observation
    /// holding the joint position it is relative to.
    pub obs_index: Vec<usize>,
    /// Slope from that raw joint position (rad) to normalised action units.
    pub scale: Vec<f32>,
    /// Offset from that raw joint position to normalised action units.
    pub offset: Vec<f32>,
}

impl ResidualBase {
    /// The base of `kind` for observations concatenated from `obs_keys` and
    /// actions with joint `limits`; `None` for absolute actions. An error
    /// when the keys lack what the base needs.
    pub fn new(kind: Residual, obs_keys: &[String], limits: &[[f32; 2]]) -> Result<Option<Self>> {
        let offset_of = |key: &str| -> Option<usize> {
            let mut at = 0;
            for k in obs_keys {
                let (_, n) = OBS_KEYS.iter().find(|(name, _)| name == k)?;
                if k == key {
                    return Some(at);
                }
                at += n;
            }
            None
        };
        let missing = |what: &str| {
            TrainError::Config(format!(
                "residual = {kind:?} needs the observation key{what} in obs_keys"
            ))
        };
        let obs_index: Vec<usize> = match kind {
            Residual::Absolute => return Ok(None),
            Residual::JointPos => {
                let arm = offset_of("arm_joint_pos")
                    .ok_or_else(|| missing("s arm_joint_pos and hand_joint_pos"))?;
                let hand = offset_of("hand_joint_pos")
                    .ok_or_else(|| missing("s arm_joint_pos and hand_joint_pos"))?;
                (0..ARM_DOF)
                    .map(|i| arm + i)
                    .chain((0..HAND_DOF).map(|i| hand + i))
                    .collect()
            }
            Residual::PrevAction => {
                let p = offset_of("prev_action").ok_or_else(|| missing(" prev_action"))?;
                (0..ACTION_DIM).map(|i| p + i).collect()
            }
        };
        if obs_index.len() != limits.len() {
            return Err(TrainError::Dimension(format!(
                "the residual base has {} joints, the task {} actions",
                obs_index.len(),
                limits.len()
            )));
        }
        let scale = limits.iter().map(|[lo, hi]| 2.0 / (hi - lo)).collect();
        let offset = limits
            .iter()
            .map(|[lo, hi]| -(hi + lo) / (hi - lo))
            .collect();
        Ok(Some(ResidualBase {
            obs_index,
            scale,
            offset,
        }))
    }

    /// The base of `k` consecutive action rows side by side (action
    /// chunking): every row relative to the same observed positions.
    pub fn repeat(&self, k: usize) -> ResidualBase {
        ResidualBase {
            obs_index: self.obs_index.repeat(k),
            scale: self.scale.repeat(k),
            offset: self.offset.repeat(k),
        }
    }

    /// The distinct observation columns the base reads (in order of first
    /// use) and, per action component, the position of its column there:
    /// the components of an action chunk share their columns' carriers.
    fn columns(&self) -> (Vec<usize>, Vec<usize>) {
        let mut cols: Vec<usize> = Vec::new();
        let slot = self
            .obs_index
            .iter()
            .map(|j| match cols.iter().position(|c| c == j) {
                Some(q) => q,
                None => {
                    cols.push(*j);
                    cols.len() - 1
                }
            })
            .collect();
        (cols, slot)
    }

    /// The raw joint position of column `j` as an affine function `a x + c`
    /// of its normalised (and clipped) value `x`, as the network sees it.
    fn denorm(norm: &ObsNorm, j: usize) -> (f32, f32) {
        if norm.enabled {
            (
                (norm.var[j].sqrt() + norm.std_eps) as f32,
                norm.mean[j] as f32,
            )
        } else {
            (1.0, 0.0)
        }
    }

    /// Adds (`sign` 1) or subtracts (`sign` -1) the base of each raw
    /// observation row to the normalised action row beside it, computed
    /// from the normalised observation exactly as the folded network does.
    pub fn apply(&self, norm: &ObsNorm, obs: &[f32], actions: &mut [f32], sign: f32) {
        let (od, ad) = (norm.dim(), self.obs_index.len());
        if od == 0 || ad == 0 {
            return;
        }
        for (o, a) in obs.chunks_exact(od).zip(actions.chunks_exact_mut(ad)) {
            let mut xn = o.to_vec();
            norm.apply(&mut xn);
            for (i, ai) in a.iter_mut().enumerate() {
                let j = self.obs_index[i];
                let (s, c) = Self::denorm(norm, j);
                *ai += sign * ((s * xn[j] + c) * self.scale[i] + self.offset[i]);
            }
        }
    }
}

/// The hidden sizes of a policy with `base` folded in: two carrier units
/// per observation column the base reads, in every hidden layer.
pub fn residual_hidden(hidden: &[usize], base: &ResidualBase) -> Vec<usize> {
    let m = base.columns().0.len();
    hidden.iter().map(|h| h + 2 * m).collect()
}

/// A copy of `model` whose policy adds `base` (computed from its normalised
/// input under `norm`) to its mean action, as a plain ReLU MLP: each hidden
/// layer gains units carrying `relu(x_j)` and `relu(-x_j)` of each of the
/// base's observation columns (exact, since `x = relu(x) - relu(-x)` and those
/// units stay non-negative), and the output layer adds them with the
/// base's slope. `unfold` undoes it on a folded model (dropping those units).
pub fn fold_residual(
    model: &ActorCritic,
    base: &ResidualBase,
    norm: &ObsNorm,
    unfold: bool,
) -> Result<ActorCritic> {
    if model.arch.activation != Activation::Relu {
        return Err(TrainError::Config(
            "the residual parameterisation needs the relu activation".into(),
        ));
    }
    let dev = &model.device;
    let k = base.obs_index.len();
    let (cols, slot) = base.columns();
    let m = cols.len();
    let layers = model.arch.actor_hidden.len() + 1;
    let map = model.store.to_map();
    let get = |name: &str| -> Result<Tensor> {
        map.get(name)
            .cloned()
            .ok_or_else(|| TrainError::Dimension(format!("model has no {name}")))
    };
    if base.obs_index.iter().any(|j| *j >= model.arch.obs_dim) || k != model.arch.act_dim {
        return Err(TrainError::Dimension(
            "the residual base does not fit the policy".into(),
        ));
    }
    // Per action component: the output gain on the carried value and the constant.
    let (gain, konst): (Vec<f32>, Vec<f32>) = (0..k)
        .map(|i| {
            let (s, c) = ResidualBase::denorm(norm, base.obs_index[i]);
            (s * base.scale[i], c * base.scale[i] + base.offset[i])
        })
        .unzip();
    let mut out = model.store.to_map();
    let mut hidden = Vec::with_capacity(layers - 1);
    for l in 0..layers {
        let (wn, bn) = (format!("actor.{l}.weight"), format!("actor.{l}.bias"));
        let w = get(&wn)?.to_vec2::<f32>()?;
        let mut b = get(&bn)?.to_vec1::<f32>()?;
        let (fi, fo) = (w.len(), w.first().map_or(0, Vec::len));
        let last = l + 1 == layers;
        // Rows: inputs, columns: outputs; carriers are the last 2m of a hidden width.
        let (ri, ro) = match (unfold, l == 0, last) {
            (false, true, _) => (fi, if last { fo } else { fo + 2 * m }),
            (false, false, false) => (fi + 2 * m, fo + 2 * m),
            (false, false, true) => (fi + 2 * m, fo),
            (true, true, _) => (fi, if last { fo } else { fo - 2 * m }),
            (true, false, false) => (fi - 2 * m, fo - 2 * m),
            (true, false, true) => (fi - 2 * m, fo),
        };
        // A folded first layer feeds each carrier pair +-1 from its column:
        // anything else is not the fold this sidecar describes.
        if unfold && l == 0 && !last {
            let intact = fo >= 2 * m
                && cols.iter().enumerate().all(|(q, &j)| {
                    w.get(j)
                        .is_some_and(|row| row[fo - 2 * m + q] == 1.0 && row[fo - m + q] == -1.0)
                });
            if !intact {
                return Err(TrainError::Dimension(
                    "the checkpoint's weights do not carry the residual base its sidecar \
                     names (written by another version?)"
                        .into(),
                ));
            }
        }
        let mut w2 = vec![0f32; ri * ro];
        let (ci, co) = (ri.min(fi), ro.min(fo));
        for (r, row) in w.iter().enumerate().take(ci) {
            w2[r * ro..r * ro + co].copy_from_slice(&row[..co]);
        }
        if !unfold {
            let (hin, hout) = (fi, fo); // first carrier row / column
            match (l == 0, last) {
                (true, true) => {
                    for p in 0..k {
                        w2[base.obs_index[p] * ro + p] += gain[p];
                    }
                }
                (true, false) => {
                    for (q, &j) in cols.iter().enumerate() {
                        w2[j * ro + hout + q] = 1.0;
                        w2[j * ro + hout + m + q] = -1.0;
                    }
                }
                (false, false) => {
                    for q in 0..m {
                        w2[(hin + q) * ro + hout + q] = 1.0;
                        w2[(hin + m + q) * ro + hout + m + q] = 1.0;
                    }
                }
                (false, true) => {
                    for p in 0..k {
                        w2[(hin + slot[p]) * ro + p] += gain[p];
                        w2[(hin + m + slot[p]) * ro + p] -= gain[p];
                    }
                }
            }
        } else if l == 0 && last {
            for p in 0..k {
                w2[base.obs_index[p] * ro + p] -= gain[p];
            }
        }
        b.resize(ro, 0.0);
        if last {
            let sign = if unfold { -1.0 } else { 1.0 };
            for (bi, c) in b.iter_mut().zip(&konst) {
                *bi += sign * c;
            }
        } else {
            hidden.push(ro);
        }
        out.insert(wn, Tensor::from_vec(w2, (ri, ro), dev)?);
        out.insert(bn, Tensor::from_vec(b, ro, dev)?);
    }
    let arch = Arch {
        actor_hidden: hidden,
        ..model.arch.clone()
    };
    let folded = ActorCritic::new(&arch, 0, dev)?;
    folded.store.load_from(&out, "", Path::new("<fold>"))?;
    Ok(folded)
}

/// How a policy trained in BC's action space (standardised, relative to a
/// residual base) maps to the environment's absolute normalised actions,
/// and how its weights fold into a plain checkpoint and back. BC trains
/// through it and a warm-started BC-PPO keeps training through it, so
/// optimiser steps have the scale BC's did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActionTransform {
    /// Per-joint standardisation of the (residual) actions.
    pub action_norm: Option<ActionNorm>,
    /// The residual base added back in.
    pub base: Option<ResidualBase>,
}

impl ActionTransform {
    /// Policy-space action rows to environment actions, in place, given
    /// the raw observation rows they were chosen for.
    pub fn to_env(&self, norm: &ObsNorm, raw_obs: &[f32], actions: &mut [f32]) {
        if let Some(an) = &self.action_norm {
            an.invert(actions);
        }
        if let Some(b) = &self.base {
            b.apply(norm, raw_obs, actions, 1.0);
        }
    }

    /// Environment action rows to policy space, in place (the inverse of
    /// [`ActionTransform::to_env`]).
    pub fn from_env(&self, norm: &ObsNorm, raw_obs: &[f32], actions: &mut [f32]) {
        if let Some(b) = &self.base {
            b.apply(norm, raw_obs, actions, -1.0);
        }
        if let Some(an) = &self.action_norm {
            an.apply(actions);
        }
    }

    /// The checkpoint form of a policy-space `model`: the transform folded
    /// into its weights (see [`fold_action_norm`], [`fold_residual`]).
    pub fn fold(&self, model: &ActorCritic, norm: &ObsNorm) -> Result<ActorCritic> {
        let m = match &self.action_norm {
            Some(an) => fold_action_norm(model, an, false)?,
            None => model.clone(),
        };
        match &self.base {
            Some(b) => fold_residual(&m, b, norm, false),
            None => Ok(m),
        }
    }

    /// The policy-space model of a folded checkpoint (the inverse of
    /// [`ActionTransform::fold`]).
    pub fn unfold(&self, folded: &ActorCritic, norm: &ObsNorm) -> Result<ActorCritic> {
        let m = match &self.base {
            Some(b) => fold_residual(folded, b, norm, true)?,
            None => folded.clone(),
        };
        match &self.action_norm {
            Some(an) => fold_action_norm(&m, an, true),
            None => Ok(m),
        }
    }

    /// The transform a BC checkpoint was trained through, from its sidecar
    /// (the `residual` hyper-parameter and the action standardisation).
    pub fn of_checkpoint(meta: &CheckpointMeta, limits: &[[f32; 2]]) -> Result<Self> {
        let residual = match meta.hyper_parameters.get("residual") {
            Some(v) => serde_json::from_value::<Residual>(v.clone())
                .map_err(|e| TrainError::Config(format!("checkpoint residual setting: {e}")))?,
            None => Residual::Absolute,
        };
        Ok(ActionTransform {
            action_norm: meta.action_norm.clone(),
            base: ResidualBase::new(residual, &meta.obs_keys, limits)?
                .map(|b| b.repeat(meta.chunk)),
        })
    }
}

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
    /// [`super::BcConfig::chunk`]): the network outputs this many
    /// consecutive actions of the `action` layout, blended by temporal
    /// ensembling where it is deployed.
    #[serde(default = "one_action")]
    pub chunk: usize,
}

fn one_action() -> usize {
    1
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

/// A trained policy for inference: deterministic mean actions mapped to
/// joint targets.
pub struct Policy {
    /// The sidecar.
    pub meta: CheckpointMeta,
    /// The model.
    pub model: ActorCritic,
}

impl Policy {
    /// Loads a checkpoint for inference on the CPU.
    pub fn load(path: &Path) -> Result<Self> {
        let (meta, model) = load(path, &Device::Cpu)?;
        Ok(Policy { meta, model })
    }

    /// Checks that the policy fits a task's observation and action widths.
    pub fn check_dims(&self, obs: &Observation, act_dim: usize) -> Result<()> {
        let od = obs.flat(&self.meta.obs_keys)?.len();
        if od != self.meta.arch.obs_dim {
            return Err(TrainError::Dimension(format!(
                "the checkpoint expects {} observation values ({}), the task gives {od}",
                self.meta.arch.obs_dim,
                self.meta.obs_keys.join(" + ")
            )));
        }
        let chunk = self.meta.chunk;
        if act_dim * chunk != self.meta.arch.act_dim {
            return Err(TrainError::Dimension(format!(
                "the checkpoint outputs {} action values in chunks of {chunk}, the task takes {act_dim} per step",
                self.meta.arch.act_dim
            )));
        }
        Ok(())
    }

    /// Normalised mean action chunks (`chunk` actions per row, see
    /// [`CheckpointMeta::chunk`]) of raw flattened observations (row-major).
    pub fn mean_actions(&self, mut obs_rows: Vec<f32>) -> Result<Vec<f32>> {
        self.meta.obs_norm.apply(&mut obs_rows);
        let x = nn::matrix(obs_rows, self.meta.arch.obs_dim, &self.model.device)?;
        let mu = self.model.policy.forward_mean(&x)?;
        Ok(mu.flatten_all()?.to_vec1()?)
    }

    /// The temporal ensemble that turns this policy's chunks into one
    /// action per step, for `episodes` episodes run side by side.
    pub fn ensemble(&self, episodes: usize) -> super::eval::ChunkEnsemble {
        let chunk = self.meta.chunk;
        super::eval::ChunkEnsemble::new(chunk, self.meta.arch.act_dim / chunk, episodes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_moving_average_step_blends_the_weights_and_a_duplicate_owns_its_own() {
        let arch = Arch {
            obs_dim: 3,
            act_dim: 2,
            actor_hidden: vec![4],
            critic_hidden: vec![],
            activation: Activation::Relu,
            init_std: 0.5,
        };
        let a = ActorCritic::new(&arch, 1, &Device::Cpu).unwrap();
        let b = ActorCritic::new(&arch, 2, &Device::Cpu).unwrap();
        let avg = a.duplicate().unwrap();
        avg.average_towards(&b, 0.75).unwrap();
        let flat = |m: &ActorCritic, name: &str| {
            m.store.to_map()[name]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        for name in ["actor.0.weight", "actor.1.bias", "actor.log_std"] {
            let (x, y, z) = (flat(&a, name), flat(&b, name), flat(&avg, name));
            for i in 0..x.len() {
                let want = 0.75 * x[i] + 0.25 * y[i];
                assert!(
                    (z[i] - want).abs() < 1e-6,
                    "{name}[{i}]: {} vs {want}",
                    z[i]
                );
            }
        }
        // `a` itself did not move.
        let fresh = ActorCritic::new(&arch, 1, &Device::Cpu).unwrap();
        assert_eq!(flat(&a, "actor.0.weight"), flat(&fresh, "actor.0.weight"));
        let other = Arch { act_dim: 3, ..arch };
        let c = ActorCritic::new(&other, 1, &Device::Cpu).unwrap();
        assert!(avg.average_towards(&c, 0.5).is_err());
    }

    #[test]
    fn folding_the_residual_base_is_exact_and_invertible() {
        let keys: Vec<String> = ["object_pos", "arm_joint_pos", "hand_joint_pos"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let limits: Vec<[f32; 2]> = (0..ACTION_DIM).map(|i| [-1.0 - i as f32, 2.0]).collect();
        let base = ResidualBase::new(Residual::JointPos, &keys, &limits)
            .unwrap()
            .unwrap();
        assert_eq!(
            base.obs_index[0], 3,
            "arm joints follow the cube's 3 values"
        );
        assert!(ResidualBase::new(Residual::PrevAction, &keys, &limits).is_err());
        let od = 3 + ACTION_DIM;
        let mut rng = nn::rng(2);
        let rows = nn::randn(&mut rng, 4 * od);
        let mut norm = ObsNorm::new(od, true);
        norm.update(&nn::randn(&mut rng, 50 * od));
        for hidden in [vec![], vec![8], vec![8, 6]] {
            let arch = Arch {
                obs_dim: od,
                act_dim: ACTION_DIM,
                actor_hidden: hidden.clone(),
                critic_hidden: vec![],
                activation: Activation::Relu,
                init_std: 0.5,
            };
            let m = ActorCritic::new(&arch, 5, &Device::Cpu).unwrap();
            let folded = fold_residual(&m, &base, &norm, false).unwrap();
            assert_eq!(folded.arch.actor_hidden, residual_hidden(&hidden, &base));
            let mean = |m: &ActorCritic| {
                let mut x = rows.clone();
                norm.apply(&mut x);
                let t = nn::matrix(x, od, &Device::Cpu).unwrap();
                let y = m.policy.forward_mean(&t).unwrap();
                y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            };
            let mut want = mean(&m);
            base.apply(&norm, &rows, &mut want, 1.0);
            for (a, b) in want.iter().zip(mean(&folded)) {
                assert!((a - b).abs() < 1e-4, "{a} vs {b} ({hidden:?})");
            }
            let back = fold_residual(&folded, &base, &norm, true).unwrap();
            assert_eq!(back.arch, arch);
            for (a, b) in mean(&back).iter().zip(mean(&m)) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
    }
}
