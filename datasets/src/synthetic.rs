//! Deterministic synthetic episodes for tests, benchmarks and the hidden
//! `dexbridge dataset record-synthetic` command. The shapes mirror the
//! simulator's (21 joint targets, the six standard observation keys).
use std::collections::BTreeMap;

use crate::schema::{ActionLayout, EnvArgs, Episode, EpisodeMeta, Matrix, Source};

/// Observation keys and widths used by the synthetic generator.
pub const OBS_KEYS: &[(&str, usize)] = &[
    ("arm_joint_pos", 6),
    ("arm_joint_vel", 6),
    ("hand_joint_pos", 15),
    ("eef_pose", 7),
    ("object_pos", 3),
    ("prev_action", 21),
];

/// Width of the synthetic simulator state.
pub const STATE_DIM: usize = 40;
/// Width of the synthetic tracking frame.
pub const TRACKING_DIM: usize = 26;

/// A small, stable PRNG (SplitMix64).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// Seeds the generator.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// The 21-joint layout (6 arm + 15 hand) with plausible limits.
pub fn action_layout() -> ActionLayout {
    let mut names = Vec::new();
    let mut lower = Vec::new();
    let mut upper = Vec::new();
    for i in 0..6 {
        names.push(format!("arm_joint_{i}"));
        lower.push(-std::f32::consts::TAU);
        upper.push(std::f32::consts::TAU);
    }
    for i in 0..15 {
        names.push(format!("hand_joint_{i}"));
        lower.push(0.0);
        upper.push(1.6);
    }
    ActionLayout {
        names,
        lower,
        upper,
    }
}

/// Env args of the synthetic task.
pub fn env_args() -> EnvArgs {
    EnvArgs::new(
        "DexbridgeLiftCube",
        "lift_cube",
        "ur5_adapt_hand",
        100.0,
        OBS_KEYS.iter().map(|(k, _)| k.to_string()).collect(),
        action_layout(),
    )
}

/// A deterministic episode of `len` steps from `seed`.
pub fn episode(seed: u64, len: usize, source: Source) -> Episode {
    let mut rng = Rng::new(seed);
    let layout = action_layout();
    let a = layout.len();
    let mut actions = Vec::with_capacity(len * a);
    for t in 0..len {
        for j in 0..a {
            let (lo, hi) = (layout.lower[j], layout.upper[j]);
            let phase = (t as f32 * 0.01 + j as f32).sin() * 0.5 + 0.5;
            actions.push(lo + (hi - lo) * (0.9 * phase + 0.1 * rng.unit()));
        }
    }
    let mat = |cols: usize, rng: &mut Rng| {
        Matrix::new(
            cols,
            (0..len * cols).map(|_| rng.unit() * 2.0 - 1.0).collect(),
        )
    };
    let mut obs = BTreeMap::new();
    let mut next_obs = BTreeMap::new();
    for (k, d) in OBS_KEYS {
        obs.insert(k.to_string(), mat(*d, &mut rng));
        next_obs.insert(k.to_string(), mat(*d, &mut rng));
    }
    let states = mat(STATE_DIM, &mut rng);
    let success = !rng.next_u64().is_multiple_of(3);
    let rewards: Vec<f32> = (0..len).map(|t| t as f32 / len as f32).collect();
    let mut dones = vec![0u8; len];
    if let Some(d) = dones.last_mut() {
        *d = 1;
    }
    let teleop = source == Source::Teleop;
    let tracking = teleop.then(|| mat(TRACKING_DIM, &mut rng));
    let mut flags = BTreeMap::new();
    if teleop {
        flags.insert(
            "tracking_stale".to_string(),
            (0..len)
                .map(|_| rng.next_u64().is_multiple_of(20) as u8)
                .collect(),
        );
    }
    Episode {
        meta: Some(EpisodeMeta {
            success,
            source,
            seed,
            operator: if teleop {
                "synthetic-operator".into()
            } else {
                String::new()
            },
            created: "2026-01-01T00:00:00Z".into(),
            duration_s: len as f64 / 100.0,
            tags: Vec::new(),
        }),
        actions_raw: Matrix::new(a, actions),
        rewards,
        dones,
        states,
        obs,
        next_obs,
        tracking,
        flags,
    }
}

/// Episode number `n` of a synthetic recording: seed `seed + n`, length
/// `steps + 7n mod 50`, sources cycling teleop, synthetic, policy.
pub fn numbered_episode(seed: u64, n: u64, steps: usize) -> Episode {
    let len = steps + (n as usize * 7) % 50;
    let source = match n % 3 {
        0 => Source::Teleop,
        1 => Source::Synthetic,
        _ => Source::Policy,
    };
    episode(seed + n, len, source)
}
