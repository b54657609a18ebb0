//! One simulated episode: its seed, safety gate, DART noise and current
//! observation, and the step messages it produces (the stage adds their
//! times and command).

use anyhow::Result;
use dexbridge_bridge::safety::{CommandView, GateState, SafetyGate};
use dexbridge_bridge::shm::{StepFlags, StepKind, StepMsg};
use dexbridge_robot::joints::ACTION_DIM;

use super::super::ur5_targets;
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
    /// DART noise on the executed targets, when asked for.
    noise: Option<NoiseProcess>,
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
        limits: [(f32, f32); ACTION_DIM],
        index: u64,
        slot: u64,
    ) -> Result<(Episode, StepMsg)> {
        let seed = episode_seed(cfg.seed, slot as usize);
        let obs = env.reset(seed)?;
        let episode = Episode {
            index,
            seed,
            gate: SafetyGate::new(cfg.safety, limits, ur5_targets(&obs.joint_positions())),
            noise: (!cfg.action_noise.is_zero()).then(|| NoiseProcess::new(cfg.action_noise, seed)),
            obs: obs.flat_all(),
        };
        let mut reset = episode.message(StepKind::Reset, 0, StepFlags::EMPTY);
        reset.set_vectors(&episode.obs, &episode.obs, &env.state());
        Ok((episode, reset))
    }

    /// Passes the command the robot follows (if any) through the safety
    /// gate: the joint targets to apply now.
    pub fn safe_action(&mut self, command: Option<CommandView<'_>>) -> [f32; ACTION_DIM] {
        self.gate.step(command, CONTROL_DT)
    }

    /// The safety gate's state after the last [`Episode::safe_action`].
    pub fn gate_state(&self) -> GateState {
        self.gate.state()
    }

    /// Applies `action` to `env` (with the episode's DART noise); returns
    /// the step and its clean label, the command as the simulator would
    /// have applied it from this state.
    pub fn step(
        &mut self,
        env: &mut Env,
        action: [f32; ACTION_DIM],
    ) -> Result<(Step, [f32; ACTION_DIM]), SimError> {
        step_with_noise(env, action, self.noise.as_mut()).map(|(s, l)| (s, ur5_targets(&l)))
    }

    /// The message of `step`, taken from `state` and labelled `label`; the
    /// episode's observation moves on to the step's.
    pub fn step_message(
        &mut self,
        step: &Step,
        label: [f32; ACTION_DIM],
        state: &[f32],
    ) -> StepMsg {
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
    pub fn divergence_message(
        &self,
        step: u64,
        action: [f32; ACTION_DIM],
        state: &[f32],
    ) -> StepMsg {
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
