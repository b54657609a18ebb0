//! One simulated episode: its seed, safety gate, DART noise and current
//! observation, and the step messages it produces (the stage adds their
//! times and command).

use anyhow::Result;
use dexbridge_bridge::safety::{CommandView, GateState, SafetyGate};
use dexbridge_bridge::shm::{targets_from, StepFlags, StepKind, StepMsg, Targets};
use dexbridge_robot::joints::ACTION_DIM;

use crate::expert::{episode_seed, step_with_noise, NoiseProcess};
use crate::sim::{Env, SimError, Step, CONTROL_DT};
use crate::teleop::SessionConfig;

/// The episode being simulated.
pub(super) struct Episode {
    /// Episode index in the session.
    pub index: u64,
    /// Its seed.
    pub seed: u64,
    gate: SafetyGate,
    /// DART noise on the executed targets, when asked for (the UR5's
    /// 21-value action only: the session refuses it on another robot).
    noise: Option<NoiseProcess>,
    /// The robot's action width.
    width: usize,
    /// The observation the next step starts from (flat).
    obs: Vec<f32>,
}

impl Episode {
    /// Resets `env` for episode number `index` of the session, in its
    /// episode `slot` (the seed derives from the slot: an episode started
    /// again keeps its scene under a new number); returns the episode and
    /// its reset message.
    pub fn reset(
        env: &mut Env,
        cfg: &SessionConfig,
        index: u64,
        slot: u64,
    ) -> Result<(Episode, StepMsg)> {
        let seed = episode_seed(cfg.seed, slot as usize);
        let obs = env.reset(seed)?;
        let limits: Vec<(f32, f32)> = env.action_limits().iter().map(|l| (l[0], l[1])).collect();
        let arm_dof = env.robot().arm_dof();
        let noise =
            (!cfg.action_noise.is_zero()).then(|| NoiseProcess::new(cfg.action_noise, seed));
        anyhow::ensure!(
            noise.is_none() || limits.len() == ACTION_DIM,
            "DART noise is sized for the UR5 + Adapt Hand's {ACTION_DIM} joints, not the {}",
            env.robot().name
        );
        let episode = Episode {
            index,
            seed,
            gate: SafetyGate::new(cfg.safety, &limits, arm_dof, &obs.joint_positions()),
            noise,
            width: limits.len(),
            obs: obs.flat_all(),
        };
        let mut reset = episode.message(StepKind::Reset, 0, StepFlags::EMPTY);
        reset.set_vectors(&episode.obs, &episode.obs, &env.state());
        Ok((episode, reset))
    }

    /// Passes the command the robot follows (if any) through the safety
    /// gate: the joint targets to apply now.
    pub fn safe_action(&mut self, command: Option<CommandView<'_>>) -> Targets {
        self.gate.step(command, CONTROL_DT)
    }

    /// The safety gate's state after the last [`Episode::safe_action`].
    pub fn gate_state(&self) -> GateState {
        self.gate.state()
    }

    /// Applies `action` (the robot's action values, then zeros) to `env`
    /// (with the episode's DART noise); returns the step and its clean
    /// label, the command as the simulator would have applied it from this
    /// state.
    pub fn step(&mut self, env: &mut Env, action: Targets) -> Result<(Step, Targets), SimError> {
        let (step, label) = match self.noise.as_mut() {
            Some(noise) => {
                let ur5: [f32; ACTION_DIM] = std::array::from_fn(|i| action[i]);
                step_with_noise(env, ur5, Some(noise))?
            }
            None => {
                let step = env.step(&action[..self.width])?;
                let label = step.applied.clone();
                (step, label)
            }
        };
        Ok((step, targets_from(&label)))
    }

    /// The message of `step`, taken from `state` and labelled `label`; the
    /// episode's observation moves on to the step's.
    pub fn step_message(&mut self, step: &Step, label: Targets, state: &[f32]) -> StepMsg {
        let next_obs = step.obs.flat_all();
        let mut msg = StepMsg {
            reward: step.reward,
            cube_height: step.info.cube_height,
            action: label,
            ..self.message(StepKind::Step, step.info.step as u64, self.step_flags(step))
        };
        msg.set_vectors(&self.obs, &next_obs, state);
        self.obs = next_obs;
        msg
    }

    /// The message of step `step`, on which the physics diverged while
    /// applying `action` from `state`: it ends the episode as a failure, its
    /// observation is the step's start.
    pub fn divergence_message(&self, step: u64, action: Targets, state: &[f32]) -> StepMsg {
        let mut msg = StepMsg {
            action,
            ..self.message(StepKind::Step, step, StepFlags::DONE | StepFlags::DIVERGED)
        };
        msg.set_vectors(&self.obs, &self.obs, state);
        msg
    }

    /// The flags of `step`: the gate's state after the step's
    /// [`Episode::safe_action`] and how the step ended.
    fn step_flags(&self, step: &Step) -> StepFlags {
        let mut flags = match self.gate.state() {
            GateState::Holding => StepFlags::HOLD,
            GateState::Recovering => StepFlags::RECOVERING,
            GateState::Following => StepFlags::EMPTY,
        };
        flags.set_if(StepFlags::DONE, step.done);
        flags.set_if(StepFlags::SUCCESS, step.info.progress.success);
        flags.set_if(StepFlags::TIMED_OUT, step.info.timed_out);
        flags
    }

    fn message(&self, kind: StepKind, step: u64, flags: StepFlags) -> StepMsg {
        StepMsg {
            episode: self.index,
            episode_seed: self.seed,
            step,
            kind: kind.wire(),
            flags: flags.bits(),
            ..StepMsg::EMPTY
        }
    }
}
