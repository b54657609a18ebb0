//! The actor-critic model: network shapes ([`Arch`]) with the bounds a
//! model must keep ([`MAX_WIDTH`], [`MAX_HIDDEN_LAYERS`],
//! [`MAX_PARAMETERS`]) and the tensors it holds, and [`ActorCritic`], a
//! Gaussian policy and an optional critic sharing one parameter store.

use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::error::{Result, TrainError};
use super::nn::{self, Activation, GaussianPolicy, Mlp, ParamStore};

/// Widest layer a model may have: observation, action or hidden width.
pub const MAX_WIDTH: usize = 16_384;

/// Most hidden layers one network (actor or critic) may have.
pub const MAX_HIDDEN_LAYERS: usize = 16;

/// Most parameters (scalars) a model may hold: 2^26, 256 MiB of f32.
pub const MAX_PARAMETERS: usize = 1 << 26;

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
    /// The critic's outputs: one value per reward group (PPO's
    /// `split_advantages`), 1 otherwise.
    #[serde(default = "one_head")]
    pub value_heads: usize,
}

fn one_head() -> usize {
    1
}

/// Most value heads a critic may have.
pub const MAX_VALUE_HEADS: usize = 16;

impl Arch {
    /// Checks every field against the bounds above, before anything is
    /// allocated; the error names the field (`arch.actor_hidden[1]: ...`).
    pub fn check(&self) -> std::result::Result<(), String> {
        let width = |field: &str, w: usize| {
            if (1..=MAX_WIDTH).contains(&w) {
                Ok(())
            } else {
                Err(format!("arch.{field} is {w} (must be 1 to {MAX_WIDTH})"))
            }
        };
        width("obs_dim", self.obs_dim)?;
        width("act_dim", self.act_dim)?;
        for (field, hidden) in [
            ("actor_hidden", &self.actor_hidden),
            ("critic_hidden", &self.critic_hidden),
        ] {
            check_hidden(&format!("arch.{field}"), hidden)?;
        }
        if !(1..=MAX_VALUE_HEADS).contains(&self.value_heads) {
            return Err(format!(
                "arch.value_heads is {} (must be 1 to {MAX_VALUE_HEADS})",
                self.value_heads
            ));
        }
        if !(self.init_std.is_finite() && self.init_std > 0.0) {
            return Err(format!(
                "arch.init_std is {} (must be finite and > 0)",
                self.init_std
            ));
        }
        let n = self.num_parameters();
        if n > MAX_PARAMETERS {
            return Err(format!(
                "arch: {n} parameters, more than the {MAX_PARAMETERS} a model may hold"
            ));
        }
        Ok(())
    }

    /// The tensors of the model in the order it creates them, with their
    /// shapes: `actor.{i}.weight` `(in, out)` and `actor.{i}.bias` `(out)`
    /// per layer, `actor.log_std` `(act_dim)`, then the critic's layers.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = Vec::new();
        let mut mlp = |prefix: &str, hidden: &[usize], out_dim: usize| {
            let mut dims = vec![self.obs_dim];
            dims.extend_from_slice(hidden);
            dims.push(out_dim);
            for (i, w) in dims.windows(2).enumerate() {
                out.push((format!("{prefix}.{i}.weight"), vec![w[0], w[1]]));
                out.push((format!("{prefix}.{i}.bias"), vec![w[1]]));
            }
        };
        mlp("actor", &self.actor_hidden, self.act_dim);
        let critic = !self.critic_hidden.is_empty();
        if critic {
            mlp("critic", &self.critic_hidden, self.value_heads);
        }
        // The log std follows the actor's layers (created with the policy).
        let at = 2 * (self.actor_hidden.len() + 1);
        out.insert(at, ("actor.log_std".into(), vec![self.act_dim]));
        out
    }

    /// Parameters (scalars) of the model, saturating.
    pub fn num_parameters(&self) -> usize {
        self.tensors()
            .iter()
            .map(|(_, s)| s.iter().fold(1usize, |a, d| a.saturating_mul(*d)))
            .fold(0usize, usize::saturating_add)
    }
}

/// Checks a list of hidden sizes (a config's or a sidecar's `field`): at
/// most [`MAX_HIDDEN_LAYERS`] layers, each 1 to [`MAX_WIDTH`] wide.
pub fn check_hidden(field: &str, hidden: &[usize]) -> std::result::Result<(), String> {
    if hidden.len() > MAX_HIDDEN_LAYERS {
        return Err(format!(
            "{field} has {} layers (at most {MAX_HIDDEN_LAYERS})",
            hidden.len()
        ));
    }
    for (i, h) in hidden.iter().enumerate() {
        if !(1..=MAX_WIDTH).contains(h) {
            return Err(format!("{field}[{i}] is {h} (must be 1 to {MAX_WIDTH})"));
        }
    }
    Ok(())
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
    /// A freshly initialised model; `seed` fixes the initial weights. An
    /// [`Arch`] outside its bounds ([`Arch::check`]) is an error.
    pub fn new(arch: &Arch, seed: u64, device: &Device) -> Result<Self> {
        arch.check().map_err(TrainError::Config)?;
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
                arch.value_heads,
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

    /// Values of a batch of normalised observations, shape `(batch,
    /// value_heads)`.
    pub fn value(&self, obs: &Tensor) -> Result<Tensor> {
        let c = self
            .critic
            .as_ref()
            .ok_or_else(|| TrainError::Config("this model has no critic".into()))?;
        c.forward(obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_arch_lists_the_tensors_the_model_creates_and_checks_its_bounds() {
        for (critic_hidden, value_heads) in [(vec![], 1), (vec![5, 6], 1), (vec![5], 2)] {
            let arch = Arch {
                obs_dim: 3,
                act_dim: 2,
                actor_hidden: vec![4, 7],
                critic_hidden,
                activation: Activation::Elu,
                init_std: 0.5,
                value_heads,
            };
            let m = ActorCritic::new(&arch, 1, &Device::Cpu).unwrap();
            let made: Vec<(String, Vec<usize>)> = m
                .store
                .entries()
                .iter()
                .map(|(n, v)| (n.clone(), v.dims().to_vec()))
                .collect();
            assert_eq!(arch.tensors(), made);
            assert_eq!(arch.num_parameters(), m.store.num_scalars());
        }
        let ok = Arch {
            obs_dim: 3,
            act_dim: 2,
            actor_hidden: vec![4],
            critic_hidden: vec![],
            activation: Activation::Relu,
            init_std: 0.5,
            value_heads: 1,
        };
        let bad = [
            (
                Arch {
                    obs_dim: 0,
                    ..ok.clone()
                },
                "arch.obs_dim",
            ),
            (
                Arch {
                    act_dim: MAX_WIDTH + 1,
                    ..ok.clone()
                },
                "arch.act_dim",
            ),
            (
                Arch {
                    actor_hidden: vec![4, 0],
                    ..ok.clone()
                },
                "arch.actor_hidden[1]",
            ),
            (
                Arch {
                    value_heads: 0,
                    ..ok.clone()
                },
                "arch.value_heads",
            ),
            (
                Arch {
                    critic_hidden: vec![1_000_000_000],
                    ..ok.clone()
                },
                "arch.critic_hidden[0]",
            ),
            (
                Arch {
                    actor_hidden: vec![8; MAX_HIDDEN_LAYERS + 1],
                    ..ok.clone()
                },
                "arch.actor_hidden has",
            ),
            (
                Arch {
                    actor_hidden: vec![MAX_WIDTH; 2],
                    ..ok.clone()
                },
                "parameters",
            ),
            (
                Arch {
                    init_std: -1.0,
                    ..ok.clone()
                },
                "arch.init_std",
            ),
            (
                Arch {
                    init_std: f64::NAN,
                    ..ok.clone()
                },
                "arch.init_std",
            ),
        ];
        for (arch, field) in bad {
            let e = ActorCritic::new(&arch, 0, &Device::Cpu)
                .err()
                .unwrap()
                .to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn a_moving_average_step_blends_the_weights_and_a_duplicate_owns_its_own() {
        let arch = Arch {
            obs_dim: 3,
            act_dim: 2,
            actor_hidden: vec![4],
            critic_hidden: vec![],
            activation: Activation::Relu,
            init_std: 0.5,
            value_heads: 1,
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
