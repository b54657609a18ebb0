//! The safety gate between commands and the simulator: when tracking is
//! older than the allowed age (or the hand is frozen or lost) the robot holds
//! its last safe targets; when tracking returns it moves back towards the
//! commanded targets at a limited rate, never jumping. Whatever comes in,
//! what goes out stays inside the joint limits and moves at most
//! `max_rate * dt` per step. The gate works on any robot: it is given the
//! robot's joint limits (their number is the robot's action width) and how
//! many of them are arm joints.

use crate::shm::{Targets, ACTION_CAPACITY};

/// Settings of the gate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyConfig {
    /// Tracking older than this holds the robot (s).
    pub max_age_s: f64,
    /// Tracking stamped more than this ahead of the simulator's clock holds
    /// the robot too: its age cannot be trusted (s).
    pub max_lead_s: f64,
    /// Arm joint rate while recovering (rad/s).
    pub recovery_arm_rate: f32,
    /// Hand joint rate while recovering (rad/s).
    pub recovery_hand_rate: f32,
    /// Largest rate of any output target at any time (rad/s).
    pub max_rate: f32,
    /// Recovery ends when every target is this close to the command (rad).
    pub recovered_within: f32,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            max_age_s: 0.1,
            max_lead_s: crate::shm::check::MAX_LEAD_S,
            recovery_arm_rate: 0.5,
            recovery_hand_rate: 2.0,
            max_rate: std::f32::consts::PI,
            recovered_within: 0.01,
        }
    }
}

/// What the gate did on a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GateState {
    /// Passing commands through.
    Following,
    /// Holding the last safe targets.
    Holding,
    /// Moving back to the commands, rate-limited.
    Recovering,
}

/// The gate's view of the newest command on a step.
#[derive(Debug, Clone, Copy)]
pub struct CommandView<'a> {
    /// The commanded targets, in the robot's action order (a missing or
    /// non-finite entry holds that joint).
    pub targets: &'a [f32],
    /// Age of the tracking frame behind them (s).
    pub age_s: f64,
    /// Whether the frame's hand was frozen or lost.
    pub stale: bool,
}

/// The safety gate of one robot.
#[derive(Debug, Clone)]
pub struct SafetyGate {
    config: SafetyConfig,
    /// The robot's joint limits, one per action value (at most [`ACTION_CAPACITY`]).
    limits: Vec<(f32, f32)>,
    /// How many of the action values are arm joints (they recover at the arm rate).
    arm_dof: usize,
    out: Targets,
    state: GateState,
}

impl SafetyGate {
    /// A gate for a robot with the joint `limits` (rad; one per action value,
    /// the first `arm_dof` of them arm joints), holding `initial` (the
    /// robot's configuration) until a fresh command. Limits past
    /// [`ACTION_CAPACITY`] are ignored.
    pub fn new(
        config: SafetyConfig,
        limits: &[(f32, f32)],
        arm_dof: usize,
        initial: &[f32],
    ) -> Self {
        let mut g = SafetyGate {
            config,
            limits: limits.iter().copied().take(ACTION_CAPACITY).collect(),
            arm_dof,
            out: [0.0; ACTION_CAPACITY],
            state: GateState::Holding,
        };
        g.reset(initial);
        g
    }

    /// Restarts from `initial` in the holding state (a new episode); a
    /// missing or non-finite entry starts at the middle of its range.
    pub fn reset(&mut self, initial: &[f32]) {
        self.out = [0.0; ACTION_CAPACITY];
        for (i, (lo, hi)) in self.limits.iter().copied().enumerate() {
            self.out[i] = match initial.get(i) {
                Some(v) if v.is_finite() => v.clamp(lo, hi),
                _ => 0.5 * (lo + hi),
            };
        }
        self.state = GateState::Holding;
    }

    /// The state after the last step.
    pub fn state(&self) -> GateState {
        self.state
    }

    /// The targets to apply this step, `dt` seconds after the last one (the
    /// robot's action values, then zeros).
    pub fn step(&mut self, command: Option<CommandView<'_>>, dt: f32) -> Targets {
        let (max_age, max_lead) = (self.config.max_age_s, self.config.max_lead_s);
        let fresh = command.filter(|c| !c.stale && (-max_lead..=max_age).contains(&c.age_s));
        let Some(c) = fresh else {
            self.state = GateState::Holding;
            return self.out;
        };
        if self.state == GateState::Holding {
            self.state = GateState::Recovering;
        }
        let dt = dt.max(0.0);
        let mut worst = 0.0f32;
        for (i, (lo, hi)) in self.limits.iter().copied().enumerate() {
            let target = match c.targets.get(i) {
                Some(t) if t.is_finite() => t.clamp(lo, hi),
                _ => self.out[i],
            };
            let rate = match self.state {
                GateState::Recovering if i < self.arm_dof => self.config.recovery_arm_rate,
                GateState::Recovering => self.config.recovery_hand_rate,
                _ => self.config.max_rate,
            }
            .min(self.config.max_rate);
            let step = rate * dt;
            let next = self.out[i] + (target - self.out[i]).clamp(-step, step);
            worst = worst.max((target - next).abs());
            self.out[i] = next.clamp(lo, hi);
        }
        if self.state == GateState::Recovering && worst <= self.config.recovered_within {
            self.state = GateState::Following;
        }
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexbridge_robot::joints::{ARM_DOF, FRANKA_ADAPT_HAND, PANDA_ARM_DOF};
    use dexbridge_robot::kinematics::RobotModel;

    const ACTION_DIM: usize = ACTION_CAPACITY;

    fn gate() -> SafetyGate {
        SafetyGate::new(
            SafetyConfig::default(),
            &[(-1.0, 1.0); ACTION_DIM],
            ARM_DOF,
            &[0.0; ACTION_DIM],
        )
    }

    fn view(t: &[f32], age_s: f64) -> Option<CommandView<'_>> {
        Some(CommandView {
            targets: t,
            age_s,
            stale: false,
        })
    }

    #[test]
    fn stale_tracking_holds_and_recovery_is_rate_limited() {
        let mut g = gate();
        let near = [0.005; ACTION_DIM];
        g.step(view(&near, 0.0), 0.01);
        let out = g.step(view(&near, 0.0), 0.01);
        assert_eq!(g.state(), GateState::Following);
        assert_eq!(out, near);
        // Tracking 150 ms old, or stamped a second ahead of the clock, or
        // of no time at all: hold, whatever the command says.
        let far = [0.8; ACTION_DIM];
        for age in [0.15, -1.0, f64::NAN] {
            assert_eq!(g.step(view(&far, age), 0.01), near, "age {age}");
            assert_eq!(g.state(), GateState::Holding);
        }
        assert_eq!(g.step(None, 0.01), near);
        assert_eq!(
            g.step(
                Some(CommandView {
                    targets: &far,
                    age_s: 0.0,
                    stale: true
                }),
                0.01
            ),
            near
        );
        // Fresh again: move back at the recovery rates, no jump.
        let mut prev = near;
        let mut steps = 0;
        while g.state() != GateState::Following {
            let out = g.step(view(&far, 0.0), 0.01);
            for i in 0..ACTION_DIM {
                let limit = if i < ARM_DOF { 0.5 } else { 2.0 } * 0.01 + 1e-6;
                assert!((out[i] - prev[i]).abs() <= limit, "joint {i} jumped");
            }
            prev = out;
            steps += 1;
            assert!(steps < 1000);
        }
        assert!(steps > 100, "recovered in {steps} steps");
        // A frame stamped a little ahead (within `max_lead_s`) is fresh.
        assert_eq!(g.step(view(&far, -0.01), 0.01), far);
        assert_eq!(g.state(), GateState::Following);
    }

    #[test]
    fn limits_hold_whatever_the_input() {
        let mut g = gate();
        let wild = [
            f32::NAN,
            1e9,
            -1e9,
            f32::INFINITY,
            3.0,
            -3.0,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
            0.5,
        ];
        for _ in 0..2000 {
            let out = g.step(view(&wild, 0.0), 0.01);
            assert!(out
                .iter()
                .all(|v| v.is_finite() && (-1.0..=1.0).contains(v)));
        }
        assert!(g
            .step(view(&wild, f64::NAN), 0.01)
            .iter()
            .all(|v| v.is_finite()));
    }

    #[test]
    fn the_franka_table_is_gated_on_its_own_limits_and_width() {
        let model = RobotModel::embedded_robot(&FRANKA_ADAPT_HAND).expect("franka model");
        let limits: Vec<(f32, f32)> = model
            .action_ranges()
            .iter()
            .map(|&(lo, hi)| (lo as f32, hi as f32))
            .collect();
        assert_eq!(limits.len(), 22);
        let home: Vec<f32> = limits.iter().map(|(lo, hi)| 0.5 * (lo + hi)).collect();
        let config = SafetyConfig::default();
        let mut g = SafetyGate::new(config, &limits, PANDA_ARM_DOF, &home);
        // Every joint far past its upper limit, joint 4 NaN: the gate moves
        // each at most max_rate * dt towards its limit and holds joint 4.
        let mut wild = vec![1e3f32; 22];
        wild[4] = f32::NAN;
        let dt = 0.01;
        let mut prev = home.clone();
        for _ in 0..1000 {
            let out = g.step(view(&wild, 0.0), dt);
            for i in 0..22 {
                let (lo, hi) = limits[i];
                assert!((lo..=hi).contains(&out[i]), "joint {i}: {}", out[i]);
                assert!(
                    (out[i] - prev[i]).abs() <= config.max_rate * dt + 1e-5,
                    "joint {i} jumped"
                );
            }
            assert!(out[22..].iter().all(|v| *v == 0.0));
            prev = out[..22].to_vec();
        }
        assert_eq!(g.state(), GateState::Following);
        for (i, (lo, hi)) in limits.iter().enumerate() {
            let expect = if i == 4 { 0.5 * (lo + hi) } else { *hi };
            assert!((prev[i] - expect).abs() < 1e-5, "joint {i}: {}", prev[i]);
        }
        // The Panda's seventh joint recovers at the arm rate, the hand's
        // first at the hand rate.
        g.step(None, dt);
        assert_eq!(g.state(), GateState::Holding);
        let low: Vec<f32> = limits.iter().map(|(lo, _)| *lo).collect();
        let out = g.step(view(&low, 0.0), dt);
        let moved = |i: usize| (prev[i] - out[i]).abs();
        assert!((moved(6) - config.recovery_arm_rate * dt).abs() < 1e-5);
        assert!((moved(7) - config.recovery_hand_rate * dt).abs() < 1e-5);
    }
}
