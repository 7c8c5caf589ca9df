//! GELU (tanh approximation, as candle's `gelu`): the dispatch every GELU of the
//! network calls, and its CPU kernels. candle's CPU unary ops run on one thread with
//! a scalar `tanh`; on the encoders' (A·B·T, 2·D_ffn) activations that was a third of
//! the forward time. [`parallel_gelu`] splits the work over rayon threads with a
//! vectorisable rational tanh; its backward is the analytic derivative, one fused
//! node ([`gelu_backward`]) where the training kernels run.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{contiguous_f32, count_fast_kernel_call, runs, with_simd, Kernel};

/// GELU (tanh form): [`parallel_gelu`] where the activation kernel runs, candle's
/// `gelu` otherwise (other devices and dtypes, the reference path).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if runs(Kernel::Activation, x) {
        parallel_gelu(x)
    } else {
        x.gelu()
    }
}

/// GELU on the CPU in parallel (f32).
pub fn parallel_gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(ParallelGelu)
}

pub(crate) const SQRT_2_OVER_PI: f32 = 0.797_884_6;
pub(crate) const COEFF: f32 = 0.044_715;

/// tanh as a [13/6] rational function of the input clamped to ±7.905 (beyond that
/// tanh is 1 in f32); absolute error below 4e-7. Branch-free, so it vectorises.
#[inline(always)]
pub(crate) fn tanh_rational(x: f32) -> f32 {
    const ALPHA: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    const BETA: [f32; 4] = [4.893_525e-3, 2.268_434_7e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = ALPHA[6];
    for &a in ALPHA[..6].iter().rev() {
        p = p * x2 + a;
    }
    let mut q = BETA[3];
    for &b in BETA[..3].iter().rev() {
        q = q * x2 + b;
    }
    x * p / q
}

/// GELU (tanh form) of one value; inlined into the vectorised kernels.
#[inline(always)]
pub(crate) fn gelu_scalar(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh_rational(SQRT_2_OVER_PI * (x + COEFF * x * x * x)))
}

struct ParallelGelu;

impl CustomOp1 for ParallelGelu {
    fn name(&self) -> &'static str {
        "parallel-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let input = contiguous_f32(storage, layout, "parallel-gelu")?;
        let mut output = vec![0f32; input.len()];
        output
            .par_chunks_mut(1 << 14)
            .zip(input.par_chunks(1 << 14))
            .for_each(|(out, inp)| {
                with_simd(
                    #[inline(always)]
                    || {
                        for (o, i) in out.iter_mut().zip(inp) {
                            *o = gelu_scalar(*i);
                        }
                    },
                )
            });
        Ok((CpuStorage::F32(output), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        if runs(Kernel::Training, arg) {
            return gelu_backward(arg, grad_res).map(Some);
        }
        // Reference: d/dx ½x(1 + tanh(u)), u = √(2/π)(x + 0.044715x³).
        let x2 = arg.sqr()?;
        let u = ((arg + (arg * &x2)? * f64::from(COEFF))? * f64::from(SQRT_2_OVER_PI))?;
        let t = u.tanh()?;
        let du = ((&x2 * (3.0 * f64::from(COEFF)))? + 1.0)? * f64::from(SQRT_2_OVER_PI);
        let left = ((&t + 1.0)? * 0.5)?;
        let right = (((arg * 0.5)? * (t.sqr()?.neg()? + 1.0)?)? * du?)?;
        Ok(Some(grad_res.mul(&(left + right)?)?))
    }
}

/// GELU′(x) (tanh form): ½(1 + t) + ½x(1 − t²)·√(2/π)(1 + 3·0.044715·x²),
/// t = tanh(√(2/π)(x + 0.044715x³)).
#[inline(always)]
pub(crate) fn gelu_derivative(x: f32) -> f32 {
    let x2 = x * x;
    let t = tanh_rational(SQRT_2_OVER_PI * x * COEFF.mul_add(x2, 1.0));
    let du = SQRT_2_OVER_PI * (3.0 * COEFF).mul_add(x2, 1.0);
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du
}

struct GeluBackward;

impl CustomOp2 for GeluBackward {
    fn name(&self) -> &'static str {
        "train-gelu-backward"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let x = contiguous_f32(xs, xl, "gelu backward")?;
        let grad = contiguous_f32(gs, gl, "gelu backward gradient")?;
        if x.len() != grad.len() {
            candle_core::bail!(
                "gelu backward: gradient of {} values for {}",
                grad.len(),
                x.len()
            );
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(1 << 14)
            .zip(x.par_chunks(1 << 14))
            .zip(grad.par_chunks(1 << 14))
            .for_each(|((out, x), grad)| {
                with_simd(
                    #[inline(always)]
                    || {
                        for ((o, &v), &g) in out.iter_mut().zip(x).zip(grad) {
                            *o = g * gelu_derivative(v);
                        }
                    },
                )
            });
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }
}

/// grad ⊙ GELU′(x) in one pass (the backward of [`parallel_gelu`]).
pub fn gelu_backward(x: &Tensor, grad: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2_no_bwd(&grad.contiguous()?, &GeluBackward)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::Device;

    #[test]
    fn matches_candle_gelu_and_its_gradient() {
        let x = Tensor::arange(-800i64, 800, &Device::Cpu)
            .unwrap()
            .to_dtype(candle_core::DType::F32)
            .unwrap();
        let x = (x / 80.0).unwrap();
        let ours = parallel_gelu(&x).unwrap().to_vec1::<f32>().unwrap();
        let theirs = x.gelu().unwrap().to_vec1::<f32>().unwrap();
        let max = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(max < 1e-5, "{max}");
        let var = candle_core::Var::from_tensor(&x).unwrap();
        let g_ours = parallel_gelu(var.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g_theirs = var
            .as_tensor()
            .gelu()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let a = g_ours
            .get(var.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = g_theirs
            .get(var.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let max = a
            .iter()
            .zip(&b)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(max < 1e-4, "{max}");
    }

    #[test]
    fn gelu_backward_matches_finite_differences() {
        if skip_without_fma("gelu_backward_matches_finite_differences") {
            return;
        }
        let device = Device::Cpu;
        let x = Tensor::randn(0f32, 2.5, 97, &device).unwrap();
        let probe = Tensor::randn(0f32, 1.0, 97, &device).unwrap();
        let analytic = values(&gelu_backward(&x, &probe).unwrap());
        let numeric = finite_difference(&values(&x), &[97], &|x: &Tensor| {
            weighted_sum(&parallel_gelu(x).unwrap(), &probe)
        });
        assert_close("GELU′", &analytic, &numeric, 1e-2);
    }
}
