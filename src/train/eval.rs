//! Evaluation in the simulator: N seeded episodes of a deterministic policy
//! stepped together (one batched forward pass per step), the success rate
//! with its 95% Wilson interval, the mean episode length and the failure
//! modes (never grasped, dropped in transport, not released, timed out);
//! optionally every rollout recorded into a new dataset, tagged with its
//! failure mode, for inspection beside the demos.

use std::path::Path;

use serde::Serialize;

use super::demos::denormalise_action;
use super::{Result, TrainError};
use crate::expert::episode_seed;
use crate::metrics::SuccessRate;
use crate::record::{env_args, EpisodeCollector};
use crate::sim::{Env, Observation, TaskKind, TaskSpec, VecEnv, URDF};
use dexbridge_datasets::Source;

/// Why an episode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureMode {
    /// The cube was never lifted above the threshold.
    NeverGrasped,
    /// Lifted, then dropped (or knocked off) before the goal.
    DroppedInTransport,
    /// Pick-and-place: carried into the target area but not set down there.
    NotReleased,
    /// Lifted and not dropped, but the time ran out (e.g. not held long enough).
    TimedOut,
    /// The physics diverged under the policy's commands.
    Diverged,
}

impl FailureMode {
    /// The snake_case name (as in JSON reports and rollout tags).
    pub fn name(self) -> &'static str {
        match self {
            FailureMode::NeverGrasped => "never_grasped",
            FailureMode::DroppedInTransport => "dropped_in_transport",
            FailureMode::NotReleased => "not_released",
            FailureMode::TimedOut => "timed_out",
            FailureMode::Diverged => "diverged",
        }
    }

    /// The dataset tag of an episode that failed this way: `failure:NAME`.
    pub fn tag(self) -> String {
        format!("failure:{}", self.name())
    }
}

/// One evaluated episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    /// Episode seed.
    pub seed: u64,
    /// Task achieved.
    pub success: bool,
    /// Steps run.
    pub steps: usize,
    /// Why it failed.
    pub failure: Option<FailureMode>,
    /// Highest cube height above rest (m).
    pub max_cube_height: f32,
    /// Whether a hand or arm link ever touched the cube.
    pub touched: bool,
}

/// Failure counts.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct FailureCounts {
    /// [`FailureMode::NeverGrasped`].
    pub never_grasped: usize,
    /// Of those, episodes where the robot never even touched the cube.
    pub never_touched: usize,
    /// [`FailureMode::DroppedInTransport`].
    pub dropped_in_transport: usize,
    /// [`FailureMode::NotReleased`].
    pub not_released: usize,
    /// [`FailureMode::TimedOut`].
    pub timed_out: usize,
    /// [`FailureMode::Diverged`].
    pub diverged: usize,
}

/// The result of an evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Task.
    pub task: TaskKind,
    /// Run seed.
    pub seed: u64,
    /// Success rate and interval.
    pub success: SuccessRate,
    /// Mean episode length (steps).
    pub mean_length: f64,
    /// Failure modes.
    pub failures: FailureCounts,
    /// Every episode.
    pub episodes: Vec<EpisodeResult>,
    /// Wall time (s).
    pub seconds: f64,
}

fn classify(kind: TaskKind, p: &crate::sim::task::Progress) -> FailureMode {
    if !p.ever_lifted {
        FailureMode::NeverGrasped
    } else if kind == TaskKind::PickPlace && p.reached_target {
        FailureMode::NotReleased
    } else if p.dropped || p.fell {
        FailureMode::DroppedInTransport
    } else {
        FailureMode::TimedOut
    }
}

/// Evaluates a policy given as `act`: the indices of the episodes still
/// running and their raw flattened observations (row-major, keys
/// `obs_keys`, in that order) to normalised actions, which are mapped by
/// the joint limits. Episode `i` uses seed `episode_seed(seed, i)`; the result only
/// depends on `seed` (not on `threads`). With `record`, the rollouts are
/// written into that new dataset (source `policy`, tagged
/// `failure:MODE` when they failed), in episode order.
pub fn evaluate(
    spec: &TaskSpec,
    obs_keys: &[String],
    episodes: usize,
    seed: u64,
    threads: usize,
    record: Option<&Path>,
    mut act: impl FnMut(&[usize], Vec<f32>) -> Result<Vec<f32>>,
) -> Result<EvalReport> {
    if episodes == 0 {
        return Err(TrainError::Config(
            "evaluation needs at least one episode".into(),
        ));
    }
    let start = std::time::Instant::now();
    let envs = (0..episodes)
        .map(|_| Env::new(spec.clone(), URDF))
        .collect::<Result<Vec<_>, _>>()?;
    let mut venv = VecEnv::new(envs, threads)?;
    let limits = venv.envs()[0].action_limits().to_vec();
    let seeds: Vec<u64> = (0..episodes).map(|i| episode_seed(seed, i)).collect();
    let resets = venv.map(|i, e| e.reset(seeds[i]));
    let mut obs: Vec<Observation> = resets.into_iter().collect::<Result<_, _>>()?;
    let mut results: Vec<Option<EpisodeResult>> = vec![None; episodes];
    let mut max_h = vec![f32::MIN; episodes];
    let mut touched = vec![false; episodes];
    let mut steps = vec![0usize; episodes];
    // Created before the first step, so a taken path fails fast.
    let mut recorder = match record {
        Some(path) => Some(dexbridge_datasets::Recorder::create(
            path,
            env_args(&venv.envs()[0]),
        )?),
        None => None,
    };
    let mut collectors: Vec<Option<EpisodeCollector>> = (0..episodes)
        .map(|_| recorder.is_some().then(EpisodeCollector::new))
        .collect();
    let mut recorded = vec![None; episodes];
    loop {
        let active: Vec<usize> = (0..episodes).filter(|&i| results[i].is_none()).collect();
        if active.is_empty() {
            break;
        }
        let mut rows = Vec::new();
        for &i in &active {
            rows.extend(obs[i].flat(obs_keys)?);
        }
        let a = act(&active, rows)?;
        let ad = limits.len();
        if a.len() != active.len() * ad {
            return Err(TrainError::Dimension(format!(
                "the policy gave {} action values for {} environments of {ad}",
                a.len(),
                active.len()
            )));
        }
        let mut actions: Vec<Option<Vec<f32>>> = vec![None; episodes];
        for (k, &i) in active.iter().enumerate() {
            actions[i] = Some(denormalise_action(&a[k * ad..(k + 1) * ad], &limits));
        }
        let recording = recorder.is_some();
        let out = venv.map(|i, env| {
            actions[i].as_ref().map(|a| {
                let state = recording.then(|| env.state());
                let r = env.step(a);
                let touch = env
                    .cube_contacts()
                    .iter()
                    .any(|n| !matches!(n.as_str(), "scene" | "cube" | "box" | "floor"));
                (r, touch, state)
            })
        });
        for (i, o) in out.into_iter().enumerate() {
            let Some((r, touch, state)) = o else { continue };
            touched[i] |= touch;
            steps[i] += 1;
            match r {
                Ok(step) => {
                    max_h[i] = max_h[i].max(step.info.cube_height);
                    if let (Some(c), Some(state)) = (collectors[i].as_mut(), &state) {
                        c.push(&obs[i], state, &step);
                    }
                    if step.done {
                        let p = step.info.progress;
                        results[i] = Some(EpisodeResult {
                            seed: seeds[i],
                            success: p.success,
                            steps: step.info.step,
                            failure: (!p.success).then(|| classify(spec.kind, &p)),
                            max_cube_height: max_h[i],
                            touched: touched[i],
                        });
                    }
                    obs[i] = step.obs;
                }
                Err(crate::sim::SimError::Diverged { .. }) => {
                    results[i] = Some(EpisodeResult {
                        seed: seeds[i],
                        success: false,
                        steps: steps[i],
                        failure: Some(FailureMode::Diverged),
                        max_cube_height: max_h[i],
                        touched: touched[i],
                    });
                }
                Err(e) => return Err(e.into()),
            }
            let Some(res) = &results[i] else { continue };
            if let Some(mut c) = collectors[i].take() {
                if let Some(f) = res.failure {
                    c.tag(f.tag());
                }
                recorded[i] = c.finish(res.success, Source::Policy, res.seed, "");
            }
        }
    }
    if let Some(rec) = recorder.as_mut() {
        let eps: Vec<_> = recorded.into_iter().flatten().collect();
        rec.append_batch(&eps)?;
    }
    let episodes: Vec<EpisodeResult> = results.into_iter().flatten().collect();
    let mut f = FailureCounts::default();
    for e in &episodes {
        match e.failure {
            Some(FailureMode::NeverGrasped) => {
                f.never_grasped += 1;
                f.never_touched += usize::from(!e.touched);
            }
            Some(FailureMode::DroppedInTransport) => f.dropped_in_transport += 1,
            Some(FailureMode::NotReleased) => f.not_released += 1,
            Some(FailureMode::TimedOut) => f.timed_out += 1,
            Some(FailureMode::Diverged) => f.diverged += 1,
            None => {}
        }
    }
    let n = episodes.len();
    Ok(EvalReport {
        task: spec.kind,
        seed,
        success: SuccessRate::new(episodes.iter().filter(|e| e.success).count(), n),
        mean_length: episodes.iter().map(|e| e.steps as f64).sum::<f64>() / n as f64,
        failures: f,
        episodes,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Temporal ensembling of action chunks (one per episode): each step's
/// action is the mean of every prediction made for that step by the last
/// `k` chunks of its episode, a chunk being `k` consecutive actions
/// `act_dim` wide predicted from one observation. With `k` 1 it passes the
/// actions through.
#[derive(Debug, Clone)]
pub struct ChunkEnsemble {
    k: usize,
    act_dim: usize,
    /// Per episode, its newest chunks first.
    history: Vec<std::collections::VecDeque<Vec<f32>>>,
}

impl ChunkEnsemble {
    /// An ensemble of chunks `k` actions long for `episodes` episodes.
    pub fn new(k: usize, act_dim: usize, episodes: usize) -> Self {
        ChunkEnsemble {
            k: k.max(1),
            act_dim,
            history: vec![Default::default(); episodes],
        }
    }

    /// Forgets episode `i`'s chunks (it restarts).
    pub fn reset(&mut self, i: usize) {
        if let Some(h) = self.history.get_mut(i) {
            h.clear();
        }
    }

    /// The actions of episodes `active` (rows `act_dim` wide) from their
    /// newest chunks (rows `k * act_dim` wide, in the same order).
    pub fn step(&mut self, active: &[usize], chunks: &[f32]) -> Result<Vec<f32>> {
        let (k, ad) = (self.k, self.act_dim);
        if chunks.len() != active.len() * k * ad {
            return Err(TrainError::Dimension(format!(
                "the policy gave {} values for {} chunks of {k} x {ad}",
                chunks.len(),
                active.len()
            )));
        }
        let mut out = Vec::with_capacity(active.len() * ad);
        for (c, &i) in chunks.chunks_exact(k * ad).zip(active) {
            let h = self.history.get_mut(i).ok_or_else(|| {
                TrainError::Dimension(format!("episode {i} is not in the ensemble"))
            })?;
            h.push_front(c.to_vec());
            h.truncate(k);
            let n = h.len() as f32;
            out.extend((0..ad).map(|d| {
                h.iter()
                    .enumerate()
                    .map(|(age, p)| p[age * ad + d])
                    .sum::<f32>()
                    / n
            }));
        }
        Ok(out)
    }
}

/// Evaluates a checkpoint's policy on a task (dimensions checked first).
pub fn evaluate_policy(
    policy: &super::checkpoint::Policy,
    spec: &TaskSpec,
    episodes: usize,
    seed: u64,
    threads: usize,
    record: Option<&Path>,
) -> Result<EvalReport> {
    let mut probe = Env::new(spec.clone(), URDF)?;
    let o = probe.reset(0)?;
    policy.check_dims(&o, probe.action_limits().len())?;
    let mut ensemble = policy.ensemble(episodes);
    evaluate(
        spec,
        &policy.meta.obs_keys,
        episodes,
        seed,
        threads,
        record,
        |active, rows| ensemble.step(active, &policy.mean_actions(rows)?),
    )
}

#[cfg(test)]
mod tests {
    use super::{ChunkEnsemble, FailureMode};

    #[test]
    fn failure_names_are_their_json_names() {
        use FailureMode::*;
        for f in [
            NeverGrasped,
            DroppedInTransport,
            NotReleased,
            TimedOut,
            Diverged,
        ] {
            let json = serde_json::to_string(&f).unwrap();
            assert_eq!(json, format!("\"{}\"", f.name()));
        }
    }

    #[test]
    fn the_ensemble_averages_every_prediction_made_for_the_step() {
        // Chunks of 3 actions, 1 value wide, for episodes 0 and 1.
        let mut e = ChunkEnsemble::new(3, 1, 2);
        // Step 0: both episodes predict; only their own first actions count.
        assert_eq!(
            e.step(&[0, 1], &[1.0, 2.0, 3.0, 10.0, 20.0, 30.0]).unwrap(),
            vec![1.0, 10.0]
        );
        // Step 1, episode 1 only: its new first action and the old chunk's second.
        assert_eq!(
            e.step(&[1], &[40.0, 50.0, 60.0]).unwrap(),
            vec![(40.0 + 20.0) / 2.0]
        );
        // Step 2: three predictions for the step; the oldest chunk's third.
        let a = e.step(&[1], &[70.0, 80.0, 90.0]).unwrap();
        assert_eq!(a, vec![(70.0 + 50.0 + 30.0) / 3.0]);
        // Step 3: the first chunk has run out; the last three remain.
        let a = e.step(&[1], &[0.0, 0.0, 0.0]).unwrap();
        assert_eq!(a, vec![(0.0 + 80.0 + 60.0) / 3.0]);
        // Episode 0 kept its own history.
        assert_eq!(
            e.step(&[0], &[5.0, 5.0, 5.0]).unwrap(),
            vec![(5.0 + 2.0) / 2.0]
        );
    }

    #[test]
    fn chunks_of_one_pass_through_and_a_wrong_width_is_an_error() {
        let mut e = ChunkEnsemble::new(1, 2, 1);
        assert_eq!(e.step(&[0], &[0.5, -0.5]).unwrap(), vec![0.5, -0.5]);
        assert_eq!(e.step(&[0], &[0.1, 0.2]).unwrap(), vec![0.1, 0.2]);
        let err = e.step(&[0], &[0.1, 0.2, 0.3]).unwrap_err().to_string();
        assert!(err.contains("3 values for 1 chunks of 1 x 2"), "{err}");
        assert!(ChunkEnsemble::new(1, 1, 1).step(&[4], &[0.0]).is_err());
    }
}
