//! Action transforms: the joint layout a policy's normalised outputs map
//! onto ([`ActionSpec`]), BC's per-joint standardisation ([`ActionNorm`])
//! and residual base ([`ResidualBase`]), their folds into a plain
//! checkpoint's weights and back, and [`ActionTransform`], which chains
//! them between a policy's action space and the environment's.

use std::path::Path;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::arm_action::{ArmAction, TWIST_NAMES};
use super::config::Residual;
use super::error::{Result, TrainError};
use super::model::{ActorCritic, Arch};
use super::nn::{Activation, ObsNorm};

/// The action layout a policy's normalised outputs map onto.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSpec {
    /// Action names: the joints', a twist's components first with
    /// [`ArmAction::Twist`].
    pub names: Vec<String>,
    /// Lower limits (rad, m), mapped from -1.
    pub lower: Vec<f32>,
    /// Upper limits (rad, m), mapped from +1.
    pub upper: Vec<f32>,
    /// What the arm's values command (joint targets in sidecars written
    /// before there was a choice).
    #[serde(default)]
    pub arm: ArmAction,
}

impl ActionSpec {
    /// `robot`'s action joints with the simulator's `limits` of them.
    pub fn from_limits(robot: &dexbridge_robot::joints::RobotTable, limits: &[[f32; 2]]) -> Self {
        ActionSpec {
            names: robot.action_joints().map(String::from).collect(),
            lower: limits.iter().map(|l| l[0]).collect(),
            upper: limits.iter().map(|l| l[1]).collect(),
            arm: ArmAction::Joints,
        }
    }

    /// Normalised action values (clamped to [-1, 1]) to the environment's
    /// joint targets, given its previous ones `prev` (which a twist moves
    /// the arm from).
    pub fn env_targets(&self, norm: &[f32], prev: &[f32]) -> Result<Vec<f32>> {
        let raw = super::demos::denormalise_action(norm, &self.limits());
        self.arm.env_targets(&raw, prev)
    }

    /// The number of joint targets these actions drive.
    pub fn env_width(&self) -> usize {
        self.arm.env_width(self.lower.len())
    }

    /// Checks a sidecar's `action`: as many names as lower and upper
    /// limits, at least one joint, each lower limit finite and below its
    /// upper. The error names the field.
    pub fn check(&self) -> std::result::Result<(), String> {
        let n = self.lower.len();
        if n == 0 || self.upper.len() != n || self.names.len() != n {
            return Err(format!(
                "action has {} names, {n} lower and {} upper limits (must be as many, at least 1)",
                self.names.len(),
                self.upper.len()
            ));
        }
        for (i, (lo, hi)) in self.lower.iter().zip(&self.upper).enumerate() {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!(
                    "action.lower[{i}] / action.upper[{i}] are {lo} / {hi} (must be finite, lower < upper)"
                ));
            }
        }
        Ok(())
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

    /// Checks a sidecar's `action_norm` for `dim` action values: `mean`
    /// and `std` `dim` long, finite, `std` > 0. The error names the field.
    pub fn check(&self, dim: usize) -> std::result::Result<(), String> {
        for (field, v) in [("mean", &self.mean), ("std", &self.std)] {
            if v.len() != dim {
                return Err(format!(
                    "action_norm.{field} has {} values, the network outputs {dim}",
                    v.len()
                ));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!(
                    "action_norm.{field}[{i}] is {} (must be finite)",
                    v[i]
                ));
            }
        }
        if let Some(i) = self.std.iter().position(|x| *x <= 0.0) {
            return Err(format!(
                "action_norm.std[{i}] is {} (must be > 0)",
                self.std[i]
            ));
        }
        Ok(())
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
    /// The base of `kind` for observations concatenated from `obs_keys` (of
    /// a task whose keys have the sizes `key_sizes`, see
    /// [`crate::sim::TaskKind::obs_keys`]) and actions with joint `limits`;
    /// `None` for absolute actions. An error when the keys lack what the
    /// base needs.
    pub fn new(
        kind: Residual,
        key_sizes: &[(&str, usize)],
        obs_keys: &[String],
        limits: &[[f32; 2]],
    ) -> Result<Option<Self>> {
        let size_of = |key: &str| key_sizes.iter().find(|(k, _)| *k == key).map(|(_, n)| *n);
        let offset_of = |key: &str| -> Option<usize> {
            let mut at = 0;
            for k in obs_keys {
                let n = size_of(k)?;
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
                let (na, nh) = (
                    size_of("arm_joint_pos").unwrap_or(0),
                    size_of("hand_joint_pos").unwrap_or(0),
                );
                (0..na)
                    .map(|i| arm + i)
                    .chain((0..nh).map(|i| hand + i))
                    .collect()
            }
            Residual::PrevAction => {
                let p = offset_of("prev_action").ok_or_else(|| missing(" prev_action"))?;
                (0..size_of("prev_action").unwrap_or(0))
                    .map(|i| p + i)
                    .collect()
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

    /// The base with its first `drop` components removed and `n` leading
    /// components that add nothing (the values of a twist, which steps from
    /// no observed target).
    pub fn pass_through_leading(&self, drop: usize, n: usize) -> ResidualBase {
        let keep = drop.min(self.obs_index.len());
        // Read a column the rest reads anyway, so folding adds no carriers.
        let col = self.obs_index.get(keep).copied().unwrap_or(0);
        let lead = |v: &[f32]| [vec![0.0; n], v[keep..].to_vec()].concat();
        ResidualBase {
            obs_index: [vec![col; n], self.obs_index[keep..].to_vec()].concat(),
            scale: lead(&self.scale),
            offset: lead(&self.offset),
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
}

/// The transform of [`super::config::ActionCentre::Previous`] on `task`:
/// each joint action relative to the observed previous target
/// (`prev_action`, a [`Residual::PrevAction`] base), one policy unit the
/// largest step the velocity limit allows in a control period, for the
/// policy's `action` layout. A twist ([`ArmAction::Twist`]) is not a
/// target: its values pass through unchanged (zero holds the flange).
pub fn previous_target_transform(
    task: crate::sim::TaskKind,
    obs_keys: &[String],
    action: &ActionSpec,
) -> Result<ActionTransform> {
    let limits = action.limits();
    // The base reads every previous target; a twist's arm joints are dropped.
    let (twist, skipped) = match action.arm {
        ArmAction::Joints => (0, 0),
        ArmAction::Twist => (TWIST_NAMES.len(), dexbridge_robot::kinematics::panda::DOF),
    };
    if limits.len() < twist {
        return Err(TrainError::Dimension(format!(
            "a twist of {twist} values in an action of {}",
            limits.len()
        )));
    }
    let mut targets = vec![[-1.0, 1.0]; skipped];
    targets.extend_from_slice(&limits[twist..]);
    let base = ResidualBase::new(Residual::PrevAction, task.obs_keys(), obs_keys, &targets)
        .map_err(|e| match e {
            TrainError::Config(_) => TrainError::Config(
                "action_centre = \"previous\" needs the observation key prev_action in obs_keys"
                    .into(),
            ),
            e => e,
        })?
        .map(|b| b.pass_through_leading(skipped, twist));
    let step = crate::sim::VELOCITY_LIMIT * crate::sim::CONTROL_DT;
    let std = limits
        .iter()
        .enumerate()
        .map(|(i, [lo, hi])| {
            if i < twist {
                1.0
            } else {
                2.0 * step / (hi - lo)
            }
        })
        .collect();
    Ok(ActionTransform {
        action_norm: Some(ActionNorm {
            mean: vec![0.0; limits.len()],
            std,
        }),
        base,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::OBS_KEYS;
    use crate::train::nn;
    use candle_core::Device;
    use dexbridge_robot::joints::ACTION_DIM;

    #[test]
    fn a_unit_previous_target_action_is_one_rate_limited_step() {
        let task = crate::sim::TaskKind::FrankaLift;
        let keys: Vec<String> = task.obs_keys().iter().map(|(k, _)| k.to_string()).collect();
        let width: usize = task.obs_keys().iter().map(|(_, n)| n).sum();
        let mut limits = vec![[-2.5f32, 1.5]; 7];
        limits.push([0.0, 0.04]);
        let spec = ActionSpec::from_limits(task.robot(), &limits);
        let t = previous_target_transform(task, &keys, &spec).unwrap();
        let at = width - 3 - 8; // prev_action sits before object_in_eef
        let prev = [0.3f32, -1.0, 0.0, -2.0, 0.5, 1.0, 0.7, 0.02];
        let mut obs = vec![0f32; width];
        obs[at..at + 8].copy_from_slice(&prev);
        let norm = ObsNorm::new(width, false);
        let step = crate::sim::VELOCITY_LIMIT * crate::sim::CONTROL_DT;
        for u in [1.0f32, -0.5, 0.0] {
            let mut a = vec![u; 8];
            t.to_env(&norm, &obs, &mut a);
            for i in 0..8 {
                let [lo, hi] = limits[i];
                let target = lo + (a[i] + 1.0) / 2.0 * (hi - lo);
                assert!(
                    (target - prev[i] - u * step).abs() < 1e-5,
                    "joint {i}, u {u}: {target} from {}",
                    prev[i]
                );
            }
        }
        // Without the previous action in the observation there is no base.
        let e = previous_target_transform(task, &keys[..3], &spec).unwrap_err();
        assert!(
            e.to_string()
                .contains("needs the observation key prev_action"),
            "{e}"
        );
    }

    #[test]
    fn after_a_twist_the_hand_steps_from_its_previous_target() {
        let task = crate::sim::TaskKind::FrankaReachPose;
        let keys: Vec<String> = task.obs_keys().iter().map(|(k, _)| k.to_string()).collect();
        let width: usize = task.obs_keys().iter().map(|(_, n)| n).sum();
        let robot = task.robot();
        let names: Vec<String> = robot.action_joints().map(String::from).collect();
        let joint_limits: Vec<[f32; 2]> = (0..names.len())
            .map(|i| [-1.0 - 0.1 * i as f32, 1.5])
            .collect();
        let (names, limits) = ArmAction::Twist
            .layout(&names, &joint_limits, robot.arm_dof())
            .unwrap();
        let spec = ActionSpec {
            names,
            lower: limits.iter().map(|l| l[0]).collect(),
            upper: limits.iter().map(|l| l[1]).collect(),
            arm: ArmAction::Twist,
        };
        let t = previous_target_transform(task, &keys, &spec).unwrap();
        // prev_action (22 targets) sits before goal_in_eef (6) and tip_gap (3).
        let at = width - 9 - 22;
        let prev: Vec<f32> = (0..22).map(|i| 0.05 * i as f32 - 0.5).collect();
        let mut obs = vec![0f32; width];
        obs[at..at + 22].copy_from_slice(&prev);
        let norm = ObsNorm::new(width, false);
        let step = crate::sim::VELOCITY_LIMIT * crate::sim::CONTROL_DT;
        for u in [1.0f32, -0.5, 0.0] {
            let mut a = vec![u; 21];
            t.to_env(&norm, &obs, &mut a);
            // The twist passes through; each hand joint steps from its own target.
            assert_eq!(a[..6], [u; 6]);
            for j in 6..21 {
                let [lo, hi] = limits[j];
                let target = lo + (a[j] + 1.0) / 2.0 * (hi - lo);
                let p = prev[j + 1];
                assert!(
                    (target - p - u * step).abs() < 1e-5,
                    "{j}: {target} from {p}"
                );
            }
        }
    }

    #[test]
    fn folding_the_residual_base_is_exact_and_invertible() {
        let keys: Vec<String> = ["object_pos", "arm_joint_pos", "hand_joint_pos"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let limits: Vec<[f32; 2]> = (0..ACTION_DIM).map(|i| [-1.0 - i as f32, 2.0]).collect();
        let base = ResidualBase::new(Residual::JointPos, &OBS_KEYS, &keys, &limits)
            .unwrap()
            .unwrap();
        assert_eq!(
            base.obs_index[0], 3,
            "arm joints follow the cube's 3 values"
        );
        assert!(ResidualBase::new(Residual::PrevAction, &OBS_KEYS, &keys, &limits).is_err());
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
                value_heads: 1,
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
