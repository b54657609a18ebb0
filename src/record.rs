//! Recording simulator episodes into datasets: the `env_args` that describe
//! a task's recording, and a collector that turns simulator steps into a
//! [`dexbridge_datasets::Episode`].

use std::time::Instant;

use dexbridge_datasets::{ActionLayout, EnvArgs, Episode, EpisodeBuffer, EpisodeMeta, Source};
use dexbridge_robot::joints::RobotTable;

use crate::sim::{Env, Observation, Step, TaskKind, CONTROL_RATE_HZ, SIM_REVISION};

/// The robot name written into datasets: the table's, with underscores
/// (`ur5_adapt_hand`, `franka`, `franka_adapt_hand`).
pub fn robot_name(robot: &RobotTable) -> String {
    robot.name.replace('-', "_")
}

/// The dataset description of `env`'s task: observation keys, the robot's
/// action layout with the joint limits that normalise it, the state layout
/// and the simulator revision.
pub fn env_args(env: &Env) -> EnvArgs {
    let limits = env.action_limits();
    let layout = ActionLayout {
        names: env.robot().action_joints().map(str::to_string).collect(),
        lower: limits.iter().map(|l| l[0]).collect(),
        upper: limits.iter().map(|l| l[1]).collect(),
    };
    let task = env.spec().kind;
    let mut args = EnvArgs::new(
        &env_name(task),
        task.name(),
        &robot_name(env.robot()),
        CONTROL_RATE_HZ,
        task.obs_keys().iter().map(|(k, _)| k.to_string()).collect(),
        layout,
    );
    let extra = &mut args.env_kwargs.extra;
    extra.insert("state_layout".into(), env.state_layout().into());
    extra.insert("max_steps".into(), env.spec().max_steps.into());
    extra.insert("sim_revision".into(), SIM_REVISION.into());
    extra.insert(
        "reward".into(),
        serde_json::to_value(env.spec().reward).unwrap_or_default(),
    );
    args
}

/// The robomimic `env_name` of a task.
pub fn env_name(task: TaskKind) -> String {
    format!("dexbridge-{}", task.name())
}

/// Collects the steps of one episode.
pub struct EpisodeCollector {
    buf: EpisodeBuffer,
    started: Instant,
    tags: Vec<String>,
}

impl Default for EpisodeCollector {
    fn default() -> Self {
        Self::new()
    }
}

impl EpisodeCollector {
    /// Starts an episode now.
    pub fn new() -> Self {
        EpisodeCollector {
            buf: EpisodeBuffer::new(),
            started: Instant::now(),
            tags: Vec::new(),
        }
    }

    /// Adds a step that started from `obs` and `state`.
    pub fn push(&mut self, obs: &Observation, state: &[f32], step: &Step) {
        self.push_with(obs, state, step, None, &[]);
    }

    /// Adds a step with the raw tracking frame that drove it and per-step flags.
    pub fn push_with(
        &mut self,
        obs: &Observation,
        state: &[f32],
        step: &Step,
        tracking: Option<&[f32]>,
        flags: &[(&str, u8)],
    ) {
        let (now, next) = (keyed(obs), keyed(&step.obs));
        self.buf.push(
            &step.applied,
            step.reward,
            step.done,
            state,
            &now,
            &next,
            tracking,
            flags,
        );
    }

    /// Adds a step given as flat vectors: `obs` and `next_obs` hold every key
    /// of `keys` (the task's [`TaskKind::obs_keys`]) in order, as
    /// [`Observation::flat_all`] writes them.
    #[allow(clippy::too_many_arguments)]
    pub fn push_flat(
        &mut self,
        keys: &'static [(&'static str, usize)],
        obs: &[f32],
        next_obs: &[f32],
        state: &[f32],
        action: &[f32],
        reward: f32,
        done: bool,
        tracking: Option<&[f32]>,
        flags: &[(&str, u8)],
    ) {
        let (now, next) = (split_keys(keys, obs), split_keys(keys, next_obs));
        self.buf
            .push(action, reward, done, state, &now, &next, tracking, flags);
    }

    /// Adds a step labelled with `action` instead of the executed
    /// `step.applied` (noise-injected expert episodes record the clean
    /// expert action; see [`crate::expert::run_episode_with`]).
    pub fn push_labelled(&mut self, obs: &Observation, state: &[f32], step: &Step, action: &[f32]) {
        let (now, next) = (keyed(obs), keyed(&step.obs));
        self.buf.push(
            action,
            step.reward,
            step.done,
            state,
            &now,
            &next,
            None,
            &[],
        );
    }

    /// Adds a tag to the finished episode's metadata.
    pub fn tag(&mut self, tag: impl Into<String>) {
        self.tags.push(tag.into());
    }

    /// Steps so far.
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// Whether no step was collected.
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// The finished episode; `None` when no step was collected (an episode
    /// that diverged on its first step), which leaves nothing to record.
    pub fn finish(
        mut self,
        success: bool,
        source: Source,
        seed: u64,
        operator: &str,
    ) -> Option<Episode> {
        if self.is_empty() {
            return None;
        }
        let meta = EpisodeMeta {
            success,
            source,
            seed,
            operator: operator.to_string(),
            created: now_rfc3339(),
            duration_s: self.started.elapsed().as_secs_f64(),
            tags: std::mem::take(&mut self.tags),
        };
        Some(self.buf.finish(meta))
    }
}

/// Every observation key with its values.
fn keyed(o: &Observation) -> Vec<(&'static str, &[f32])> {
    o.keys
        .iter()
        .map(|(k, _)| (*k, o.key(k).unwrap_or(&[])))
        .collect()
}

/// A flat vector of `keys` cut into its keys (short input gives short keys;
/// the dataset's shape checks report it).
fn split_keys<'a>(
    keys: &'static [(&'static str, usize)],
    v: &'a [f32],
) -> Vec<(&'static str, &'a [f32])> {
    let mut at = 0;
    keys.iter()
        .map(|(k, n)| {
            let end = (at + n).min(v.len());
            let s = &v[at.min(end)..end];
            at = end;
            (*k, s)
        })
        .collect()
}

/// The current UTC time as RFC 3339 (seconds precision).
pub fn now_rfc3339() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let days = secs / 86_400;
    let rem = secs % 86_400;
    let (y, m, d) = civil_from_days(days as i64);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem % 3600) / 60,
        rem % 60
    )
}

/// Gregorian date of a day count since 1970-01-01 (Howard Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(20_800), (2026, 12, 13));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }

    #[test]
    fn a_recording_names_its_simulator_revision() {
        let env = Env::new(crate::sim::TaskSpec::new(TaskKind::Lift)).unwrap();
        let args = env_args(&env);
        assert_eq!(
            args.env_kwargs
                .extra
                .get("sim_revision")
                .and_then(|v| v.as_u64()),
            Some(u64::from(SIM_REVISION))
        );
    }
}
