//! The hidden-layer [`Activation`]s and the element-wise kernels of a dense
//! layer's forward and backward passes: the bias and activation applied to
//! a product in place, the activation's
//! derivative (from the layer's output) multiplied into a gradient in place,
//! and the column sums that give the bias gradient. On the CPU each is one
//! pass over the data without allocating; on other devices the same
//! arithmetic runs as tensor ops.

use candle_core::{CpuStorage, CustomOp1, InplaceOp2, Layout, Shape, Tensor};
use serde::{Deserialize, Serialize};

use crate::train::error::Result;

/// Hidden-layer activation of an MLP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// max(0, x).
    Relu,
    /// Exponential linear unit with alpha 1.
    Elu,
    /// Hyperbolic tangent.
    Tanh,
}

/// `z = act(z + b)` row by row, in place; `z` is `(rows, out)` and owned by
/// the caller, `b` is `(out,)`.
pub fn bias_act(z: Tensor, b: &Tensor, act: Option<Activation>) -> Result<Tensor> {
    if z.device().is_cpu() && z.is_contiguous() {
        z.inplace_op2(&b.contiguous()?, &BiasAct(act))?;
        return Ok(z);
    }
    bias_act_ops(&z, b, act)
}

/// [`bias_act`] in tensor ops (any device).
fn bias_act_ops(z: &Tensor, b: &Tensor, act: Option<Activation>) -> Result<Tensor> {
    let z = z.broadcast_add(b)?;
    Ok(match act {
        None => z,
        Some(Activation::Relu) => z.relu()?,
        Some(Activation::Elu) => z.elu(1.0)?,
        Some(Activation::Tanh) => z.tanh()?,
    })
}

/// `g * act'(z)`, with the derivative written in terms of the layer's
/// output `h = act(z)`; in place on `g` (owned by the caller) on the CPU.
pub fn act_grad(g: Tensor, h: &Tensor, act: Activation) -> Result<Tensor> {
    if g.device().is_cpu() && g.is_contiguous() {
        g.inplace_op2(&h.contiguous()?, &ActGrad(act))?;
        return Ok(g);
    }
    act_grad_ops(&g, h, act)
}

/// [`act_grad`] in tensor ops (any device).
fn act_grad_ops(g: &Tensor, h: &Tensor, act: Activation) -> Result<Tensor> {
    let d = match act {
        Activation::Relu => h.gt(0.0)?.to_dtype(h.dtype())?,
        Activation::Elu => {
            let pos = h.gt(0.0)?;
            pos.where_cond(&h.ones_like()?, &(h + 1.0)?)?
        }
        Activation::Tanh => h.sqr()?.affine(-1.0, 1.0)?,
    };
    Ok((g * d)?)
}

/// The sums of the columns of a `(rows, out)` matrix, shape `(out,)`.
pub fn col_sums(g: &Tensor) -> Result<Tensor> {
    if g.device().is_cpu() {
        return Ok(g.contiguous()?.apply_op1_no_bwd(&ColSums)?);
    }
    col_sums_ops(g)
}

/// [`col_sums`] in tensor ops (any device).
fn col_sums_ops(g: &Tensor) -> Result<Tensor> {
    Ok(g.sum(0)?)
}

/// The activation of one element, as candle's unary ops compute it.
fn activate(x: f32, act: Activation) -> f32 {
    match act {
        Activation::Relu => x.max(0.0),
        Activation::Elu => {
            if x.is_sign_positive() {
                x
            } else {
                x.exp() - 1.0
            }
        }
        Activation::Tanh => x.tanh(),
    }
}

/// The activation's derivative at the input whose output is `h`
/// (ReLU: 0 where the output is 0, as PyTorch takes it).
fn derivative(h: f32, act: Activation) -> f32 {
    match act {
        Activation::Relu => {
            if h > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Activation::Elu => {
            if h > 0.0 {
                1.0
            } else {
                h + 1.0
            }
        }
        Activation::Tanh => 1.0 - h * h,
    }
}

/// The contiguous f32 values of a CPU storage.
pub(crate) fn f32s<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(d), Some((a, b))) => Ok(&d[a..b]),
        _ => candle_core::bail!("expected a contiguous f32 tensor"),
    }
}

/// The contiguous f32 values of a CPU storage, writable.
pub(crate) fn f32s_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
) -> candle_core::Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(d), Some((a, b))) => Ok(&mut d[a..b]),
        _ => candle_core::bail!("expected a contiguous f32 tensor"),
    }
}

/// The row width of a `(rows, out)` layout whose values number a multiple of it.
fn width(l: &Layout, what: &str) -> candle_core::Result<usize> {
    match l.dims() {
        [_, w] if *w > 0 => Ok(*w),
        d => candle_core::bail!("{what} expects a (rows, columns) matrix, got {d:?}"),
    }
}

/// In-place `z = act(z + b)`.
struct BiasAct(Option<Activation>);

impl InplaceOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "dense-bias-activation"
    }

    fn cpu_fwd(
        &self,
        z: &mut CpuStorage,
        z_l: &Layout,
        b: &CpuStorage,
        b_l: &Layout,
    ) -> candle_core::Result<()> {
        let w = width(z_l, self.name())?;
        let (z, b) = (f32s_mut(z, z_l)?, f32s(b, b_l)?);
        if b.len() != w {
            candle_core::bail!("bias of {} for rows of {w}", b.len());
        }
        for row in z.chunks_exact_mut(w) {
            for (x, &b) in row.iter_mut().zip(b) {
                *x += b;
            }
            if let Some(act) = self.0 {
                for x in row.iter_mut() {
                    *x = activate(*x, act);
                }
            }
        }
        Ok(())
    }
}

/// In-place `g *= act'(h)`.
struct ActGrad(Activation);

impl InplaceOp2 for ActGrad {
    fn name(&self) -> &'static str {
        "dense-activation-gradient"
    }

    fn cpu_fwd(
        &self,
        g: &mut CpuStorage,
        g_l: &Layout,
        h: &CpuStorage,
        h_l: &Layout,
    ) -> candle_core::Result<()> {
        let (g, h) = (f32s_mut(g, g_l)?, f32s(h, h_l)?);
        if g.len() != h.len() {
            candle_core::bail!("gradient of {} for an output of {}", g.len(), h.len());
        }
        for (g, &h) in g.iter_mut().zip(h) {
            *g *= derivative(h, self.0);
        }
        Ok(())
    }
}

/// Column sums of a matrix.
struct ColSums;

impl CustomOp1 for ColSums {
    fn name(&self) -> &'static str {
        "dense-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let w = width(l, self.name())?;
        let mut out = vec![0f32; w];
        for row in f32s(s, l)?.chunks_exact(w) {
            for (o, &x) in out.iter_mut().zip(row) {
                *o += x;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(w)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn m(v: &[f32], cols: usize) -> Tensor {
        Tensor::from_vec(v.to_vec(), (v.len() / cols, cols), &Device::Cpu).unwrap()
    }

    fn values(t: Result<Tensor>) -> Vec<f32> {
        t.unwrap().flatten_all().unwrap().to_vec1().unwrap()
    }

    /// The CPU kernels against the tensor-op versions other devices run.
    #[test]
    fn kernels_match_their_tensor_op_versions() {
        let z = [-1.5f32, -0.2, 0.0, 0.3, 2.0, -3.0];
        let b = Tensor::new(&[0.1f32, -0.4, 0.25], &Device::Cpu).unwrap();
        for act in [
            None,
            Some(Activation::Relu),
            Some(Activation::Elu),
            Some(Activation::Tanh),
        ] {
            let want = values(bias_act_ops(&m(&z, 3), &b, act));
            assert_eq!(values(bias_act(m(&z, 3), &b, act)), want, "{act:?}");
        }
        let g = m(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3);
        assert_eq!(values(col_sums(&g)), vec![5.0, 7.0, 9.0]);
        assert_eq!(values(col_sums_ops(&g)), vec![5.0, 7.0, 9.0]);
        // Derivatives at outputs 0.5 (input > 0) and -0.5 / 0 (input <= 0).
        let h = m(&[0.5, -0.5, 0.0], 3);
        for (act, want) in [
            (Activation::Relu, [1.0, 0.0, 0.0]),
            (Activation::Elu, [1.0, 0.5, 1.0]),
            (Activation::Tanh, [0.75, 0.75, 1.0]),
        ] {
            let ones = || m(&[1.0, 1.0, 1.0], 3);
            assert_eq!(values(act_grad(ones(), &h, act)), want, "{act:?}");
            assert_eq!(
                values(act_grad_ops(&ones(), &h, act)),
                want,
                "{act:?} (ops)"
            );
        }
    }
}
