//! GELU (tanh approximation, as candle's `gelu`) computed in parallel on the CPU.
//! candle's CPU unary ops run on one thread with a scalar `tanh`; on the encoders'
//! (A·B·T, 2·D_ffn) activations that was a third of the forward time. This op
//! splits the work over rayon threads and uses a vectorisable rational tanh; its backward is the
//! analytic derivative. Other devices use candle's own `gelu`.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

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
        crate::cpu::count_fast_kernel_call();
        let input = crate::cpu::contiguous_f32(storage, layout, "parallel-gelu")?;
        let mut output = vec![0f32; input.len()];
        output
            .par_chunks_mut(1 << 14)
            .zip(input.par_chunks(1 << 14))
            .for_each(|(out, inp)| {
                crate::cpu::with_simd(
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
        if crate::cpu::training::applies(arg) {
            return crate::cpu::training::gelu_backward(arg, grad_res).map(Some);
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

/// GELU (tanh approximation).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(ParallelGelu)
    } else {
        x.gelu()
    }
}

/// `.fast_gelu()` in method chains.
pub trait FastGelu {
    fn fast_gelu(&self) -> Result<Tensor>;
}

impl FastGelu for Tensor {
    fn fast_gelu(&self) -> Result<Tensor> {
        gelu(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_candle_gelu_and_its_gradient() {
        let x = Tensor::arange(-800i64, 800, &Device::Cpu)
            .unwrap()
            .to_dtype(candle_core::DType::F32)
            .unwrap();
        let x = (x / 80.0).unwrap();
        let ours = gelu(&x).unwrap().to_vec1::<f32>().unwrap();
        let theirs = x.gelu().unwrap().to_vec1::<f32>().unwrap();
        let max = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(max < 1e-5, "{max}");
        let var = candle_core::Var::from_tensor(&x).unwrap();
        let g_ours = gelu(var.as_tensor())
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
}
