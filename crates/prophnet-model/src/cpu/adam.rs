//! The Adam update: the one function the optimizer calls, and the fused kernel —
//! moments and update in one pass over a parameter.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, Var};
use rayon::prelude::*;

use super::{contiguous_f32, count_fast_kernel_call, runs, with_simd, Kernel};

/// One Adam step's settings: β₁, β₂, ε, the learning rate, the gradient scale (for
/// clipping) and the bias corrections 1 − βᵗ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamHyper {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub lr: f64,
    pub grad_scale: f64,
    pub correction1: f64,
    pub correction2: f64,
}

/// Updates `var` from `grad` and its moments `first`, `second`; returns the new
/// moments. The fused kernel ([`adam_step`]) where the training kernels run, the
/// composed candle ops otherwise.
pub fn adam_update(
    var: &Var,
    grad: &Tensor,
    first: &Tensor,
    second: &Tensor,
    hyper: AdamHyper,
) -> Result<(Tensor, Tensor)> {
    if runs(Kernel::Training, grad) {
        let step = AdamStep {
            beta1: hyper.beta1 as f32,
            beta2: hyper.beta2 as f32,
            eps: hyper.eps as f32,
            lr: hyper.lr as f32,
            grad_scale: hyper.grad_scale as f32,
            correction1: hyper.correction1 as f32,
            correction2: hyper.correction2 as f32,
        };
        let (update, m, v) = adam_step(grad, first, second, step)?;
        var.set(&var.as_tensor().sub(&update)?)?;
        return Ok((m, v));
    }
    let grad = (grad * hyper.grad_scale)?;
    let m = ((first * hyper.beta1)? + (&grad * (1.0 - hyper.beta1))?)?;
    let v = ((second * hyper.beta2)? + (grad.sqr()? * (1.0 - hyper.beta2))?)?;
    let update = ((&m / hyper.correction1)? / ((&v / hyper.correction2)?.sqrt()? + hyper.eps)?)?;
    var.set(&var.as_tensor().sub(&(update * hyper.lr)?)?)?;
    Ok((m, v))
}

/// One Adam step's scalars: β₁, β₂, ε, the learning rate, the gradient scale (for
/// clipping) and the bias corrections 1 − βᵗ.
#[derive(Debug, Clone, Copy)]
pub struct AdamStep {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub lr: f32,
    pub grad_scale: f32,
    pub correction1: f32,
    pub correction2: f32,
}

impl CustomOp3 for AdamStep {
    fn name(&self) -> &'static str {
        "train-adam"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        ms: &CpuStorage,
        ml: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let grad = contiguous_f32(gs, gl, "adam gradient")?;
        let first = contiguous_f32(ms, ml, "adam first moment")?;
        let second = contiguous_f32(vs, vl, "adam second moment")?;
        let len = grad.len();
        if first.len() != len || second.len() != len {
            candle_core::bail!(
                "adam: gradient, moments of {len}, {}, {} values",
                first.len(),
                second.len()
            );
        }
        let step = *self;
        let mut out = vec![0f32; 3 * len];
        let (update, moments) = out.split_at_mut(len);
        let (new_first, new_second) = moments.split_at_mut(len);
        const CHUNK: usize = 1 << 14;
        update
            .par_chunks_mut(CHUNK)
            .zip(new_first.par_chunks_mut(CHUNK))
            .zip(new_second.par_chunks_mut(CHUNK))
            .zip(grad.par_chunks(CHUNK))
            .zip(first.par_chunks(CHUNK).zip(second.par_chunks(CHUNK)))
            .for_each(|((((update, m_new), v_new), grad), (m, v))| {
                with_simd(
                    #[inline(always)]
                    || {
                        for i in 0..grad.len() {
                            let g = grad[i] * step.grad_scale;
                            let m = step.beta1 * m[i] + (1.0 - step.beta1) * g;
                            let v = step.beta2 * v[i] + (1.0 - step.beta2) * g * g;
                            m_new[i] = m;
                            v_new[i] = v;
                            update[i] = step.lr * (m / step.correction1)
                                / ((v / step.correction2).sqrt() + step.eps);
                        }
                    },
                )
            });
        Ok((CpuStorage::F32(out), Shape::from(3 * len)))
    }
}

/// Adam's moments and update in one pass over a parameter: `grad`, `first`,
/// `second` (same shape) → (lr·m̂/(√v̂ + ε), m′, v′), each of that shape. The caller
/// subtracts the update from the parameter.
pub fn adam_step(
    grad: &Tensor,
    first: &Tensor,
    second: &Tensor,
    step: AdamStep,
) -> Result<(Tensor, Tensor, Tensor)> {
    let shape = grad.shape().clone();
    let len = shape.elem_count();
    let packed =
        grad.contiguous()?
            .apply_op3_no_bwd(&first.contiguous()?, &second.contiguous()?, &step)?;
    Ok((
        packed.narrow(0, 0, len)?.reshape(&shape)?,
        packed.narrow(0, len, len)?.reshape(&shape)?,
        packed.narrow(0, 2 * len, len)?.reshape(&shape)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::Device;

    #[test]
    fn adam_step_matches_the_composed_update() {
        if skip_without_fma("adam_step_matches_the_composed_update") {
            return;
        }
        let device = Device::Cpu;
        let shape = (37, 1000);
        let grad = Tensor::randn(0f32, 1.0, shape, &device).unwrap();
        let first = Tensor::randn(0f32, 0.1, shape, &device).unwrap();
        let second = Tensor::rand(0f32, 0.01, shape, &device).unwrap();
        let (beta1, beta2, eps, lr, scale, t) = (0.9f64, 0.999f64, 1e-8f64, 1e-3f64, 0.5f64, 7);
        let (c1, c2) = (1.0 - beta1.powi(t), 1.0 - beta2.powi(t));
        let step = AdamStep {
            beta1: beta1 as f32,
            beta2: beta2 as f32,
            eps: eps as f32,
            lr: lr as f32,
            grad_scale: scale as f32,
            correction1: c1 as f32,
            correction2: c2 as f32,
        };
        let (update, m, v) = adam_step(&grad, &first, &second, step).unwrap();
        let g = (&grad * scale).unwrap();
        let m_ref = ((&first * beta1).unwrap() + (&g * (1.0 - beta1)).unwrap()).unwrap();
        let v_ref =
            ((&second * beta2).unwrap() + (g.sqr().unwrap() * (1.0 - beta2)).unwrap()).unwrap();
        let update_ref = (((&m_ref / c1).unwrap()
            / ((&v_ref / c2).unwrap().sqrt().unwrap() + eps).unwrap())
        .unwrap()
            * lr)
            .unwrap();
        for (name, a, b) in [
            ("m", &m, &m_ref),
            ("v", &v, &v_ref),
            ("update", &update, &update_ref),
        ] {
            let scale = crate::compare::max_abs(b).unwrap();
            let diff = crate::compare::max_abs_diff(a, b).unwrap();
            assert!(diff <= 1e-5 * scale, "{name}: {diff} of {scale}");
        }
    }
}
