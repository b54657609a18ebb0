//! Inference: [`Policy`], a checkpoint's deterministic mean actions for
//! raw observations, and [`ChunkEnsemble`], the temporal ensemble that
//! turns a chunking policy's predictions into one action per step.

use std::collections::VecDeque;
use std::path::Path;

use candle_core::Device;

use super::checkpoint::{self, CheckpointMeta};
use super::error::{Result, TrainError};
use super::model::ActorCritic;
use super::nn;
use crate::sim::Observation;

/// A trained policy for inference: deterministic mean actions mapped to
/// joint targets.
pub struct Policy {
    /// The sidecar.
    pub meta: CheckpointMeta,
    /// The model.
    pub model: ActorCritic,
}

impl Policy {
    /// Loads a checkpoint for inference on the CPU.
    pub fn load(path: &Path) -> Result<Self> {
        let (meta, model) = checkpoint::load(path, &Device::Cpu)?;
        crate::sim::warn_other_revision(
            &format!("checkpoint {}", path.display()),
            meta.sim_revision,
        );
        Ok(Policy { meta, model })
    }

    /// Checks that the policy fits a task's observation width and its
    /// `env_width` joint targets.
    pub fn check_dims(&self, obs: &Observation, env_width: usize) -> Result<()> {
        let od = obs.flat(&self.meta.obs_keys)?.len();
        if od != self.meta.arch.obs_dim {
            return Err(TrainError::Dimension(format!(
                "the checkpoint expects {} observation values ({}), the task gives {od}",
                self.meta.arch.obs_dim,
                self.meta.obs_keys.join(" + ")
            )));
        }
        let chunk = self.meta.chunk;
        let drives = self.meta.action.env_width();
        if drives != env_width || self.meta.action.lower.len() * chunk != self.meta.arch.act_dim {
            return Err(TrainError::Dimension(format!(
                "the checkpoint outputs {} action values in chunks of {chunk} for {drives} joint targets, the task takes {env_width} per step",
                self.meta.arch.act_dim
            )));
        }
        Ok(())
    }

    /// Normalised mean action chunks (`chunk` actions per row, see
    /// [`CheckpointMeta::chunk`]) of raw flattened observations (row-major).
    pub fn mean_actions(&self, mut obs_rows: Vec<f32>) -> Result<Vec<f32>> {
        self.meta.obs_norm.apply(&mut obs_rows);
        let x = nn::matrix(obs_rows, self.meta.arch.obs_dim, &self.model.device)?;
        let mu = self.model.policy.forward_mean(&x)?;
        Ok(mu.flatten_all()?.to_vec1()?)
    }

    /// The temporal ensemble that turns this policy's chunks into one
    /// action per step, for `episodes` episodes run side by side.
    pub fn ensemble(&self, episodes: usize) -> ChunkEnsemble {
        let chunk = self.meta.chunk;
        ChunkEnsemble::new(chunk, self.meta.arch.act_dim / chunk, episodes)
    }
}

/// Temporal ensembling of action chunks (one per episode): each step's
/// action is the mean of every prediction made for that step by the last
/// `k` chunks of its episode, a chunk being `k` consecutive actions
/// `act_dim` wide predicted from one observation. With `k` 1 it passes the
/// actions through.
#[derive(Debug, Clone)]
pub struct ChunkEnsemble {
    k: usize,
    act_dim: usize,
    /// Per episode, its newest chunks first.
    history: Vec<VecDeque<Vec<f32>>>,
}

impl ChunkEnsemble {
    /// An ensemble of chunks `k` actions long for `episodes` episodes.
    pub fn new(k: usize, act_dim: usize, episodes: usize) -> Self {
        ChunkEnsemble {
            k: k.max(1),
            act_dim,
            history: vec![Default::default(); episodes],
        }
    }

    /// Forgets episode `i`'s chunks (it restarts).
    pub fn reset(&mut self, i: usize) {
        if let Some(h) = self.history.get_mut(i) {
            h.clear();
        }
    }

    /// The actions of episodes `active` (rows `act_dim` wide) from their
    /// newest chunks (rows `k * act_dim` wide, in the same order).
    pub fn step(&mut self, active: &[usize], chunks: &[f32]) -> Result<Vec<f32>> {
        let (k, ad) = (self.k, self.act_dim);
        if chunks.len() != active.len() * k * ad {
            return Err(TrainError::Dimension(format!(
                "the policy gave {} values for {} chunks of {k} x {ad}",
                chunks.len(),
                active.len()
            )));
        }
        let mut out = Vec::with_capacity(active.len() * ad);
        for (c, &i) in chunks.chunks_exact(k * ad).zip(active) {
            let h = self.history.get_mut(i).ok_or_else(|| {
                TrainError::Dimension(format!("episode {i} is not in the ensemble"))
            })?;
            h.push_front(c.to_vec());
            h.truncate(k);
            let n = h.len() as f32;
            out.extend((0..ad).map(|d| {
                h.iter()
                    .enumerate()
                    .map(|(age, p)| p[age * ad + d])
                    .sum::<f32>()
                    / n
            }));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::ChunkEnsemble;

    #[test]
    fn the_ensemble_averages_every_prediction_made_for_the_step() {
        // Chunks of 3 actions, 1 value wide, for episodes 0 and 1.
        let mut e = ChunkEnsemble::new(3, 1, 2);
        // Step 0: both episodes predict; only their own first actions count.
        assert_eq!(
            e.step(&[0, 1], &[1.0, 2.0, 3.0, 10.0, 20.0, 30.0]).unwrap(),
            vec![1.0, 10.0]
        );
        // Step 1, episode 1 only: its new first action and the old chunk's second.
        assert_eq!(
            e.step(&[1], &[40.0, 50.0, 60.0]).unwrap(),
            vec![(40.0 + 20.0) / 2.0]
        );
        // Step 2: three predictions for the step; the oldest chunk's third.
        let a = e.step(&[1], &[70.0, 80.0, 90.0]).unwrap();
        assert_eq!(a, vec![(70.0 + 50.0 + 30.0) / 3.0]);
        // Step 3: the first chunk has run out; the last three remain.
        let a = e.step(&[1], &[0.0, 0.0, 0.0]).unwrap();
        assert_eq!(a, vec![(0.0 + 80.0 + 60.0) / 3.0]);
        // Episode 0 kept its own history.
        assert_eq!(
            e.step(&[0], &[5.0, 5.0, 5.0]).unwrap(),
            vec![(5.0 + 2.0) / 2.0]
        );
    }

    #[test]
    fn chunks_of_one_pass_through_and_a_wrong_width_is_an_error() {
        let mut e = ChunkEnsemble::new(1, 2, 1);
        assert_eq!(e.step(&[0], &[0.5, -0.5]).unwrap(), vec![0.5, -0.5]);
        assert_eq!(e.step(&[0], &[0.1, 0.2]).unwrap(), vec![0.1, 0.2]);
        let err = e.step(&[0], &[0.1, 0.2, 0.3]).unwrap_err().to_string();
        assert!(err.contains("3 values for 1 chunks of 1 x 2"), "{err}");
        assert!(ChunkEnsemble::new(1, 1, 1).step(&[4], &[0.0]).is_err());
    }
}
