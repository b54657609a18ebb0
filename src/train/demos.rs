//! Expert state-action pairs for BC and BC-PPO: a [`DemoSet`] of flattened
//! observations (the configured keys, concatenated) and normalised actions,
//! loaded from an HDF5 dataset through `dexbridge_datasets` honouring its
//! filter keys (`mask/train`, `mask/valid`), or recorded in memory from the
//! scripted expert.

use std::path::Path;

use dexbridge_datasets::Dataset;
use serde::{Deserialize, Serialize};

use super::error::{Result, TrainError};
use crate::sim::{Env, Observation, TaskSpec};

/// Flattened demonstrations: `len()` rows of `obs_dim` observations and
/// `act_dim` normalised actions, grouped into episodes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DemoSet {
    /// Row-major observations.
    pub obs: Vec<f32>,
    /// Row-major normalised actions in [-1, 1].
    pub actions: Vec<f32>,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Demo names, one per episode.
    pub episodes: Vec<String>,
    /// Steps of each episode.
    pub episode_len: Vec<usize>,
}

impl DemoSet {
    /// An empty set of the given widths.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        DemoSet {
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }

    /// Number of state-action pairs.
    pub fn len(&self) -> usize {
        self.actions.len().checked_div(self.act_dim).unwrap_or(0)
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends one episode.
    pub fn push_episode(&mut self, name: &str, obs: &[f32], actions: &[f32]) -> Result<()> {
        let t = actions.len() / self.act_dim.max(1);
        if obs.len() != t * self.obs_dim || actions.len() != t * self.act_dim {
            return Err(TrainError::Dimension(format!(
                "episode {name}: {} observation values and {} action values do not make {t} steps of {} + {}",
                obs.len(),
                actions.len(),
                self.obs_dim,
                self.act_dim
            )));
        }
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(actions);
        self.episodes.push(name.to_string());
        self.episode_len.push(t);
        Ok(())
    }

    /// Observation row `i`.
    pub fn obs_row(&self, i: usize) -> &[f32] {
        &self.obs[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    /// Action row `i`.
    pub fn action_row(&self, i: usize) -> &[f32] {
        &self.actions[i * self.act_dim..(i + 1) * self.act_dim]
    }

    /// The same steps with each action row widened to `k` rows: its own
    /// and the next `k - 1` of its episode (the episode's last action
    /// repeated past its end), the targets of action chunking.
    pub fn chunked(&self, k: usize) -> DemoSet {
        let ad = self.act_dim;
        let mut out = DemoSet {
            actions: Vec::with_capacity(self.actions.len() * k),
            act_dim: ad * k,
            ..self.clone()
        };
        let mut start = 0;
        for &t in &self.episode_len {
            for i in 0..t {
                for j in 0..k {
                    out.actions
                        .extend_from_slice(self.action_row(start + (i + j).min(t - 1)));
                }
            }
            start += t;
        }
        out
    }

    /// Gathers rows `idx` into (observations, actions).
    pub fn gather(&self, idx: &[usize]) -> (Vec<f32>, Vec<f32>) {
        let mut o = Vec::with_capacity(idx.len() * self.obs_dim);
        let mut a = Vec::with_capacity(idx.len() * self.act_dim);
        for &i in idx {
            o.extend_from_slice(self.obs_row(i));
            a.extend_from_slice(self.action_row(i));
        }
        (o, a)
    }
}

/// Where the demos of a run came from (written into checkpoints).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DemoSource {
    /// Dataset path, or a description of an in-memory source.
    pub dataset: String,
    /// Filter key of the training demos.
    pub train_key: String,
    /// Filter key of the validation demos (empty = none).
    pub valid_key: String,
    /// Task recorded in the dataset's env args.
    pub task: String,
    /// Training episodes.
    pub train_episodes: usize,
    /// Validation episodes.
    pub valid_episodes: usize,
}

/// Training and validation demos.
#[derive(Debug, Clone)]
pub struct Demos {
    /// From the training filter key.
    pub train: DemoSet,
    /// From the validation filter key (possibly empty).
    pub valid: DemoSet,
    /// Provenance.
    pub source: DemoSource,
    /// Joint limits the stored actions were normalised with (`None` = the simulator's).
    pub action_limits: Option<Vec<[f32; 2]>>,
}

impl Demos {
    /// Re-expresses the actions in the normalisation of `limits` (the
    /// simulator's), if they were stored with other limits; a different
    /// action width is an error.
    pub fn renormalise(&mut self, limits: &[[f32; 2]]) -> Result<()> {
        let Some(src) = self.action_limits.take() else {
            return Ok(());
        };
        if src.len() != limits.len() {
            return Err(TrainError::Dimension(format!(
                "the dataset's action layout has {} joints, the task {}",
                src.len(),
                limits.len()
            )));
        }
        if src.as_slice() == limits {
            return Ok(());
        }
        for set in [&mut self.train, &mut self.valid] {
            let ad = set.act_dim;
            if ad != limits.len() {
                continue;
            }
            for row in set.actions.chunks_mut(ad) {
                let raw = denormalise_action(row, &src);
                row.copy_from_slice(&normalise_action(&raw, limits));
            }
        }
        Ok(())
    }
}

/// The per-step flag of teleop recordings that marks steps the safety gate
/// held the robot on.
pub const HELD_FLAG: &str = "safety_hold";

/// How the filter keys asked for fit those a dataset has: see
/// [`resolve_filter_keys`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FilterKeys {
    /// Use the keys asked for: they exist, or the dataset has no
    /// `KEY_train`/`KEY_valid` pair to offer instead (loading then fails
    /// naming the keys it has).
    AsAsked,
    /// The default keys were asked for, `mask/train` is missing and the
    /// dataset has exactly one pair: use it.
    Only {
        /// Its training key, `KEY_train`.
        train: String,
        /// Its validation key, `KEY_valid` (empty when none was asked for).
        valid: String,
    },
    /// A key asked for is missing; choose one of the dataset's pairs.
    Choose {
        /// The first key asked for that the dataset lacks.
        missing: String,
        /// Its `(KEY_train, KEY_valid)` pairs (`train`/`valid` included), in name order.
        pairs: Vec<(String, String)>,
    },
}

/// The default training filter key (`mask/train`).
pub const DEFAULT_TRAIN_KEY: &str = "train";
/// The default validation filter key (`mask/valid`).
pub const DEFAULT_VALID_KEY: &str = "valid";

/// Resolves the filter keys `train_key` and `valid_key` (empty = none)
/// against the dataset's keys `available`. A pair is a `KEY_train` with
/// its `KEY_valid` (as `dataset split --filter-key KEY` writes), or
/// `train` with `valid`. When a key asked for is missing and the dataset
/// has pairs, the defaults (`train`, with `valid` or none) are replaced by
/// its only pair; any other request is answered with the pairs to choose
/// from.
pub fn resolve_filter_keys(available: &[String], train_key: &str, valid_key: &str) -> FilterKeys {
    let has = |k: &str| available.iter().any(|a| a == k);
    let missing = if !has(train_key) {
        train_key
    } else if !valid_key.is_empty() && !has(valid_key) {
        valid_key
    } else {
        return FilterKeys::AsAsked;
    };
    let pairs: Vec<(String, String)> = available
        .iter()
        .filter_map(|k| {
            let base = k.strip_suffix(DEFAULT_TRAIN_KEY)?;
            if !(base.is_empty() || base.ends_with('_')) {
                return None;
            }
            let valid = format!("{base}{DEFAULT_VALID_KEY}");
            has(&valid).then(|| (k.clone(), valid))
        })
        .collect();
    if pairs.is_empty() {
        return FilterKeys::AsAsked;
    }
    let defaults =
        train_key == DEFAULT_TRAIN_KEY && (valid_key == DEFAULT_VALID_KEY || valid_key.is_empty());
    match pairs.as_slice() {
        [(train, valid)] if defaults && missing == train_key => FilterKeys::Only {
            train: train.clone(),
            valid: if valid_key.is_empty() {
                String::new()
            } else {
                valid.clone()
            },
        },
        _ => FilterKeys::Choose {
            missing: missing.to_string(),
            pairs,
        },
    }
}

/// Loads the demos of filter keys `train_key` and `valid_key` (empty =
/// none) from an HDF5 dataset, concatenating `obs/<key>` for `obs_keys` and
/// reading the normalised `actions`. Steps flagged [`HELD_FLAG`] are left
/// out: there the robot held still whatever the operator did, and the
/// identical held states would teach a policy to wait at the start. So
/// are idle steps, where no joint target moved by `idle_below` (rad) or more
/// since the step before (0 keeps them): see [`super::config::BcConfig::idle_below`].
pub fn load_hdf5(
    path: &Path,
    obs_keys: &[String],
    train_key: &str,
    valid_key: &str,
    idle_below: f32,
) -> Result<Demos> {
    let ds = Dataset::open(path)?;
    let revision = ds.env_args().env_kwargs.extra.get("sim_revision");
    crate::sim::warn_other_revision(
        &format!("dataset {}", path.display()),
        revision.and_then(|v| v.as_u64()).map(|v| v as u32),
    );
    let layout = &ds.env_args().env_kwargs.action_layout;
    let act_dim = layout.len();
    let limits: Vec<[f32; 2]> = layout
        .lower
        .iter()
        .zip(&layout.upper)
        .map(|(l, u)| [*l, *u])
        .collect();
    // Radians per normalised unit of each joint.
    let half_range: Vec<f32> = limits.iter().map(|[l, u]| 0.5 * (u - l)).collect();
    let read = |key: &str| -> Result<DemoSet> {
        let names = ds.mask(key)?.to_vec();
        let mut set: Option<DemoSet> = None;
        for name in &names {
            let actions = ds.read_key(name, "actions")?;
            let t = actions.rows();
            let mut cols = Vec::new();
            for k in obs_keys {
                let m = ds.read_key(name, &format!("obs/{k}"))?;
                if m.rows() != t {
                    return Err(TrainError::Dimension(format!(
                        "{name}: obs/{k} has {} steps but actions have {t}",
                        m.rows()
                    )));
                }
                cols.push(m);
            }
            // Steps the teleop safety gate held carry the gate's hold, not
            // the operator's command (before calibration, during dropouts).
            let held = if ds.has_key(name, HELD_FLAG) {
                ds.read_u8(name, HELD_FLAG)?
            } else {
                Vec::new()
            };
            if !held.is_empty() && held.len() != t {
                return Err(TrainError::Dimension(format!(
                    "{name}: {HELD_FLAG} has {} steps but actions have {t}",
                    held.len()
                )));
            }
            let idle = |i: usize| {
                i > 0
                    && actions
                        .row(i)
                        .iter()
                        .zip(actions.row(i - 1))
                        .zip(&half_range)
                        .all(|((a, b), h)| (a - b).abs() * h < idle_below)
            };
            let keep: Vec<usize> = (0..t)
                .filter(|&i| held.get(i).is_none_or(|&h| h == 0) && !idle(i))
                .collect();
            let obs_dim: usize = cols.iter().map(|m| m.cols).sum();
            let mut obs = Vec::with_capacity(keep.len() * obs_dim);
            let mut acts = Vec::with_capacity(keep.len() * actions.cols);
            for &i in &keep {
                for m in &cols {
                    obs.extend_from_slice(m.row(i));
                }
                acts.extend_from_slice(actions.row(i));
            }
            let s = set.get_or_insert_with(|| DemoSet::new(obs_dim, actions.cols));
            if s.obs_dim != obs_dim || s.act_dim != actions.cols {
                return Err(TrainError::Dimension(format!(
                    "{name}: {obs_dim} observation / {} action values per step, earlier demos had {} / {}",
                    actions.cols, s.obs_dim, s.act_dim
                )));
            }
            s.push_episode(name, &obs, &acts)?;
        }
        Ok(set.unwrap_or_else(|| DemoSet::new(0, act_dim)))
    };
    let train = read(train_key)?;
    if train.is_empty() {
        return Err(TrainError::Empty(format!(
            "{}: filter key {train_key:?} selects no steps",
            path.display()
        )));
    }
    if train.act_dim != act_dim {
        return Err(TrainError::Dimension(format!(
            "{}: actions have {} values per step, the action layout {act_dim}",
            path.display(),
            train.act_dim
        )));
    }
    let valid = if valid_key.is_empty() {
        DemoSet::new(train.obs_dim, act_dim)
    } else {
        read(valid_key)?
    };
    if !valid.is_empty() && valid.obs_dim != train.obs_dim {
        return Err(TrainError::Dimension(
            "validation and training observation widths differ".into(),
        ));
    }
    let source = DemoSource {
        dataset: path.display().to_string(),
        train_key: train_key.to_string(),
        valid_key: valid_key.to_string(),
        task: ds.env_args().env_kwargs.task.clone(),
        train_episodes: train.episodes.len(),
        valid_episodes: valid.episodes.len(),
    };
    Ok(Demos {
        train,
        valid,
        source,
        action_limits: Some(limits),
    })
}

/// Maps raw joint targets to [-1, 1] by the joint limits (clamped).
pub fn normalise_action(raw: &[f32], limits: &[[f32; 2]]) -> Vec<f32> {
    raw.iter()
        .zip(limits)
        .map(|(r, [lo, hi])| (2.0 * (r - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0))
        .collect()
}

/// Maps normalised actions (clamped to [-1, 1]) to joint targets.
pub fn denormalise_action(norm: &[f32], limits: &[[f32; 2]]) -> Vec<f32> {
    norm.iter()
        .zip(limits)
        .map(|(a, [lo, hi])| lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo))
        .collect()
}

/// Records `episodes` scripted-expert episodes in memory (successful or
/// not), observation keys `obs_keys`, actions normalised by the joint limits.
pub fn from_expert(
    spec: &TaskSpec,
    obs_keys: &[String],
    episodes: usize,
    seed: u64,
) -> Result<DemoSet> {
    let mut env = Env::new(spec.clone())?;
    let limits = env.action_limits().to_vec();
    let probe = env.reset(0)?;
    let obs_dim = probe.flat(obs_keys)?.len();
    let mut set = DemoSet::new(obs_dim, limits.len());
    for i in 0..episodes {
        let s = crate::expert::episode_seed(seed, i);
        let mut obs = Vec::new();
        let mut acts = Vec::new();
        let mut err = None;
        let out = crate::expert::run_episode(
            &mut env,
            s,
            |o: &Observation, _state: &[f32], step| match o.flat(obs_keys) {
                Ok(v) => {
                    obs.extend(v);
                    acts.extend(normalise_action(&step.applied, &limits));
                }
                Err(e) => err = Some(e),
            },
        )?;
        if let Some(e) = err {
            return Err(e.into());
        }
        if out.diverged {
            tracing::warn!("expert episode {i} left out of the demos: its physics diverged");
            continue;
        }
        set.push_episode(&format!("demo_{i}"), &obs, &acts)?;
    }
    Ok(set)
}

/// Records `episodes` scripted-expert episodes into a new HDF5 dataset at
/// `path` (every observation key, raw actions normalised by the simulator's
/// joint limits), then writes a trajectory-wise `mask/train` / `mask/valid`
/// split with `val_ratio` of the episodes for validation. Meant for tests
/// and quick experiments; real data comes from teleop.
pub fn write_expert_dataset(
    path: &Path,
    spec: &TaskSpec,
    episodes: usize,
    seed: u64,
    val_ratio: f64,
) -> Result<()> {
    record_expert_dataset(path, spec, episodes, seed)?;
    dexbridge_datasets::curation::split(path, val_ratio, seed, None)?;
    Ok(())
}

/// Records `episodes` scripted-expert episodes into a new HDF5 dataset at
/// `path`, as [`write_expert_dataset`] does, but writes no filter key.
pub fn record_expert_dataset(
    path: &Path,
    spec: &TaskSpec,
    episodes: usize,
    seed: u64,
) -> Result<()> {
    use crate::record::{env_args, EpisodeCollector};
    use dexbridge_datasets::{Recorder, Source};
    let mut env = Env::new(spec.clone())?;
    let mut rec = Recorder::create(path, env_args(&env))?;
    for i in 0..episodes {
        let s = crate::expert::episode_seed(seed, i);
        let mut collector = EpisodeCollector::new();
        let out = crate::expert::run_episode(&mut env, s, |obs, state, step| {
            collector.push(obs, state, step)
        })?;
        if out.diverged {
            collector.tag(crate::sim::FailureMode::Diverged.tag());
        }
        if let Some(ep) = collector.finish(out.success, Source::Synthetic, s, "") {
            rec.append(&ep)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(k: &[&str]) -> Vec<String> {
        k.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn filter_keys_resolve_to_the_only_pair_or_name_the_choices() {
        let lift = keys(&["success", "success_train", "success_valid"]);
        // The keys asked for exist.
        let both = keys(&["train", "valid", "success_train", "success_valid"]);
        assert_eq!(
            resolve_filter_keys(&both, "train", "valid"),
            FilterKeys::AsAsked
        );
        // The defaults, missing, with one pair: take it.
        let only = FilterKeys::Only {
            train: "success_train".into(),
            valid: "success_valid".into(),
        };
        assert_eq!(resolve_filter_keys(&lift, "train", "valid"), only);
        // BC-PPO asks for no validation key.
        assert_eq!(
            resolve_filter_keys(&lift, "train", ""),
            FilterKeys::Only {
                train: "success_train".into(),
                valid: String::new(),
            }
        );
        // A key the user named is never swapped for another.
        let pair = vec![("success_train".to_string(), "success_valid".to_string())];
        assert_eq!(
            resolve_filter_keys(&lift, "mine", "valid"),
            FilterKeys::Choose {
                missing: "mine".into(),
                pairs: pair.clone(),
            }
        );
        assert_eq!(
            resolve_filter_keys(&lift, "success_train", "valid"),
            FilterKeys::Choose {
                missing: "valid".into(),
                pairs: pair,
            }
        );
        // Several pairs: the choices, `train`/`valid` among them.
        let many = keys(&[
            "a_train", "a_valid", "b_train", "train", "valid", "xtrain", "xvalid",
        ]);
        assert_eq!(
            resolve_filter_keys(&many, "nope", ""),
            FilterKeys::Choose {
                missing: "nope".into(),
                pairs: vec![
                    ("a_train".into(), "a_valid".into()),
                    ("train".into(), "valid".into()),
                ],
            }
        );
        // No pair to offer: the loader's own error names what is there.
        assert_eq!(
            resolve_filter_keys(&keys(&["success"]), "train", "valid"),
            FilterKeys::AsAsked
        );
    }
}
