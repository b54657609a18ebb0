//! The scripted expert: approach, pre-shape, close, lift, transport, open and
//! retreat, planned in Cartesian space for the hand's grasp frame and turned
//! into joint targets through the UR5's analytic IK at every control step.
//!
//! It is the synthetic-demonstration source (the thesis used an RL expert
//! for this) and the proof that the physics can grasp. Every episode varies
//! speed, approach path, grasp aperture and pauses from its own seed. On
//! hand-pose the grasp centre stays put and the hand blends from its start
//! configuration to the task's target after a seeded pause, at a seeded
//! speed.

use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF};
use dexbridge_robot::kinematics::ur5;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::sim::home::{tool_pose_for_grasp, GRASP_IN_TOOL0, HAND_OPEN};
use crate::sim::{Env, Observation, SimError, TaskKind, TaskSpec};

/// Height of the grasp centre above the cube's centre when grasping: it keeps
/// the lowest finger and the palm clear of the box top (m).
pub const GRASP_LIFT: f64 = 0.016;

/// Hand joint targets of the closed grasp: thumb flexed towards the fingers,
/// finger MCPs and PIPs flexed towards the thumb.
pub const HAND_CLOSED: [f32; 15] = [
    0.0, 0.0, // wrist pitch, yaw
    0.45, 0.0, 0.25, 0.1, // thumb CMC1, CMC2, MCP, IP
    0.0, 0.35, 0.15, // index spread, MCP, PIP
    0.35, 0.15, // middle
    0.35, 0.15, // ring
    0.35, 0.15, // little
];

/// One leg of the plan: move the grasp centre to `to` while blending the hand
/// from its previous closure to `closure` (0 open, 1 closed).
#[derive(Debug, Clone, Copy)]
struct Leg {
    to: Vector3<f64>,
    closure: f32,
    steps: usize,
}

/// Per-episode variation of the expert.
#[derive(Debug, Clone, Copy)]
struct Style {
    speed: f64,
    aperture: f32,
    approach_offset: Vector3<f64>,
    grasp_offset: Vector3<f64>,
    pause: usize,
}

impl Style {
    fn sample(rng: &mut ChaCha8Rng) -> Self {
        let mut v = |r: f64| rng.random_range(-r..=r);
        Style {
            speed: 1.0 + v(0.2),
            aperture: 1.0 + v(0.1) as f32,
            approach_offset: Vector3::new(v(0.02), v(0.004), v(0.02)),
            grasp_offset: Vector3::new(v(0.002), v(0.002), v(0.002)),
            pause: rng.random_range(0..15),
        }
    }
}

/// The scripted expert of one episode.
pub struct ScriptedExpert {
    legs: Vec<Leg>,
    leg: usize,
    t: usize,
    from: Vector3<f64>,
    from_closure: f32,
    /// The hand targets at closure 0 and 1.
    hand_from: [f32; 15],
    hand_to: [f32; 15],
    q_arm: [f64; 6],
}

impl ScriptedExpert {
    /// Plans the episode from the first observation; `seed` varies the style.
    pub fn new(spec: &TaskSpec, obs: &Observation, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e4be_77c0_ffee);
        let style = Style::sample(&mut rng);
        let cube = Vector3::new(
            obs.object_pos[0] as f64,
            obs.object_pos[1] as f64,
            obs.object_pos[2] as f64,
        );
        let grasp = cube + Vector3::new(0.0, 0.0, GRASP_LIFT) + style.grasp_offset;
        let behind = grasp + Vector3::new(-0.12, 0.0, 0.0);
        let lifted = grasp + Vector3::new(0.0, 0.0, 0.12);
        let dur = |s: f64| ((s * 100.0) / style.speed).round().max(1.0) as usize;
        let mut legs = vec![
            Leg {
                to: behind + style.approach_offset,
                closure: 0.0,
                steps: dur(0.5),
            },
            Leg {
                to: behind,
                closure: 0.0,
                steps: dur(0.1) + style.pause,
            },
            Leg {
                to: grasp,
                closure: 0.0,
                steps: dur(0.5),
            },
            Leg {
                to: grasp,
                closure: 1.0,
                steps: dur(0.35),
            },
            Leg {
                to: grasp,
                closure: 1.0,
                steps: 10,
            },
            Leg {
                to: lifted,
                closure: 1.0,
                steps: dur(0.6),
            },
        ];
        match spec.kind {
            TaskKind::Lift => legs.push(Leg {
                to: lifted,
                closure: 1.0,
                steps: 200,
            }),
            // Planned below, from the start configuration; the Franka
            // tasks have no scripted expert (`dexbridge expert` refuses them).
            TaskKind::HandPose | TaskKind::FrankaLift | TaskKind::FrankaReachPose => {}
            TaskKind::PickPlace => {
                let b = spec.boxes[1];
                let place = Vector3::new(
                    b[0] as f64 + rng.random_range(-0.02..=0.02),
                    b[1] as f64 + rng.random_range(-0.02..=0.02),
                    grasp.z + 0.004,
                );
                let over = place + Vector3::new(0.0, 0.0, 0.12);
                let back = place + Vector3::new(-0.10, 0.0, 0.02);
                legs.extend([
                    Leg {
                        to: over,
                        closure: 1.0,
                        steps: dur(1.4),
                    },
                    Leg {
                        to: place,
                        closure: 1.0,
                        steps: dur(0.7),
                    },
                    Leg {
                        to: place,
                        closure: 0.0,
                        steps: dur(0.4),
                    },
                    Leg {
                        to: back,
                        closure: 0.0,
                        steps: dur(0.6),
                    },
                    Leg {
                        to: back,
                        closure: 0.0,
                        steps: 400,
                    },
                ]);
            }
        }
        let mut q_arm = [0.0; 6];
        for (q, v) in q_arm.iter_mut().zip(&obs.arm_joint_pos) {
            *q = *v as f64;
        }
        let tool = ur5::fk(&q_arm);
        let from = tool.translation.vector + tool.rotation * Vector3::from(GRASP_IN_TOOL0);
        let mut hand_from = HAND_OPEN;
        let mut hand_to = HAND_CLOSED.map(|c| c * style.aperture);
        if spec.kind == TaskKind::HandPose {
            // The grasp centre holds where it is; the hand goes from where it
            // starts to exactly the target.
            hand_from.copy_from_slice(&obs.hand_joint_pos);
            hand_to = spec.pose_target;
            legs = vec![
                Leg {
                    to: from,
                    closure: 0.0,
                    steps: style.pause + 1,
                },
                Leg {
                    to: from,
                    closure: 1.0,
                    steps: dur(0.6),
                },
                Leg {
                    to: from,
                    closure: 1.0,
                    steps: spec.max_steps,
                },
            ];
        }
        ScriptedExpert {
            legs,
            leg: 0,
            t: 0,
            from,
            from_closure: 0.0,
            hand_from,
            hand_to,
            q_arm,
        }
    }

    /// The next action (21 joint targets).
    pub fn act(&mut self) -> [f32; ACTION_DIM] {
        let leg = self.legs[self.leg.min(self.legs.len() - 1)];
        self.t += 1;
        let s = (self.t as f64 / leg.steps as f64).min(1.0);
        let e = s * s * (3.0 - 2.0 * s); // smoothstep: no jerk at the ends
        let g = self.from + (leg.to - self.from) * e;
        let closure = self.from_closure + (leg.closure - self.from_closure) * e as f32;
        if self.t >= leg.steps && self.leg + 1 < self.legs.len() {
            self.from = leg.to;
            self.from_closure = leg.closure;
            self.leg += 1;
            self.t = 0;
        }
        if let Ok(q) = ur5::ik_nearest(&tool_pose_for_grasp(g), &self.q_arm) {
            self.q_arm = q;
        }
        let mut a = [0.0; ACTION_DIM];
        for (o, v) in a.iter_mut().zip(self.q_arm) {
            *o = v as f32;
        }
        for i in 0..15 {
            let (open, closed) = (self.hand_from[i], self.hand_to[i]);
            a[ARM_DOF + i] = open + (closed - open) * closure;
        }
        a
    }
}

/// How one expert episode ended.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeOutcome {
    /// Seed of the episode.
    pub seed: u64,
    /// The simulator's verdict.
    pub success: bool,
    /// Steps taken.
    pub steps: usize,
    /// Highest cube height above rest (m).
    pub max_cube_height: f32,
    /// Ended early because the physics diverged (a failure).
    pub diverged: bool,
}

/// Seed of episode `i` of a run started with `seed` (distinct, reproducible).
pub fn episode_seed(seed: u64, i: usize) -> u64 {
    let mut z = seed.wrapping_add(0x9e37_79b9_7f4a_7c15u64.wrapping_mul(i as u64 + 1));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Runs one expert episode in `env`, calling `on_step(obs, state, step)`
/// after every step with the observation and simulator state it started from.
pub fn run_episode(
    env: &mut Env,
    seed: u64,
    mut on_step: impl FnMut(&Observation, &[f32], &crate::sim::Step),
) -> Result<EpisodeOutcome, SimError> {
    run_episode_with(env, seed, &ActionNoise::default(), |obs, state, step, _| {
        on_step(obs, state, step)
    })
}

/// DART-style exploration noise of an expert episode (Laskey et al. 2017):
/// the simulator executes `expert action + noise`, so the demonstrations
/// visit the states a slightly-off policy drifts into, while the label is
/// the clean expert action, which (the expert's targets being IK of a
/// Cartesian plan) pulls back towards the plan.
///
/// The noise is a seeded first-order autoregressive process per joint with
/// stationary standard deviation `arm_sigma` (arm joints) or `hand_sigma`
/// (hand joints) and correlation time `correlation_steps`: white noise
/// behind a PD controller averages out within a few steps, a slow
/// perturbation is what drifts the hand away from the cube.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, serde::Deserialize)]
pub struct ActionNoise {
    /// Standard deviation of the arm joint target noise (rad).
    pub arm_sigma: f32,
    /// Standard deviation of the hand joint target noise (rad).
    pub hand_sigma: f32,
    /// Correlation time in control steps (0 or 1 = white noise).
    pub correlation_steps: f32,
}

impl ActionNoise {
    /// Whether no noise is injected.
    pub fn is_zero(&self) -> bool {
        self.arm_sigma == 0.0 && self.hand_sigma == 0.0
    }

    /// Refuses negative or non-finite settings.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("arm sigma", self.arm_sigma),
            ("hand sigma", self.hand_sigma),
            ("correlation steps", self.correlation_steps),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(format!(
                    "action noise {name} must be finite and >= 0, not {v}"
                ));
            }
        }
        Ok(())
    }

    /// The episode tag that records this noise in a dataset
    /// (`action_noise:arm=SIGMA,hand=SIGMA,steps=TAU`).
    pub fn tag(&self) -> String {
        format!(
            "action_noise:arm={},hand={},steps={}",
            self.arm_sigma, self.hand_sigma, self.correlation_steps
        )
    }
}

/// The noise process of one episode: a seeded first-order autoregressive
/// process per joint with the stationary standard deviations of its
/// [`ActionNoise`].
pub struct NoiseProcess {
    cfg: ActionNoise,
    rho: f32,
    state: [f32; ACTION_DIM],
    rng: ChaCha8Rng,
}

impl NoiseProcess {
    /// The process of the episode with this seed, started from its
    /// stationary distribution.
    pub fn new(cfg: ActionNoise, seed: u64) -> Self {
        let rho = if cfg.correlation_steps > 1.0 {
            (-1.0 / cfg.correlation_steps).exp()
        } else {
            0.0
        };
        let mut p = NoiseProcess {
            cfg,
            rho,
            state: [0.0; ACTION_DIM],
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xda27_0a5e_d15e_ab1e),
        };
        // Start from the stationary distribution.
        for i in 0..ACTION_DIM {
            p.state[i] = p.sigma(i) * p.gauss();
        }
        p
    }

    fn sigma(&self, joint: usize) -> f32 {
        if joint < ARM_DOF {
            self.cfg.arm_sigma
        } else {
            self.cfg.hand_sigma
        }
    }

    /// A standard normal sample (Box-Muller).
    fn gauss(&mut self) -> f32 {
        let u1: f32 = self.rng.random_range(f32::EPSILON..1.0);
        let u2: f32 = self.rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }

    /// The next noise vector (rad per joint target).
    pub fn sample(&mut self) -> [f32; ACTION_DIM] {
        let innovation = (1.0 - self.rho * self.rho).sqrt();
        for i in 0..ACTION_DIM {
            let e = self.gauss();
            self.state[i] = self.rho * self.state[i] + innovation * self.sigma(i) * e;
        }
        self.state
    }
}

/// One simulator step of `action`, with the next sample of `noise` added to
/// the executed targets when there is one. Returns the step and its label:
/// the joint targets the clean action commands from this state (without
/// noise, what was executed).
pub fn step_with_noise(
    env: &mut Env,
    action: [f32; ACTION_DIM],
    noise: Option<&mut NoiseProcess>,
) -> Result<(crate::sim::Step, Vec<f32>), SimError> {
    match noise {
        Some(p) => {
            let label = env.command_for(&action);
            let mut noisy = action;
            for (v, n) in noisy.iter_mut().zip(p.sample()) {
                *v += n;
            }
            Ok((env.step(&noisy)?, label))
        }
        None => {
            let step = env.step(&action)?;
            let label = step.applied.clone();
            Ok((step, label))
        }
    }
}

/// [`run_episode`] with `noise` injected into the executed actions:
/// `on_step(obs, state, step, label)` also gets the label, the joint targets
/// the simulator would have commanded for the clean expert action from the
/// same state ([`Env::command_for`]); `step.applied` is what was executed.
/// Without noise the label is `step.applied`. The noise is seeded from
/// `seed` and leaves the expert's own per-episode style unchanged.
pub fn run_episode_with(
    env: &mut Env,
    seed: u64,
    noise: &ActionNoise,
    mut on_step: impl FnMut(&Observation, &[f32], &crate::sim::Step, &[f32]),
) -> Result<EpisodeOutcome, SimError> {
    let mut obs = env.reset(seed)?;
    let mut expert = ScriptedExpert::new(env.spec(), &obs, seed);
    let mut process = (!noise.is_zero()).then(|| NoiseProcess::new(*noise, seed));
    let mut max_h = f32::MIN;
    loop {
        let a = expert.act();
        let state = env.state();
        let (step, label) = match step_with_noise(env, a, process.as_mut()) {
            Ok(done) => done,
            Err(SimError::Diverged { step, what }) => {
                // The episode ends as a failure before the broken step.
                tracing::warn!(
                    "expert episode (seed {seed}): physics diverged at step {step}: {what}"
                );
                return Ok(EpisodeOutcome {
                    seed,
                    success: false,
                    steps: step.saturating_sub(1),
                    max_cube_height: max_h,
                    diverged: true,
                });
            }
            Err(e) => return Err(e),
        };
        max_h = max_h.max(step.info.cube_height);
        on_step(&obs, &state, &step, &label);
        if step.done {
            return Ok(EpisodeOutcome {
                seed,
                success: step.info.progress.success,
                steps: step.info.step,
                max_cube_height: max_h,
                diverged: false,
            });
        }
        obs = step.obs;
    }
}
