//! Many environments stepped in parallel on threads: a [`VecEnv`] stepping
//! together, or [`par_episodes`] running whole episodes per worker.

use std::ops::Range;

use rayon::prelude::*;

use super::{Env, SimError, Step, TaskSpec};

/// Runs `f(env, i)` for every `i` in `indices` on `pool`, each worker thread
/// building one environment for `spec` and reusing it; results come back in
/// index order, so they do not depend on the thread count.
pub fn par_episodes<T, E>(
    pool: &rayon::ThreadPool,
    spec: &TaskSpec,
    indices: Range<usize>,
    f: impl Fn(&mut Env, usize) -> Result<T, E> + Sync + Send,
) -> Result<Vec<T>, E>
where
    T: Send,
    E: From<SimError> + Send,
{
    pool.install(|| {
        indices
            .into_par_iter()
            .map_init(
                || Env::new(spec.clone()),
                |env, i| match env {
                    Ok(env) => f(env, i),
                    Err(e) => Err(E::from(e.clone())),
                },
            )
            .collect()
    })
}

/// A batch of environments that step together, spread over a thread pool.
pub struct VecEnv {
    envs: Vec<Env>,
    pool: rayon::ThreadPool,
}

impl VecEnv {
    /// Wraps `envs`, stepping them on `threads` threads (0 = one per core).
    pub fn new(envs: Vec<Env>, threads: usize) -> Result<Self, SimError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| SimError::Urdf(format!("thread pool: {e}")))?;
        Ok(VecEnv { envs, pool })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether there are no environments.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// Mutable access to the environments.
    pub fn envs_mut(&mut self) -> &mut [Env] {
        &mut self.envs
    }

    /// Steps environment `i` with `actions[i]`, all in parallel.
    pub fn step(&mut self, actions: &[Vec<f32>]) -> Vec<Result<Step, SimError>> {
        let envs = &mut self.envs;
        self.pool.install(|| {
            envs.par_iter_mut()
                .zip(actions.par_iter())
                .map(|(env, a)| env.step(a))
                .collect()
        })
    }

    /// Runs `f` on every environment in parallel and collects its results.
    pub fn map<T: Send>(&mut self, f: impl Fn(usize, &mut Env) -> T + Sync + Send) -> Vec<T> {
        let envs = &mut self.envs;
        self.pool.install(|| {
            envs.par_iter_mut()
                .enumerate()
                .map(|(i, e)| f(i, e))
                .collect()
        })
    }
}
