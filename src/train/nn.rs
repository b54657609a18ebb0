//! Neural-network pieces on candle: a named parameter store with seeded
//! initialisation, MLPs with their own backward pass (a forward pass that
//! keeps each layer's output, and the gradients through the layers from the
//! gradient at the output), the Gaussian policy (mean network and a
//! state-independent learned log std), empirical observation
//! normalisation and the compute device by name. Training differentiates a
//! loss with autograd only with respect to the networks' outputs, and takes
//! it from there with [`Mlp::backward`].

use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

use candle_core::{backprop::GradStore, DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::error::{Result, TrainError};

mod dense;
pub use dense::Activation;
pub(crate) use dense::{f32s, f32s_mut};

/// The compute device from its name: `cpu`, or `cuda` / `cuda:N` (needs the
/// `cuda` cargo feature).
pub fn device_from_name(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        n if n == "cuda" || n.starts_with("cuda:") => {
            let ord = n
                .strip_prefix("cuda:")
                .map(|s| s.parse::<usize>())
                .transpose()
                .map_err(|_| TrainError::Config(format!("bad device {n:?}")))?
                .unwrap_or(0);
            Ok(Device::new_cuda(ord)?)
        }
        other => Err(TrainError::Config(format!(
            "unknown device {other:?} (use cpu, cuda or cuda:N)"
        ))),
    }
}

/// ln(2 pi) / 2.
pub const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// Named trainable tensors in creation order.
#[derive(Clone, Default)]
pub struct ParamStore {
    entries: Vec<(String, Var)>,
}

impl ParamStore {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a parameter.
    pub fn add(&mut self, name: &str, t: Tensor) -> Result<Var> {
        let v = Var::from_tensor(&t)?;
        self.entries.push((name.to_string(), v.clone()));
        Ok(v)
    }

    /// The parameters in creation order.
    pub fn vars(&self) -> Vec<Var> {
        self.entries.iter().map(|(_, v)| v.clone()).collect()
    }

    /// Names and parameters.
    pub fn entries(&self) -> &[(String, Var)] {
        &self.entries
    }

    /// Parameters whose name starts with `prefix`.
    pub fn vars_with_prefix(&self, prefix: &str) -> Vec<Var> {
        self.entries
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, v)| v.clone())
            .collect()
    }

    /// Total number of scalars.
    pub fn num_scalars(&self) -> usize {
        self.entries.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// The tensors by name (detached copies).
    pub fn to_map(&self) -> HashMap<String, Tensor> {
        self.entries
            .iter()
            .map(|(n, v)| (n.clone(), v.as_detached_tensor()))
            .collect()
    }

    /// Writes all parameters to a safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.to_map(), path)?;
        Ok(())
    }

    /// Sets every parameter whose name starts with `prefix` from `map`; a
    /// missing name or a different shape is an error naming it.
    pub fn load_from(
        &self,
        map: &HashMap<String, Tensor>,
        prefix: &str,
        path: &Path,
    ) -> Result<()> {
        for (name, var) in self.entries.iter().filter(|(n, _)| n.starts_with(prefix)) {
            let t = map.get(name).ok_or_else(|| TrainError::Checkpoint {
                path: path.to_path_buf(),
                detail: format!("missing tensor {name}"),
            })?;
            if t.dims() != var.dims() {
                return Err(TrainError::Checkpoint {
                    path: path.to_path_buf(),
                    detail: format!(
                        "tensor {name} has shape {:?}, the model needs {:?}",
                        t.dims(),
                        var.dims()
                    ),
                });
            }
            var.set(&t.to_device(var.device())?.to_dtype(DType::F32)?)?;
        }
        Ok(())
    }
}

/// A fully connected network; weights are stored `(in, out)`.
#[derive(Clone)]
pub struct Mlp {
    layers: Vec<(Var, Var)>,
    activation: Activation,
}

impl Mlp {
    /// Builds `in_dim -> hidden... -> out_dim` with PyTorch's default
    /// initialisation (uniform in ±1/sqrt(fan_in)), registered as
    /// `{prefix}.{i}.weight` / `.bias`. `out_scale` multiplies the last
    /// layer's initial weights.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        prefix: &str,
        in_dim: usize,
        hidden: &[usize],
        out_dim: usize,
        activation: Activation,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Self> {
        let mut dims = vec![in_dim];
        dims.extend_from_slice(hidden);
        dims.push(out_dim);
        let mut layers = Vec::new();
        for (i, w) in dims.windows(2).enumerate() {
            let (fi, fo) = (w[0], w[1]);
            let bound = 1.0 / (fi as f32).sqrt();
            let wv: Vec<f32> = (0..fi * fo)
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            let bv: Vec<f32> = (0..fo).map(|_| rng.random_range(-bound..bound)).collect();
            let wt = Tensor::from_vec(wv, (fi, fo), device)?;
            let bt = Tensor::from_vec(bv, fo, device)?;
            let wvar = store.add(&format!("{prefix}.{i}.weight"), wt)?;
            let bvar = store.add(&format!("{prefix}.{i}.bias"), bt)?;
            layers.push((wvar, bvar));
        }
        Ok(Mlp { layers, activation })
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.layers.first().map(|(w, _)| w.dims()[0]).unwrap_or(0)
    }

    /// Each layer's weight `(in, out)` and bias, input layer first.
    pub fn layers(&self) -> &[(Var, Var)] {
        &self.layers
    }

    /// The hidden layers' activation.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.layers.last().map(|(w, _)| w.dims()[1]).unwrap_or(0)
    }

    /// Forward pass of a `(batch, in)` tensor. It builds no autograd
    /// graph: training differentiates through [`Mlp::forward_tape`] and
    /// [`Mlp::backward`].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.detach();
        for i in 0..self.layers.len() {
            h = self.layer(i, &h)?;
        }
        Ok(h)
    }

    /// The forward pass with every layer's input kept for [`Mlp::backward`];
    /// the output is an autograd leaf, so a loss built on
    /// [`Tape::output`] back-propagates to it and stops there.
    pub fn forward_tape(&self, x: &Tensor) -> Result<Tape> {
        let mut inputs = vec![x.detach()];
        for i in 0..self.layers.len() {
            let h = self.layer(i, &inputs[i])?;
            inputs.push(h);
        }
        let out = inputs.pop().unwrap_or_else(|| x.detach());
        Ok(Tape {
            output: Var::from_tensor(&out)?,
            inputs,
        })
    }

    /// Takes the gradient at `tape`'s output out of `grads` (where the
    /// backward pass of a loss built on [`Tape::output`] left it) through
    /// the layers, adding the gradients of the weights to `grads`; those
    /// already there for the same weights (another pass of the same
    /// network) are summed with these. Returns false, changing nothing,
    /// when the loss did not depend on the output.
    pub fn backward(&self, tape: &Tape, grads: &mut GradStore) -> Result<bool> {
        let n = self.layers.len();
        if tape.inputs.len() != n {
            return Err(TrainError::Dimension(format!(
                "a tape of {} layers for a network of {n}",
                tape.inputs.len()
            )));
        }
        let Some(grad) = grads.remove(tape.output.as_tensor()) else {
            return Ok(false);
        };
        let mut g = grad.detach().contiguous()?;
        for (i, (w, b)) in self.layers.iter().enumerate().rev() {
            if i + 1 < n {
                g = dense::act_grad(g, &tape.inputs[i + 1], self.activation)?;
            }
            let input = &tape.inputs[i];
            accumulate(grads, w, input.t()?.matmul(&g)?)?;
            accumulate(grads, b, dense::col_sums(&g)?)?;
            if i > 0 {
                g = g.matmul(&w.as_tensor().detach().t()?)?;
            }
        }
        Ok(true)
    }

    /// Layer `i` applied to `h`, outside any autograd graph.
    fn layer(&self, i: usize, h: &Tensor) -> Result<Tensor> {
        let (w, b) = &self.layers[i];
        let act = (i + 1 < self.layers.len()).then_some(self.activation);
        let z = h.matmul(&w.as_tensor().detach())?;
        dense::bias_act(z, &b.as_tensor().detach(), act)
    }
}

/// What a forward pass of an [`Mlp`] keeps for its backward pass: every
/// layer's input, and the output as an autograd leaf.
pub struct Tape {
    inputs: Vec<Tensor>,
    output: Var,
}

impl Tape {
    /// The network's output (an autograd leaf).
    pub fn output(&self) -> &Tensor {
        self.output.as_tensor()
    }
}

/// Adds `g` to the gradient of `var` in `grads` (sets it when absent).
pub fn accumulate(grads: &mut GradStore, var: &Var, g: Tensor) -> Result<()> {
    let t = var.as_tensor();
    let sum = match grads.get(t) {
        Some(old) => (old + g)?,
        None => g,
    };
    grads.insert(t, sum);
    Ok(())
}

/// A diagonal Gaussian policy: `N(mean(s), exp(log_std)^2)`.
#[derive(Clone)]
pub struct GaussianPolicy {
    /// The mean network.
    pub mean: Mlp,
    /// State-independent log standard deviation, shape `(act_dim,)`.
    pub log_std: Var,
}

impl GaussianPolicy {
    /// A policy registered under `actor.*` with initial std `init_std`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        obs_dim: usize,
        hidden: &[usize],
        act_dim: usize,
        activation: Activation,
        init_std: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Self> {
        let mean = Mlp::new(
            store, "actor", obs_dim, hidden, act_dim, activation, rng, device,
        )?;
        let ls = Tensor::full(init_std.ln() as f32, act_dim, device)?;
        let log_std = store.add("actor.log_std", ls)?;
        Ok(GaussianPolicy { mean, log_std })
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.mean.out_dim()
    }

    /// Mean actions of a batch of (normalised) observations.
    pub fn forward_mean(&self, obs: &Tensor) -> Result<Tensor> {
        self.mean.forward(obs)
    }

    /// Log-probability of `actions` `(batch, act)` under the means `mu`:
    /// `sum_i -(a_i - mu_i)^2 / (2 sigma_i^2) - log sigma_i - ln(2 pi)/2`, shape `(batch,)`.
    pub fn log_prob(&self, mu: &Tensor, actions: &Tensor) -> Result<Tensor> {
        Ok(self.log_prob_per_dim(mu, actions)?.sum(1)?)
    }

    /// Log-densities of `actions` over each group of action dimensions,
    /// shape `(batch, groups)`: the policy's dimensions are independent, so
    /// each group's is the sum over its own.
    pub fn log_prob_groups(
        &self,
        mu: &Tensor,
        actions: &Tensor,
        groups: &[Range<usize>],
    ) -> Result<Tensor> {
        let per_dim = self.log_prob_per_dim(mu, actions)?;
        let parts = groups
            .iter()
            .map(|g| per_dim.narrow(1, g.start, g.len())?.sum_keepdim(1))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Tensor::cat(&parts, 1)?)
    }

    fn log_prob_per_dim(&self, mu: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let ls = self.log_std.as_tensor();
        let inv_var = ls.affine(-2.0, 0.0)?.exp()?; // 1 / sigma^2
        let sq = (actions - mu)?
            .sqr()?
            .broadcast_mul(&inv_var)?
            .affine(-0.5, 0.0)?;
        Ok(sq.broadcast_sub(&ls.affine(1.0, HALF_LN_2PI)?)?)
    }

    /// KL(N(`other_mu`, exp(`other_log_std`)^2) || this policy at `mu`),
    /// summed over the action dimensions and averaged over the batch: a
    /// scalar, differentiable in this policy's mean and log std.
    pub fn kl_from(
        &self,
        other_mu: &Tensor,
        other_log_std: &Tensor,
        mu: &Tensor,
    ) -> Result<Tensor> {
        let ls = self.log_std.as_tensor();
        let inv_var = ls.affine(-2.0, 0.0)?.exp()?;
        let other_var = other_log_std.affine(2.0, 0.0)?.exp()?;
        let quad = (other_mu - mu)?
            .sqr()?
            .broadcast_add(&other_var)?
            .broadcast_mul(&inv_var)?
            .sum(1)?
            .mean_all()?
            .affine(0.5, 0.0)?;
        let half_dims = 0.5 * ls.dim(0)? as f64;
        let log_ratio = (ls - other_log_std)?.sum_all()?.affine(1.0, -half_dims)?;
        Ok((quad + log_ratio)?)
    }

    /// Entropy of the policy per sample (the same for every state), a scalar.
    pub fn entropy(&self) -> Result<Tensor> {
        Ok(self
            .log_std
            .as_tensor()
            .affine(1.0, 0.5 + HALF_LN_2PI)?
            .sum_all()?)
    }

    /// The current standard deviations.
    pub fn std(&self) -> Result<Vec<f32>> {
        Ok(self.log_std.as_tensor().exp()?.to_vec1()?)
    }
}

/// Added to the standard deviation before dividing (RSL-RL's empirical
/// normalisation uses the same): a dimension that never varies in the data
/// does not blow up tiny deviations at run time. The default of
/// [`ObsNorm::std_eps`], and what checkpoints without one used.
pub const STD_EPS: f64 = 1e-2;

fn default_std_eps() -> f64 {
    STD_EPS
}

/// Empirical observation normalisation: running mean and variance
/// (parallel-combined batches), applied as `(x - mean) / (std + std_eps)`
/// and clipped to ±`clip`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsNorm {
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension variance.
    pub var: Vec<f64>,
    /// Samples seen.
    pub count: f64,
    /// Whether normalisation is applied at all.
    pub enabled: bool,
    /// Clip of the normalised values (±, in standard deviations). Default
    /// 10, so one outlier cannot saturate the first layer.
    pub clip: f64,
    /// Added to each standard deviation (in the observation's own units).
    /// Default [`STD_EPS`].
    #[serde(default = "default_std_eps")]
    pub std_eps: f64,
}

impl ObsNorm {
    /// Identity statistics for `dim` values.
    pub fn new(dim: usize, enabled: bool) -> Self {
        ObsNorm {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 0.0,
            enabled,
            clip: 10.0,
            std_eps: STD_EPS,
        }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Checks the statistics of a sidecar's `obs_norm` for `dim`
    /// observation values: `mean` and `var` `dim` long and finite, `var` at
    /// least 0, `count` finite and at least 0, `clip` and `std_eps` finite
    /// and above 0 (a negative or NaN clip would make [`ObsNorm::apply`]
    /// panic). The error names the field.
    pub fn check(&self, dim: usize) -> std::result::Result<(), String> {
        for (field, v) in [("mean", &self.mean), ("var", &self.var)] {
            if v.len() != dim {
                return Err(format!(
                    "obs_norm.{field} has {} values, the observation {dim}",
                    v.len()
                ));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!(
                    "obs_norm.{field}[{i}] is {} (must be finite)",
                    v[i]
                ));
            }
        }
        if let Some(i) = self.var.iter().position(|x| *x < 0.0) {
            return Err(format!(
                "obs_norm.var[{i}] is {} (must be >= 0)",
                self.var[i]
            ));
        }
        if !(self.count.is_finite() && self.count >= 0.0) {
            return Err(format!(
                "obs_norm.count is {} (must be finite and >= 0)",
                self.count
            ));
        }
        for (field, x) in [("clip", self.clip), ("std_eps", self.std_eps)] {
            if !(x.is_finite() && x > 0.0) {
                return Err(format!("obs_norm.{field} is {x} (must be finite and > 0)"));
            }
        }
        Ok(())
    }

    /// Folds a batch of rows (row-major, `dim` wide) into the statistics.
    pub fn update(&mut self, rows: &[f32]) {
        let d = self.dim();
        if d == 0 || rows.is_empty() || !self.enabled {
            return;
        }
        let n = (rows.len() / d) as f64;
        let mut bm = vec![0f64; d];
        for r in rows.chunks_exact(d) {
            for (m, x) in bm.iter_mut().zip(r) {
                *m += f64::from(*x);
            }
        }
        bm.iter_mut().for_each(|m| *m /= n);
        let mut bv = vec![0f64; d];
        for r in rows.chunks_exact(d) {
            for ((v, x), m) in bv.iter_mut().zip(r).zip(&bm) {
                let e = f64::from(*x) - m;
                *v += e * e;
            }
        }
        bv.iter_mut().for_each(|v| *v /= n);
        let tot = self.count + n;
        for i in 0..d {
            let delta = bm[i] - self.mean[i];
            let m2 = self.var[i] * self.count + bv[i] * n + delta * delta * self.count * n / tot;
            self.mean[i] += delta * n / tot;
            self.var[i] = m2 / tot;
        }
        self.count = tot;
    }

    /// Normalises rows in place.
    pub fn apply(&self, rows: &mut [f32]) {
        let d = self.dim();
        if !self.enabled || d == 0 {
            return;
        }
        for r in rows.chunks_exact_mut(d) {
            for ((x, m), v) in r.iter_mut().zip(&self.mean).zip(&self.var) {
                let z = (f64::from(*x) - m) / (v.sqrt() + self.std_eps);
                *x = z.clamp(-self.clip, self.clip) as f32;
            }
        }
    }
}

/// A seeded random generator for initialisation and sampling.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Samples standard normal values (Box-Muller).
pub fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let u1: f64 = rng.random::<f64>().max(1e-12);
        let u2: f64 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * u2;
        out.push((r * th.cos()) as f32);
        out.push((r * th.sin()) as f32);
    }
    out.truncate(n);
    out
}

/// A `(rows, cols)` tensor from row-major values.
pub fn matrix(data: Vec<f32>, cols: usize, device: &Device) -> Result<Tensor> {
    if cols == 0 || !data.len().is_multiple_of(cols) {
        return Err(TrainError::Dimension(format!(
            "{} values do not form rows of {cols}",
            data.len()
        )));
    }
    let rows = data.len() / cols;
    Ok(Tensor::from_vec(data, (rows, cols), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The layers in candle's differentiable tensor ops: the reference the
    /// analytic backward pass is checked against.
    fn autograd_forward(mlp: &Mlp, x: &Tensor) -> Tensor {
        let mut h = x.clone();
        for (i, (w, b)) in mlp.layers.iter().enumerate() {
            h = h
                .matmul(w.as_tensor())
                .unwrap()
                .broadcast_add(b.as_tensor())
                .unwrap();
            if i + 1 < mlp.layers.len() {
                h = match mlp.activation {
                    Activation::Relu => h.relu().unwrap(),
                    Activation::Elu => h.elu(1.0).unwrap(),
                    Activation::Tanh => h.tanh().unwrap(),
                };
            }
        }
        h
    }

    #[test]
    fn the_analytic_backward_pass_equals_autograd() {
        let dev = Device::Cpu;
        for act in [Activation::Relu, Activation::Elu, Activation::Tanh] {
            let mut store = ParamStore::new();
            let mut r = rng(7);
            let mlp = Mlp::new(&mut store, "m", 5, &[16, 8], 3, act, &mut r, &dev).unwrap();
            let x = matrix(randn(&mut r, 11 * 5), 5, &dev).unwrap();
            let upstream = matrix(randn(&mut r, 11 * 3), 3, &dev).unwrap();

            let reference = autograd_forward(&mlp, &x);
            let want = (&reference * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();

            let tape = mlp.forward_tape(&x).unwrap();
            let out: Vec<f32> = tape.output().flatten_all().unwrap().to_vec1().unwrap();
            let ref_out: Vec<f32> = reference.flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(out, ref_out, "{act:?}: forward passes differ");
            // The gradient at the output, where a loss's backward pass leaves it.
            let backward = |grads: &mut GradStore| {
                grads.insert(tape.output(), upstream.clone());
                assert!(mlp.backward(&tape, grads).unwrap());
                assert!(
                    grads.get(tape.output()).is_none(),
                    "the output's gradient is taken"
                );
            };
            let mut got = GradStore::default();
            backward(&mut got);
            // A second pass of the same network adds to the first.
            let mut twice = GradStore::default();
            backward(&mut twice);
            backward(&mut twice);
            for (name, var) in store.entries() {
                let t = var.as_tensor();
                let flat = |g: &GradStore| -> Vec<f32> {
                    g.get(t).unwrap().flatten_all().unwrap().to_vec1().unwrap()
                };
                let (w, g, g2) = (flat(&want), flat(&got), flat(&twice));
                for ((a, b), c) in w.iter().zip(&g).zip(&g2) {
                    assert!(
                        (a - b).abs() <= 1e-5 * a.abs().max(1.0),
                        "{act:?} {name}: {a} vs {b}"
                    );
                    assert!(
                        (2.0 * b - c).abs() <= 1e-5 * c.abs().max(1.0),
                        "{act:?} {name}: sum"
                    );
                }
            }
        }
    }

    #[test]
    fn log_prob_matches_the_closed_form() {
        let dev = Device::Cpu;
        let mut store = ParamStore::new();
        let mut r = rng(1);
        let pol = GaussianPolicy::new(&mut store, 3, &[4], 2, Activation::Relu, 0.5, &mut r, &dev)
            .unwrap();
        let mu = Tensor::from_vec(vec![0.1f32, -0.2, 0.3, 0.0], (2, 2), &dev).unwrap();
        let a = Tensor::from_vec(vec![0.4f32, -0.2, -0.7, 1.0], (2, 2), &dev).unwrap();
        let lp: Vec<f32> = pol.log_prob(&mu, &a).unwrap().to_vec1().unwrap();
        let s: f64 = 0.5;
        let closed = |x: f64, m: f64| {
            -(x - m).powi(2) / (2.0 * s * s) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
        };
        let e0 = closed(0.4, 0.1) + closed(-0.2, -0.2);
        let e1 = closed(-0.7, 0.3) + closed(1.0, 0.0);
        assert!((f64::from(lp[0]) - e0).abs() < 1e-5, "{} vs {e0}", lp[0]);
        assert!((f64::from(lp[1]) - e1).abs() < 1e-5, "{} vs {e1}", lp[1]);
        let h = f64::from(pol.entropy().unwrap().to_scalar::<f32>().unwrap());
        let eh = 2.0 * (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + s.ln());
        assert!((h - eh).abs() < 1e-5);
    }

    #[test]
    #[allow(clippy::single_range_in_vec_init)] // a one-range group is the point
    fn group_log_probs_are_the_sums_over_their_dimensions() {
        let dev = Device::Cpu;
        let mut store = ParamStore::new();
        let pol = GaussianPolicy::new(
            &mut store,
            2,
            &[4],
            3,
            Activation::Relu,
            0.7,
            &mut rng(2),
            &dev,
        )
        .unwrap();
        let mu = Tensor::from_vec(vec![0.1f32, -0.2, 0.3, 0.0, 0.5, -0.4], (2, 3), &dev).unwrap();
        let a = Tensor::from_vec(vec![0.4f32, -0.2, -0.7, 1.0, 0.2, 0.1], (2, 3), &dev).unwrap();
        let g: Vec<Vec<f32>> = pol
            .log_prob_groups(&mu, &a, &[0..1, 1..3])
            .unwrap()
            .to_vec2()
            .unwrap();
        let whole: Vec<f32> = pol.log_prob(&mu, &a).unwrap().to_vec1().unwrap();
        let first: Vec<f32> = pol
            .log_prob_groups(&mu, &a, &[0..1])
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let s: f64 = 0.7;
        let closed = |x: f64, m: f64| {
            -(x - m).powi(2) / (2.0 * s * s) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
        };
        for (row, (x, m)) in [(0.4, 0.1), (1.0, 0.0)].into_iter().enumerate() {
            assert!((f64::from(g[row][0]) - closed(x, m)).abs() < 1e-5, "{g:?}");
            assert!((g[row][0] - first[row]).abs() < 1e-6);
            assert!(
                (g[row][0] + g[row][1] - whole[row]).abs() < 1e-5,
                "{g:?} vs {whole:?}"
            );
        }
    }

    #[test]
    fn kl_from_matches_the_closed_form() {
        let dev = Device::Cpu;
        let mut store = ParamStore::new();
        let mut r = rng(1);
        let pol = GaussianPolicy::new(&mut store, 3, &[4], 2, Activation::Relu, 0.5, &mut r, &dev)
            .unwrap();
        let mu = Tensor::from_vec(vec![0.1f32, -0.2, 0.3, 0.0], (2, 2), &dev).unwrap();
        let other = Tensor::from_vec(vec![0.4f32, -0.2, -0.7, 1.0], (2, 2), &dev).unwrap();
        let other_ls = Tensor::from_vec(vec![0.2f32.ln(), 1.5f32.ln()], 2, &dev).unwrap();
        let kl = |o: &Tensor, ols: &Tensor| -> f64 {
            f64::from(
                pol.kl_from(o, ols, &mu)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap(),
            )
        };
        // KL(N(a, p^2) || N(m, q^2)) = ln(q / p) + (p^2 + (a - m)^2) / (2 q^2) - 1/2.
        let q = 0.5f64;
        let one =
            |a: f64, m: f64, p: f64| (q / p).ln() + (p * p + (a - m).powi(2)) / (2.0 * q * q) - 0.5;
        let expect = 0.5
            * (one(0.4, 0.1, 0.2)
                + one(-0.2, -0.2, 1.5)
                + one(-0.7, 0.3, 0.2)
                + one(1.0, 0.0, 1.5));
        assert!(
            (kl(&other, &other_ls) - expect).abs() < 1e-5,
            "{} vs {expect}",
            kl(&other, &other_ls)
        );
        let own_ls = pol.log_std.as_tensor().clone();
        assert!(
            kl(&mu, &own_ls).abs() < 1e-6,
            "a policy is at KL 0 from itself"
        );
    }

    #[test]
    fn obs_norm_matches_batch_statistics() {
        let mut n = ObsNorm::new(2, true);
        n.update(&[1.0, 10.0, 3.0, 10.0]);
        n.update(&[5.0, 40.0]);
        assert!((n.mean[0] - 3.0).abs() < 1e-9);
        assert!((n.mean[1] - 20.0).abs() < 1e-9);
        assert!((n.var[0] - 8.0 / 3.0).abs() < 1e-9);
        let mut x = vec![3.0, 20.0];
        n.apply(&mut x);
        assert!(x[0].abs() < 1e-6 && x[1].abs() < 1e-6);
        assert_eq!(n.check(2), Ok(()));
        assert!(n
            .check(3)
            .unwrap_err()
            .contains("obs_norm.mean has 2 values"));
        for (field, bad) in [
            (
                "obs_norm.clip",
                ObsNorm {
                    clip: -1.0,
                    ..n.clone()
                },
            ),
            (
                "obs_norm.clip",
                ObsNorm {
                    clip: f64::NAN,
                    ..n.clone()
                },
            ),
            (
                "obs_norm.std_eps",
                ObsNorm {
                    std_eps: 0.0,
                    ..n.clone()
                },
            ),
            (
                "obs_norm.var[1]",
                ObsNorm {
                    var: vec![1.0, -1.0],
                    ..n.clone()
                },
            ),
            (
                "obs_norm.mean[0]",
                ObsNorm {
                    mean: vec![f64::NAN, 0.0],
                    ..n.clone()
                },
            ),
            (
                "obs_norm.count",
                ObsNorm {
                    count: -1.0,
                    ..n.clone()
                },
            ),
        ] {
            let e = bad.check(2).unwrap_err();
            assert!(e.starts_with(field), "{field}: {e}");
        }
    }
}
