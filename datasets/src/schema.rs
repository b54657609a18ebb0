//! Typed schema: environment arguments, the action layout and its
//! normalisation, episode metadata and owned episode data.
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::{DatasetError, Result};

/// The joints an action vector drives, in order, with their limits (radians).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionLayout {
    /// Joint names, one per action component.
    pub names: Vec<String>,
    /// Lower limits, mapped to -1.
    pub lower: Vec<f32>,
    /// Upper limits, mapped to +1.
    pub upper: Vec<f32>,
}

impl ActionLayout {
    /// Number of action components.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// Whether the layout has no components.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Checks that the three vectors agree and every range is non-empty and finite.
    pub fn validate(&self) -> Result<()> {
        if self.names.is_empty() {
            return Err(DatasetError::Invalid("action layout has no joints".into()));
        }
        if self.lower.len() != self.names.len() || self.upper.len() != self.names.len() {
            return Err(DatasetError::Invalid(format!(
                "action layout has {} names, {} lower and {} upper limits",
                self.names.len(),
                self.lower.len(),
                self.upper.len()
            )));
        }
        for (i, name) in self.names.iter().enumerate() {
            let (lo, hi) = (self.lower[i], self.upper[i]);
            if !(lo.is_finite() && hi.is_finite() && hi > lo) {
                return Err(DatasetError::Invalid(format!(
                    "action layout joint {name}: limits [{lo}, {hi}] are not a finite, non-empty range"
                )));
            }
        }
        Ok(())
    }

    /// Maps raw joint targets (radians) to [-1, 1], clamping values outside the limits.
    pub fn normalise(&self, raw: &[f32], out: &mut [f32]) {
        let n = self.len();
        for (i, (r, o)) in raw.iter().zip(out.iter_mut()).enumerate() {
            let j = i % n;
            let (lo, hi) = (self.lower[j], self.upper[j]);
            *o = (2.0 * (r - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0);
        }
    }

    /// Maps normalised actions in [-1, 1] back to joint targets (radians).
    pub fn denormalise(&self, norm: &[f32], out: &mut [f32]) {
        let n = self.len();
        for (i, (a, o)) in norm.iter().zip(out.iter_mut()).enumerate() {
            let j = i % n;
            let (lo, hi) = (self.lower[j], self.upper[j]);
            *o = lo + (a + 1.0) * 0.5 * (hi - lo);
        }
    }
}

/// `env_kwargs` of [`EnvArgs`]: what a policy needs to know about the recording setup.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvKwargs {
    /// Task name (e.g. `lift_cube`).
    pub task: String,
    /// Robot name (e.g. `ur5_adapt_hand`).
    pub robot: String,
    /// Control rate in Hz.
    pub control_rate_hz: f64,
    /// Observation keys recorded under `obs/` and `next_obs/`.
    pub obs_keys: Vec<String>,
    /// The action components and their limits.
    pub action_layout: ActionLayout,
    /// How `actions` are normalised (always `joint_limits_to_unit`: linear map of
    /// `[lower, upper]` to `[-1, 1]`; `actions_raw` keeps radians).
    pub action_normalization: String,
    /// Anything else the producer wants to record.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// The normalisation tag written in [`EnvKwargs::action_normalization`].
pub const ACTION_NORMALIZATION: &str = "joint_limits_to_unit";

/// robomimic's `data.attrs["env_args"]`, stored as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvArgs {
    /// Environment name.
    pub env_name: String,
    /// robomimic environment type integer.
    #[serde(rename = "type")]
    pub env_type: i64,
    /// Environment keyword arguments.
    pub env_kwargs: EnvKwargs,
}

impl EnvArgs {
    /// Builds env args with the standard normalisation tag and no extras.
    pub fn new(
        env_name: &str,
        task: &str,
        robot: &str,
        control_rate_hz: f64,
        obs_keys: Vec<String>,
        action_layout: ActionLayout,
    ) -> Self {
        Self {
            env_name: env_name.to_string(),
            env_type: 4,
            env_kwargs: EnvKwargs {
                task: task.to_string(),
                robot: robot.to_string(),
                control_rate_hz,
                obs_keys,
                action_layout,
                action_normalization: ACTION_NORMALIZATION.to_string(),
                extra: BTreeMap::new(),
            },
        }
    }

    /// Checks the action layout and the normalisation tag.
    pub fn validate(&self) -> Result<()> {
        self.env_kwargs.action_layout.validate()?;
        if self.env_kwargs.action_normalization != ACTION_NORMALIZATION {
            return Err(DatasetError::Invalid(format!(
                "unsupported action normalisation {:?}",
                self.env_kwargs.action_normalization
            )));
        }
        Ok(())
    }

    /// The JSON written into `data.attrs["env_args"]`.
    pub fn to_json(&self) -> String {
        // Serialising plain data with string keys cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// Who produced an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// A human teleoperator.
    Teleop,
    /// A scripted or synthetic generator.
    Synthetic,
    /// A learned policy rollout.
    Policy,
}

impl Source {
    /// The lowercase name stored in files.
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Teleop => "teleop",
            Source::Synthetic => "synthetic",
            Source::Policy => "policy",
        }
    }
}

impl std::str::FromStr for Source {
    type Err = DatasetError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "teleop" => Ok(Source::Teleop),
            "synthetic" => Ok(Source::Synthetic),
            "policy" => Ok(Source::Policy),
            other => Err(DatasetError::Invalid(format!(
                "unknown source {other:?} (expected teleop, synthetic or policy)"
            ))),
        }
    }
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Per-episode metadata (the `data/demo_N` attributes besides `num_samples`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Whether the task succeeded.
    pub success: bool,
    /// Who produced the episode.
    pub source: Source,
    /// Simulator seed.
    pub seed: u64,
    /// Operator name (empty for non-teleop episodes).
    pub operator: String,
    /// Creation time, RFC 3339 UTC.
    pub created: String,
    /// Wall-clock duration in seconds.
    pub duration_s: f64,
    /// Free-form tags (e.g. `bad`).
    pub tags: Vec<String>,
}

/// A row-major `rows × cols` f32 matrix, one row per step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Matrix {
    /// Columns (the per-step dimension).
    pub cols: usize,
    /// Row-major values, `rows * cols` long.
    pub data: Vec<f32>,
}

impl Matrix {
    /// Wraps row-major data.
    pub fn new(cols: usize, data: Vec<f32>) -> Self {
        Self { cols, data }
    }

    /// Number of rows (steps).
    pub fn rows(&self) -> usize {
        self.data.len().checked_div(self.cols).unwrap_or(0)
    }

    /// One row.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// One column over all rows.
    pub fn column(&self, j: usize) -> Vec<f32> {
        (0..self.rows())
            .map(|i| self.data[i * self.cols + j])
            .collect()
    }
}

/// One episode, owned, as handed to the recorder.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Episode {
    /// Metadata.
    pub meta: Option<EpisodeMeta>,
    /// Raw joint targets in radians, `T × action_dim`, in layout order.
    pub actions_raw: Matrix,
    /// Per-step reward.
    pub rewards: Vec<f32>,
    /// Per-step done flag (0 or 1).
    pub dones: Vec<u8>,
    /// Simulator states, `T × S`, enough to restore the simulator exactly.
    pub states: Matrix,
    /// Observations by key, each `T × dim`.
    pub obs: BTreeMap<String, Matrix>,
    /// Next observations by key, each `T × dim`.
    pub next_obs: BTreeMap<String, Matrix>,
    /// Raw tracking frames (teleop), `T × K`.
    pub tracking: Option<Matrix>,
    /// Per-step u8 flags stored as top-level datasets (e.g. `tracking_stale`).
    pub flags: BTreeMap<String, Vec<u8>>,
}

/// Dataset names an episode flag may not take.
pub(crate) const RESERVED_KEYS: &[&str] = &[
    "actions",
    "actions_raw",
    "rewards",
    "dones",
    "states",
    "obs",
    "next_obs",
    "tracking",
];

/// Checks that a name is safe as an HDF5 link name and a mask name.
pub(crate) fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
        && !s.starts_with('.')
}

impl Episode {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Whether the episode has no steps.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Checks shapes against each other and the env args.
    pub fn validate(&self, env: &EnvArgs) -> Result<()> {
        let t = self.len();
        let bad = |what: String| Err(DatasetError::Invalid(format!("episode: {what}")));
        if self.meta.is_none() {
            return bad("no metadata".into());
        }
        if t == 0 {
            return bad("no steps".into());
        }
        let a = env.env_kwargs.action_layout.len();
        if self.actions_raw.cols != a || self.actions_raw.data.len() != t * a {
            return bad(format!(
                "actions_raw is {}×{} values, expected {t}×{a}",
                self.actions_raw.rows(),
                self.actions_raw.cols
            ));
        }
        if self.actions_raw.data.iter().any(|v| !v.is_finite()) {
            return bad("actions_raw holds non-finite values".into());
        }
        if self.dones.len() != t {
            return bad(format!("{} dones for {t} steps", self.dones.len()));
        }
        let check = |name: &str, m: &Matrix| -> Result<()> {
            if m.cols == 0 || m.data.len() != t * m.cols {
                return Err(DatasetError::Invalid(format!(
                    "episode: {name} has {} values, not {t} rows of {}",
                    m.data.len(),
                    m.cols
                )));
            }
            Ok(())
        };
        check("states", &self.states)?;
        if self.obs.keys().ne(self.next_obs.keys()) {
            return bad("obs and next_obs have different keys".into());
        }
        for (k, m) in &self.obs {
            if !valid_name(k) {
                return bad(format!("observation key {k:?} is not a valid name"));
            }
            check(&format!("obs/{k}"), m)?;
            let n = &self.next_obs[k];
            check(&format!("next_obs/{k}"), n)?;
            if n.cols != m.cols {
                return bad(format!("obs/{k} and next_obs/{k} differ in width"));
            }
        }
        if let Some(tr) = &self.tracking {
            check("tracking", tr)?;
        }
        for (k, f) in &self.flags {
            if !valid_name(k) || RESERVED_KEYS.contains(&k.as_str()) {
                return bad(format!("flag name {k:?} is invalid or reserved"));
            }
            if f.len() != t {
                return bad(format!("flag {k} has {} values for {t} steps", f.len()));
            }
        }
        Ok(())
    }
}

/// `demo_<n>`.
pub fn demo_name(n: u64) -> String {
    format!("demo_{n}")
}

/// The integer of `demo_<n>`, if the name has that form.
pub fn demo_index(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("demo_")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalise_roundtrip_and_clamp() {
        let l = ActionLayout {
            names: vec!["a".into(), "b".into()],
            lower: vec![-1.0, 0.0],
            upper: vec![1.0, 2.0],
        };
        let raw = [0.5, 1.0, 3.0, -5.0];
        let mut n = [0.0; 4];
        l.normalise(&raw, &mut n);
        assert_eq!(n, [0.5, 0.0, 1.0, -1.0]);
        let mut back = [0.0; 4];
        l.denormalise(&n, &mut back);
        assert!((back[0] - 0.5).abs() < 1e-6 && (back[1] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn demo_names() {
        assert_eq!(demo_index("demo_12"), Some(12));
        assert_eq!(demo_index("demo_"), None);
        assert_eq!(demo_index("demo_1a"), None);
        assert_eq!(demo_name(3), "demo_3");
    }
}
