//! The vendored rapier3d (`vendor/rapier3d`, see its PATCH.md) is a faster
//! step with the same results: its LU solves as nalgebra's does to the bit,
//! and a seeded expert episode reproduces the digest recorded for the
//! simulator revision. The first test does not build without the patch.

use dexbridge::expert::run_episode;
use dexbridge::sim::{Env, TaskKind, TaskSpec, SIM_REVISION};
use nalgebra::{DMatrix, LU};
use rand::{Rng, SeedableRng};
use rapier3d::dynamics::DenseLu;

#[test]
fn the_patched_lu_factorises_and_solves_as_nalgebra_does_to_the_bit() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut lu = DenseLu::new();
    // Sizes up to 12 run with compile-time bounds, larger ones not.
    for n in 1..=14 {
        for trial in 0..20 {
            // Random matrices need row swaps; every fourth one is the
            // diagonally dominant kind a mass matrix is, which needs none.
            let padded = DMatrix::<f32>::from_fn(n + 2, n + 2, |i, j| {
                let x = rng.random_range(-1.0f32..1.0);
                if trial % 4 == 0 && i == j {
                    x + 10.0
                } else {
                    x
                }
            });
            let m = padded.view((0, 0), (n, n)).into_owned();
            lu.factorize(&padded, n);
            assert_eq!(lu.dim(), n);
            let reference = LU::new(m.clone());
            let b = DMatrix::<f32>::from_fn(n, 2, |_, _| rng.random_range(-1.0f32..1.0));

            let mut ours = b.clone();
            let mut theirs = b.clone();
            assert_eq!(lu.solve_mut(&mut ours), reference.solve_mut(&mut theirs));
            let bits = |x: &DMatrix<f32>| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&ours), bits(&theirs), "n {n}, trial {trial}");

            // A column seen through a strided view (every other entry).
            let spread = DMatrix::<f32>::from_fn(2 * n, 1, |i, _| b[(i / 2, 0)]);
            let mut strided = spread.clone();
            lu.solve_mut(&mut strided.view_with_steps_mut((0, 0), (n, 1), (1, 0)));
            let solved: Vec<u32> = (0..n).map(|i| strided[(2 * i, 0)].to_bits()).collect();
            let first: Vec<u32> = (0..n).map(|i| theirs[(i, 0)].to_bits()).collect();
            assert_eq!(solved, first, "strided, n {n}, trial {trial}");
        }
    }
}

/// Simulator revision, and the FNV-1a digest of every observation and
/// reward of one seeded scripted-expert pick-and-place episode under it.
/// A change that moves the dynamics by one bit changes the digest, and is a
/// new model revision: bump `SIM_REVISION` and record the new digest here.
/// A change that only makes the step faster (the vendored rapier's
/// mass-matrix and LU code) leaves it as it is.
const TRAJECTORY_DIGEST: (u32, u64) = (2, 0xa1e9_cff4_6634_e681);

#[test]
#[cfg(target_arch = "x86_64")]
fn a_seeded_expert_episode_reproduces_the_revisions_trajectory_digest() {
    let mut env = Env::new(TaskSpec::new(TaskKind::PickPlace)).expect("scene");
    let mut digest: u64 = 0xcbf2_9ce4_8422_2325;
    let mut steps = 0;
    let outcome = run_episode(&mut env, 7, |_, _, s| {
        // `Debug` prints each float's shortest round-trip form: its bits.
        for byte in format!("{:?}{}", s.obs, s.reward.to_bits()).bytes() {
            digest = (digest ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3);
        }
        steps += 1;
    })
    .expect("episode");
    assert!(outcome.success, "the expert's episode 7 fails");
    assert_eq!(
        (SIM_REVISION, digest),
        TRAJECTORY_DIGEST,
        "the simulator's trajectory changed ({steps} steps): a new model revision \
         needs SIM_REVISION bumped and the digest recorded"
    );
}
