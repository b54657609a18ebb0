//! The actor-critic model: network shapes ([`Arch`]) and [`ActorCritic`],
//! a Gaussian policy and an optional critic sharing one parameter store.

use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::error::{Result, TrainError};
use super::nn::{self, Activation, GaussianPolicy, Mlp, ParamStore};

/// Network shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Arch {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Actor hidden sizes.
    pub actor_hidden: Vec<usize>,
    /// Critic hidden sizes (empty = no critic).
    pub critic_hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Initial action standard deviation.
    pub init_std: f64,
}

/// A Gaussian policy and (for PPO) a critic, sharing one parameter store
/// (`actor.*`, `critic.*`).
#[derive(Clone)]
pub struct ActorCritic {
    /// All parameters.
    pub store: ParamStore,
    /// The policy.
    pub policy: GaussianPolicy,
    /// The value network.
    pub critic: Option<Mlp>,
    /// Shapes.
    pub arch: Arch,
    /// Where the tensors live.
    pub device: Device,
}

impl ActorCritic {
    /// A freshly initialised model; `seed` fixes the initial weights.
    pub fn new(arch: &Arch, seed: u64, device: &Device) -> Result<Self> {
        if arch.obs_dim == 0 || arch.act_dim == 0 {
            return Err(TrainError::Dimension(
                "observation and action widths must be positive".into(),
            ));
        }
        let mut rng = nn::rng(seed);
        let mut store = ParamStore::new();
        let policy = GaussianPolicy::new(
            &mut store,
            arch.obs_dim,
            &arch.actor_hidden,
            arch.act_dim,
            arch.activation,
            arch.init_std,
            &mut rng,
            device,
        )?;
        let critic = if arch.critic_hidden.is_empty() {
            None
        } else {
            Some(Mlp::new(
                &mut store,
                "critic",
                arch.obs_dim,
                &arch.critic_hidden,
                1,
                arch.activation,
                &mut rng,
                device,
            )?)
        };
        Ok(ActorCritic {
            store,
            policy,
            critic,
            arch: arch.clone(),
            device: device.clone(),
        })
    }

    /// A copy with weights of its own (`clone` shares them).
    pub fn duplicate(&self) -> Result<Self> {
        let copy = ActorCritic::new(&self.arch, 0, &self.device)?;
        copy.store
            .load_from(&self.store.to_map(), "", Path::new("<copy>"))?;
        Ok(copy)
    }

    /// One step of an exponential moving average of `other`'s weights:
    /// each weight becomes `decay * own + (1 - decay) * other's`.
    pub fn average_towards(&self, other: &ActorCritic, decay: f64) -> Result<()> {
        if self.arch != other.arch {
            return Err(TrainError::Dimension(
                "averaging weights of models with other shapes".into(),
            ));
        }
        for ((_, own), (_, theirs)) in self.store.entries().iter().zip(other.store.entries()) {
            let t = ((own.as_tensor() * decay)? + (theirs.as_tensor() * (1.0 - decay))?)?;
            own.set(&t)?;
        }
        Ok(())
    }

    /// Values of a batch of normalised observations, shape `(batch,)`.
    pub fn value(&self, obs: &Tensor) -> Result<Tensor> {
        let c = self
            .critic
            .as_ref()
            .ok_or_else(|| TrainError::Config("this model has no critic".into()))?;
        Ok(c.forward(obs)?.squeeze(1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_moving_average_step_blends_the_weights_and_a_duplicate_owns_its_own() {
        let arch = Arch {
            obs_dim: 3,
            act_dim: 2,
            actor_hidden: vec![4],
            critic_hidden: vec![],
            activation: Activation::Relu,
            init_std: 0.5,
        };
        let a = ActorCritic::new(&arch, 1, &Device::Cpu).unwrap();
        let b = ActorCritic::new(&arch, 2, &Device::Cpu).unwrap();
        let avg = a.duplicate().unwrap();
        avg.average_towards(&b, 0.75).unwrap();
        let flat = |m: &ActorCritic, name: &str| {
            m.store.to_map()[name]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        for name in ["actor.0.weight", "actor.1.bias", "actor.log_std"] {
            let (x, y, z) = (flat(&a, name), flat(&b, name), flat(&avg, name));
            for i in 0..x.len() {
                let want = 0.75 * x[i] + 0.25 * y[i];
                assert!(
                    (z[i] - want).abs() < 1e-6,
                    "{name}[{i}]: {} vs {want}",
                    z[i]
                );
            }
        }
        // `a` itself did not move.
        let fresh = ActorCritic::new(&arch, 1, &Device::Cpu).unwrap();
        assert_eq!(flat(&a, "actor.0.weight"), flat(&fresh, "actor.0.weight"));
        let other = Arch { act_dim: 3, ..arch };
        let c = ActorCritic::new(&other, 1, &Device::Cpu).unwrap();
        assert!(avg.average_towards(&c, 0.5).is_err());
    }
}
