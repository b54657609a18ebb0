//! AdamW (Adam with decoupled weight decay) with global gradient-norm
//! clipping and moments that checkpoints save. On the CPU a parameter's
//! update is three fused passes over its storage, in place (the moments,
//! then the weights); elsewhere it is the same arithmetic in tensor ops.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{
    backprop::GradStore, CpuStorage, DType, InplaceOp2, InplaceOp3, Layout, Storage, Tensor, Var,
};
use rayon::prelude::*;

use super::error::{Result, TrainError};
use super::nn::{f32s, f32s_mut};

/// Adam with decoupled weight decay (AdamW; plain Adam at decay 0) whose
/// state can be saved, with global gradient-norm clipping.
pub struct AdamW {
    vars: Vec<Var>,
    m: Vec<Var>,
    v: Vec<Var>,
    /// Learning rate.
    pub lr: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Steps taken.
    pub t: u64,
}

/// The scalars of one update, shared by both code paths.
#[derive(Debug, Clone, Copy)]
struct StepScalars {
    /// Gradient scale from clipping (1 when not clipped).
    coef: f64,
    beta1: f64,
    beta2: f64,
    /// Bias corrections `1 - beta^t`.
    bc1: f64,
    bc2: f64,
    eps: f64,
    lr: f64,
    weight_decay: f64,
}

impl AdamW {
    /// An optimiser of `vars` with PyTorch's betas and epsilon.
    pub fn new(vars: Vec<Var>, lr: f64, weight_decay: f64) -> Result<Self> {
        let mut m = Vec::new();
        let mut v = Vec::new();
        for var in &vars {
            m.push(Var::zeros(var.shape(), DType::F32, var.device())?);
            v.push(Var::zeros(var.shape(), DType::F32, var.device())?);
        }
        Ok(AdamW {
            vars,
            m,
            v,
            lr,
            weight_decay,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
        })
    }

    /// The global L2 norm of the gradients of the optimised parameters.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut total = 0f64;
        for var in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                total += sum_of_squares(g)?;
            }
        }
        Ok(total.sqrt())
    }

    /// One step. With `max_grad_norm > 0` the gradients are first scaled by
    /// `min(1, max_grad_norm / (norm + 1e-6))` (PyTorch's `clip_grad_norm_`).
    /// Returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, max_grad_norm: f64) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        if !norm.is_finite() {
            return Err(TrainError::Diverged(format!("gradient norm is {norm}")));
        }
        let coef = if max_grad_norm > 0.0 {
            (max_grad_norm / (norm + 1e-6)).min(1.0)
        } else {
            1.0
        };
        self.t += 1;
        let t = self.t as i32;
        let s = StepScalars {
            coef,
            beta1: self.beta1,
            beta2: self.beta2,
            bc1: 1.0 - self.beta1.powi(t),
            bc2: 1.0 - self.beta2.powi(t),
            eps: self.eps,
            lr: self.lr,
            weight_decay: self.weight_decay,
        };
        for ((var, m), v) in self.vars.iter().zip(&self.m).zip(&self.v) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            if var.device().is_cpu() {
                fused_update(var, m, v, g, s)?;
            } else {
                tensor_update(var, m, v, g, s)?;
            }
        }
        Ok(norm)
    }

    /// Moments by parameter index, for checkpoints.
    pub fn state_map(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.insert(format!("m.{i}"), m.as_detached_tensor());
            out.insert(format!("v.{i}"), v.as_detached_tensor());
        }
        out
    }

    /// Restores moments written by [`AdamW::state_map`].
    pub fn load_state(&mut self, map: &HashMap<String, Tensor>, t: u64, path: &Path) -> Result<()> {
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            for (key, var) in [(format!("m.{i}"), m), (format!("v.{i}"), v)] {
                let src = map.get(&key).ok_or_else(|| TrainError::Checkpoint {
                    path: path.to_path_buf(),
                    detail: format!("optimiser state lacks {key}"),
                })?;
                if src.dims() != var.dims() {
                    return Err(TrainError::Checkpoint {
                        path: path.to_path_buf(),
                        detail: format!("optimiser state {key} has the wrong shape"),
                    });
                }
                var.set(&src.to_device(var.device())?)?;
            }
        }
        self.t = t;
        Ok(())
    }
}

/// The update in tensor ops (any device): new tensors for the moments and
/// the weights, copied into the variables.
fn tensor_update(var: &Var, m: &Var, v: &Var, g: &Tensor, s: StepScalars) -> Result<()> {
    let g = if s.coef < 1.0 {
        g.affine(s.coef, 0.0)?
    } else {
        g.clone()
    };
    let nm = ((m.as_tensor() * s.beta1)? + (&g * (1.0 - s.beta1))?)?;
    let nv = ((v.as_tensor() * s.beta2)? + (g.sqr()? * (1.0 - s.beta2))?)?;
    let denom = (nv.affine(1.0 / s.bc2, 0.0)?.sqrt()? + s.eps)?;
    let upd = (nm.affine(1.0 / s.bc1, 0.0)? / denom)?;
    let decayed = var.as_tensor().affine(1.0 - s.lr * s.weight_decay, 0.0)?;
    var.set(&(decayed - upd.affine(s.lr, 0.0)?)?)?;
    m.set(&nm)?;
    v.set(&nv)?;
    Ok(())
}

/// The same update on the CPU, in place: one pass per moment, one for the
/// weights, and no allocation.
fn fused_update(var: &Var, m: &Var, v: &Var, g: &Tensor, s: StepScalars) -> Result<()> {
    let g = g.contiguous()?;
    for (moment, decay, square) in [(m, s.beta1, false), (v, s.beta2, true)] {
        moment.as_tensor().inplace_op2(
            &g,
            &Moment {
                decay: decay as f32,
                scale: s.coef as f32,
                square,
            },
        )?;
    }
    var.as_tensor().inplace_op3(
        m.as_tensor(),
        v.as_tensor(),
        &WeightUpdate {
            decay: (1.0 - s.lr * s.weight_decay) as f32,
            lr_bc1: (s.lr / s.bc1) as f32,
            inv_bc2: (1.0 / s.bc2) as f32,
            eps: s.eps as f32,
        },
    )?;
    Ok(())
}

/// `moment = decay * moment + (1 - decay) * x`, with `x` the scaled gradient
/// or its square.
struct Moment {
    decay: f32,
    scale: f32,
    square: bool,
}

/// `w = decay * w - lr / bc1 * m / (sqrt(v / bc2) + eps)`.
struct WeightUpdate {
    decay: f32,
    lr_bc1: f32,
    inv_bc2: f32,
    eps: f32,
}

/// Elements per block of the parallel element-wise passes.
const BLOCK: usize = 1 << 14;

/// The sum of the squares of a tensor's values. On the CPU the blocks are
/// summed on the thread pool and their sums added in order, so the result
/// does not depend on the number of threads.
fn sum_of_squares(g: &Tensor) -> Result<f64> {
    let (storage, layout) = g.storage_and_layout();
    if let Storage::Cpu(cpu) = &*storage {
        if let Ok(values) = f32s(cpu, layout) {
            let blocks: Vec<f64> = values
                .par_chunks(BLOCK)
                .map(|c| {
                    let mut lanes = [0f32; 16];
                    let mut rows = c.chunks_exact(16);
                    for row in &mut rows {
                        for (acc, &x) in lanes.iter_mut().zip(row) {
                            *acc += x * x;
                        }
                    }
                    let tail: f32 = rows.remainder().iter().map(|x| x * x).sum();
                    f64::from(lanes.iter().sum::<f32>() + tail)
                })
                .collect();
            return Ok(blocks.iter().sum());
        }
    }
    Ok(f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?))
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "adamw-moment"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        g: &CpuStorage,
        g_l: &Layout,
    ) -> candle_core::Result<()> {
        let (d, g) = (f32s_mut(dst, dst_l)?, f32s(g, g_l)?);
        let keep = 1.0 - self.decay;
        d.par_chunks_mut(BLOCK)
            .zip(g.par_chunks(BLOCK))
            .for_each(|(d, g)| {
                for (d, &g) in d.iter_mut().zip(g) {
                    let g = g * self.scale;
                    let x = if self.square { g * g } else { g };
                    *d = self.decay * *d + keep * x;
                }
            });
        Ok(())
    }
}

impl InplaceOp3 for WeightUpdate {
    fn name(&self) -> &'static str {
        "adamw-weights"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        m: &CpuStorage,
        m_l: &Layout,
        v: &CpuStorage,
        v_l: &Layout,
    ) -> candle_core::Result<()> {
        let (w, m, v) = (f32s_mut(dst, dst_l)?, f32s(m, m_l)?, f32s(v, v_l)?);
        w.par_chunks_mut(BLOCK)
            .zip(m.par_chunks(BLOCK).zip(v.par_chunks(BLOCK)))
            .for_each(|(w, (m, v))| {
                for ((w, &m), &v) in w.iter_mut().zip(m).zip(v) {
                    *w = self.decay * *w - self.lr_bc1 * m / ((v * self.inv_bc2).sqrt() + self.eps);
                }
            });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::nn::ParamStore;
    use candle_core::Device;

    #[test]
    fn grad_clipping_bounds_the_step() {
        let dev = Device::Cpu;
        let mut store = ParamStore::new();
        let w = store
            .add("w", Tensor::new(&[3.0f32, 4.0], &dev).unwrap())
            .unwrap();
        let loss = w.as_tensor().sum_all().unwrap().affine(100.0, 0.0).unwrap();
        let grads = loss.backward().unwrap();
        let opt = AdamW::new(store.vars(), 0.1, 0.0).unwrap();
        let n = opt.grad_norm(&grads).unwrap();
        assert!((n - 100.0 * 2f64.sqrt()).abs() < 1e-3, "{n}");
    }

    /// Three steps of the fused CPU update against AdamW written out in f64,
    /// and against the tensor-op path on the same gradients.
    #[test]
    fn fused_steps_match_adamw_written_out_and_the_tensor_path() {
        let dev = Device::Cpu;
        let w0 = [0.5f64, -1.5, 2.0];
        let target = [1.0f64, 0.0, -1.0];
        let (lr, wd) = (0.05, 0.1);
        let make = || {
            let mut store = ParamStore::new();
            let w = store
                .add("w", Tensor::new(&[0.5f32, -1.5, 2.0], &dev).unwrap())
                .unwrap();
            (w, AdamW::new(store.vars(), lr, wd).unwrap())
        };
        let (wf, mut fused) = make();
        let (wt, tensor) = make();
        let t_target = Tensor::new(&[1.0f32, 0.0, -1.0], &dev).unwrap();
        let (mut w, mut m, mut v) = (w0, [0.0f64; 3], [0.0f64; 3]);
        for t in 1..=3 {
            // loss = sum((w - target)^2) * 2: gradient 4 (w - target); the
            // clip at 1.0 scales it.
            let loss = |w: &Var| {
                (w.as_tensor() - &t_target)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .affine(2.0, 0.0)
                    .unwrap()
            };
            let gf = loss(&wf).backward().unwrap();
            fused.step(&gf, 1.0).unwrap();
            let gt = loss(&wt).backward().unwrap();
            let g = gt.get(wt.as_tensor()).unwrap();
            let norm = tensor.grad_norm(&gt).unwrap();
            let coef = (1.0 / (norm + 1e-6)).min(1.0);
            let bc = |b: f64| 1.0 - b.powi(t);
            let s = StepScalars {
                coef,
                beta1: 0.9,
                beta2: 0.999,
                bc1: bc(0.9),
                bc2: bc(0.999),
                eps: 1e-8,
                lr,
                weight_decay: wd,
            };
            tensor_update(&wt, &tensor.m[0], &tensor.v[0], g, s).unwrap();
            let gn: f64 = (0..3)
                .map(|i| (4.0 * (w[i] - target[i])).powi(2))
                .sum::<f64>()
                .sqrt();
            let c = (1.0 / (gn + 1e-6)).min(1.0);
            for i in 0..3 {
                let g = 4.0 * (w[i] - target[i]) * c;
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                let upd = (m[i] / bc(0.9)) / ((v[i] / bc(0.999)).sqrt() + 1e-8);
                w[i] = w[i] * (1.0 - lr * wd) - lr * upd;
            }
        }
        let got: Vec<f32> = wf.as_tensor().to_vec1().unwrap();
        let via_tensors: Vec<f32> = wt.as_tensor().to_vec1().unwrap();
        for i in 0..3 {
            assert!((f64::from(got[i]) - w[i]).abs() < 1e-5, "{got:?} vs {w:?}");
            assert!(
                (got[i] - via_tensors[i]).abs() < 1e-5,
                "{got:?} vs {via_tensors:?}"
            );
        }
        assert!((w[0] - w0[0]).abs() > 0.1, "the steps moved the weights");
    }
}
