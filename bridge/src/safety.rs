//! The safety gate between commands and the simulator: when tracking is
//! older than the allowed age (or the hand is frozen or lost) the robot holds
//! its last safe targets; when tracking returns it moves back towards the
//! commanded targets at a limited rate, never jumping. Whatever comes in,
//! what goes out stays inside the joint limits and moves at most
//! `max_rate * dt` per step.

use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF};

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
    /// The commanded targets.
    pub targets: &'a [f32; ACTION_DIM],
    /// Age of the tracking frame behind them (s).
    pub age_s: f64,
    /// Whether the frame's hand was frozen or lost.
    pub stale: bool,
}

/// The safety gate of one robot.
#[derive(Debug, Clone)]
pub struct SafetyGate {
    config: SafetyConfig,
    limits: [(f32, f32); ACTION_DIM],
    out: [f32; ACTION_DIM],
    state: GateState,
}

impl SafetyGate {
    /// A gate holding `initial` (the robot's configuration) until a fresh command.
    pub fn new(
        config: SafetyConfig,
        limits: [(f32, f32); ACTION_DIM],
        initial: [f32; ACTION_DIM],
    ) -> Self {
        let mut g = SafetyGate {
            config,
            limits,
            out: initial,
            state: GateState::Holding,
        };
        g.reset(initial);
        g
    }

    /// Restarts from `initial` in the holding state (a new episode).
    pub fn reset(&mut self, initial: [f32; ACTION_DIM]) {
        for (o, (v, (lo, hi))) in self.out.iter_mut().zip(initial.iter().zip(self.limits)) {
            *o = v.clamp(lo, hi);
        }
        self.state = GateState::Holding;
    }

    /// The state after the last step.
    pub fn state(&self) -> GateState {
        self.state
    }

    /// The targets to apply this step, `dt` seconds after the last one.
    pub fn step(&mut self, command: Option<CommandView<'_>>, dt: f32) -> [f32; ACTION_DIM] {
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
        for i in 0..ACTION_DIM {
            let (lo, hi) = self.limits[i];
            let target = if c.targets[i].is_finite() {
                c.targets[i].clamp(lo, hi)
            } else {
                self.out[i]
            };
            let rate = match self.state {
                GateState::Recovering if i < ARM_DOF => self.config.recovery_arm_rate,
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

    fn gate() -> SafetyGate {
        SafetyGate::new(
            SafetyConfig::default(),
            [(-1.0, 1.0); ACTION_DIM],
            [0.0; ACTION_DIM],
        )
    }

    fn view(t: &[f32; ACTION_DIM], age_s: f64) -> Option<CommandView<'_>> {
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
}
