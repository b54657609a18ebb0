//! Watching episodes as they run: what `eval` and `expert` hand their
//! episodes to (the live view), step by step.

use super::{Observation, Step};

/// Something that watches episodes step by step.
pub trait EpisodeWatch {
    /// Episode `episode` (seed `seed`) starts from `obs`, the simulator in `state`.
    fn reset(&mut self, episode: usize, seed: u64, obs: &Observation, state: &[f32]);
    /// Episode `episode` (seed `seed`) took `step` from `obs`, the
    /// simulator in `state` before it.
    fn step(&mut self, episode: usize, seed: u64, obs: &Observation, state: &[f32], step: &Step);
}
