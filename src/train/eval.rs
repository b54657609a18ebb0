//! Evaluation in the simulator: N seeded episodes of a deterministic policy
//! stepped together (one batched forward pass per step), the success rate
//! with its 95% Wilson interval, the mean episode length and the failure
//! modes (never grasped, dropped in transport, not released, timed out);
//! optionally every rollout recorded into a new dataset, tagged with its
//! failure mode, for inspection beside the demos.

use std::path::Path;

use serde::Serialize;

use super::action::ActionSpec;
use super::error::{Result, TrainError};
use super::policy::Policy;
use crate::expert::episode_seed;
use crate::metrics::SuccessRate;
use crate::record::{env_args, EpisodeCollector};
use crate::sim::watch::EpisodeWatch;
use crate::sim::{Env, FailureMode, Observation, TaskKind, TaskSpec, VecEnv};
use dexbridge_datasets::Source;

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
    /// Reach with hand pose: the flange's position (m) and orientation
    /// (rad) errors and the thumb-index tip distance (m) after the last step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reach_error: Option<[f32; 3]>,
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
///
/// As JSON (`dexbridge eval --json`, `bench table`'s `table.json`) it has
/// the success figures at the top level under the names `teleop --json`
/// and `expert --json` use: `successes`, `success_rate` (`successes /
/// episodes`) and `success_ci95` (the 95% Wilson interval, `[low, high]`);
/// `episodes` is the list of [`EpisodeResult`]s. The nested `success`
/// object ([`SuccessRate`]: `successes`, `episodes`, `rate`, `ci_low`,
/// `ci_high`) is deprecated: it is still written in this release and will
/// be removed in the next.
#[derive(Debug, Clone)]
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

/// The JSON form of an [`EvalReport`].
#[derive(Serialize)]
struct EvalReportJson<'a> {
    task: TaskKind,
    seed: u64,
    successes: usize,
    success_rate: f64,
    success_ci95: [f64; 2],
    /// Deprecated: the same figures, nested (see [`EvalReport`]).
    success: &'a SuccessRate,
    mean_length: f64,
    failures: &'a FailureCounts,
    #[serde(skip_serializing_if = "Option::is_none")]
    mean_reach_error: Option<[f64; 3]>,
    episodes: &'a [EpisodeResult],
    seconds: f64,
}

impl EvalReport {
    /// Reach with hand pose: the mean over episodes of
    /// [`EpisodeResult::reach_error`] (`None` on the other tasks).
    pub fn mean_reach_error(&self) -> Option<[f64; 3]> {
        let errors: Vec<[f32; 3]> = self.episodes.iter().filter_map(|e| e.reach_error).collect();
        if errors.is_empty() {
            return None;
        }
        let mut mean = [0.0; 3];
        for e in &errors {
            for (m, v) in mean.iter_mut().zip(e) {
                *m += f64::from(*v) / errors.len() as f64;
            }
        }
        Some(mean)
    }
}

impl Serialize for EvalReport {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        EvalReportJson {
            task: self.task,
            seed: self.seed,
            successes: self.success.successes,
            success_rate: self.success.rate,
            success_ci95: [self.success.ci_low, self.success.ci_high],
            success: &self.success,
            mean_length: self.mean_length,
            failures: &self.failures,
            mean_reach_error: self.mean_reach_error(),
            episodes: &self.episodes,
            seconds: self.seconds,
        }
        .serialize(s)
    }
}

/// Where an evaluation's episodes go besides its report.
#[derive(Default)]
pub struct EvalOutput<'a> {
    /// Record the rollouts into this new dataset.
    pub record: Option<&'a Path>,
    /// Hand every reset and step to this watcher as it happens.
    pub watch: Option<&'a mut dyn EpisodeWatch>,
}

impl<'a> EvalOutput<'a> {
    /// Rollouts recorded into the new dataset at `path`.
    pub fn record(path: &'a Path) -> Self {
        EvalOutput {
            record: Some(path),
            watch: None,
        }
    }
}

/// Evaluates a policy given as `act`: the indices of the episodes still
/// running and their raw flattened observations (row-major, keys
/// `obs_keys`, in that order) to normalised actions, which `action`'s
/// ranges map to joint targets (the policy's own, as its checkpoint
/// records them). Episode `i` uses seed `episode_seed(seed, i)`; the result only
/// depends on `seed` (not on `threads`). With `output.record`, the
/// rollouts are written into that new dataset (source `policy`, tagged
/// `failure:MODE` when they failed), in episode order; with
/// `output.watch`, every reset and step is handed to it as it happens.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    spec: &TaskSpec,
    obs_keys: &[String],
    action: &ActionSpec,
    episodes: usize,
    seed: u64,
    threads: usize,
    output: EvalOutput<'_>,
    mut act: impl FnMut(&[usize], Vec<f32>) -> Result<Vec<f32>>,
) -> Result<EvalReport> {
    let EvalOutput { record, mut watch } = output;
    if episodes == 0 {
        return Err(TrainError::Config(
            "evaluation needs at least one episode".into(),
        ));
    }
    let start = std::time::Instant::now();
    let envs = (0..episodes)
        .map(|_| Env::new(spec.clone()))
        .collect::<Result<Vec<_>, _>>()?;
    let mut venv = VecEnv::new(envs, threads)?;
    let ad = action.lower.len();
    let env_width = venv.envs()[0].action_limits().len();
    if action.env_width() != env_width {
        return Err(TrainError::Dimension(format!(
            "the policy acts on {} joints, {} has {}",
            action.env_width(),
            spec.kind,
            env_width
        )));
    }
    let seeds: Vec<u64> = (0..episodes).map(|i| episode_seed(seed, i)).collect();
    let resets = venv.map(|i, e| e.reset(seeds[i]));
    let mut obs: Vec<Observation> = resets.into_iter().collect::<Result<_, _>>()?;
    if let Some(w) = watch.as_deref_mut() {
        for (i, (o, env)) in obs.iter().zip(venv.envs()).enumerate() {
            w.reset(i, seeds[i], o, &env.state());
        }
    }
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
        if a.len() != active.len() * ad {
            return Err(TrainError::Dimension(format!(
                "the policy gave {} action values for {} environments of {ad}",
                a.len(),
                active.len()
            )));
        }
        let mut actions: Vec<Option<Vec<f32>>> = vec![None; episodes];
        for (k, &i) in active.iter().enumerate() {
            actions[i] =
                Some(action.env_targets(&a[k * ad..(k + 1) * ad], venv.envs()[i].target())?);
        }
        let recording = recorder.is_some() || watch.is_some();
        let out = venv.map(|i, env| {
            actions[i].as_ref().map(|a| {
                let state = recording.then(|| env.state());
                let r = env.step(a);
                let touch = env
                    .cube_contacts()
                    .iter()
                    .any(|n| !matches!(n.as_str(), "scene" | "cube" | "box" | "floor"));
                // The step measured it; a diverged step leaves the env's state.
                let reach = (env.spec().kind == TaskKind::FrankaReachPose).then(|| match &r {
                    Ok(s) => s.info.reach_error,
                    Err(_) => env.reach_error(),
                });
                (r, touch, state, reach)
            })
        });
        for (i, o) in out.into_iter().enumerate() {
            let Some((r, touch, state, reach)) = o else {
                continue;
            };
            touched[i] |= touch;
            steps[i] += 1;
            match r {
                Ok(step) => {
                    max_h[i] = max_h[i].max(step.info.cube_height);
                    if let (Some(c), Some(state)) = (collectors[i].as_mut(), &state) {
                        c.push(&obs[i], state, &step);
                    }
                    if let (Some(w), Some(state)) = (watch.as_deref_mut(), &state) {
                        w.step(i, seeds[i], &obs[i], state, &step);
                    }
                    if step.done {
                        let p = step.info.progress;
                        results[i] = Some(EpisodeResult {
                            seed: seeds[i],
                            success: p.success,
                            steps: step.info.step,
                            failure: (!p.success).then(|| FailureMode::classify(spec.kind, &p)),
                            max_cube_height: max_h[i],
                            touched: touched[i],
                            reach_error: reach,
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
                        reach_error: reach,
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

/// Evaluates a checkpoint's policy on a task (dimensions checked first).
pub fn evaluate_policy(
    policy: &Policy,
    spec: &TaskSpec,
    episodes: usize,
    seed: u64,
    threads: usize,
    output: EvalOutput<'_>,
) -> Result<EvalReport> {
    let mut probe = Env::new(spec.clone())?;
    let o = probe.reset(0)?;
    policy.check_dims(&o, probe.action_limits().len())?;
    let mut ensemble = policy.ensemble(episodes);
    evaluate(
        spec,
        &policy.meta.obs_keys,
        &policy.meta.action,
        episodes,
        seed,
        threads,
        output,
        |active, rows| ensemble.step(active, &policy.mean_actions(rows)?),
    )
}
