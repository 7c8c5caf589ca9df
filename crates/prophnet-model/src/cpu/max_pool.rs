//! The polyline max-pool over valid positions: the dispatch the road encoder calls,
//! and the fused kernel, whose backward sends the gradient to each maximum's position
//! (the argmax kept from the forward).

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{contiguous_f32, count_fast_kernel_call, runs, Kernel};

/// Max over the positions of `h` (N, S, D) where `mask` (N, S) ≥ 0.5 → (N, D), 0
/// for a sequence without one: the fused node ([`fused_masked_max_pool`]) where the
/// training kernels run, otherwise `reference` (the composed ops).
pub fn masked_max_pool(
    h: &Tensor,
    mask: &Tensor,
    reference: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    if runs(Kernel::Training, h) {
        return fused_masked_max_pool(h, mask);
    }
    reference()
}

/// Max over the valid positions (mask ≥ 0.5) of (N, S, D) → (N, D); 0 for a
/// sequence without one; NaN propagates. Backward: the gradient goes to each
/// maximum's position only (the argmax, kept from the forward).
struct MaskedMaxPool {
    mask: Vec<f32>,
    argmax: std::sync::Mutex<Vec<u32>>,
}

impl CustomOp1 for MaskedMaxPool {
    fn name(&self) -> &'static str {
        "train-masked-max-pool"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let h = contiguous_f32(storage, layout, "masked max pool")?;
        let (n, s, d) = layout.shape().dims3()?;
        if self.mask.len() != n * s {
            candle_core::bail!(
                "masked max pool: mask of {} values for ({n}, {s})",
                self.mask.len()
            );
        }
        let mut out = vec![0f32; n * d];
        let mut argmax = vec![u32::MAX; n * d];
        out.par_chunks_mut(d)
            .zip(argmax.par_chunks_mut(d))
            .zip(h.par_chunks(s * d))
            .zip(self.mask.par_chunks(s))
            .for_each(|(((out, argmax), h), mask)| {
                for (t, row) in h.chunks_exact(d).enumerate() {
                    if !crate::cpu::attention::key_is_valid(mask[t]) {
                        continue;
                    }
                    for ((o, a), &v) in out.iter_mut().zip(argmax.iter_mut()).zip(row) {
                        // The first valid value, then any larger one or a NaN (kept).
                        if *a == u32::MAX || (!o.is_nan() && (v.is_nan() || v > *o)) {
                            *o = v;
                            *a = t as u32;
                        }
                    }
                }
            });
        *self
            .argmax
            .lock()
            .map_err(|_| candle_core::Error::Msg("max pool lock".into()))? = argmax;
        Ok((CpuStorage::F32(out), Shape::from((n, d))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, s, d) = arg.dims3()?;
        let argmax = self
            .argmax
            .lock()
            .map_err(|_| candle_core::Error::Msg("max pool lock".into()))?;
        let grad = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut out = vec![0f32; n * s * d];
        for (i, (&a, &g)) in argmax.iter().zip(&grad).enumerate() {
            if a != u32::MAX {
                let (row, col) = (i / d, i % d);
                out[(row * s + a as usize) * d + col] = g;
            }
        }
        Ok(Some(Tensor::from_vec(out, (n, s, d), arg.device())?))
    }
}

/// [`crate::encoder::masked_max_pool`] as one op whose backward scatters the
/// gradient to the argmax: `h` (N, S, D), `mask` (N, S) → (N, D).
pub fn fused_masked_max_pool(h: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let mask = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    h.contiguous()?.apply_op1(MaskedMaxPool {
        mask,
        argmax: std::sync::Mutex::new(Vec::new()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::{Device, Var};

    #[test]
    fn masked_max_pool_matches_the_reference_and_routes_gradients_to_the_argmax() {
        if skip_without_fma(
            "masked_max_pool_matches_the_reference_and_routes_gradients_to_the_argmax",
        ) {
            return;
        }
        let device = Device::Cpu;
        let (n, s, d) = (3, 5, 4);
        // Distinct values 0.1 apart (a scrambled ramp): the finite difference (h = 0.01)
        // never moves a maximum to another position.
        let ramp: Vec<f32> = (0..n * s * d)
            .map(|i| ((i * 37) % 61) as f32 * 0.1 - 3.0)
            .collect();
        let h = Tensor::from_vec(ramp, (n, s, d), &device).unwrap();
        let mask = Tensor::new(
            &[
                [1f32, 1., 0., 1., 1.],
                [0., 0., 0., 0., 0.],
                [0., 1., 1., 0., 0.],
            ],
            &device,
        )
        .unwrap();
        let fused = fused_masked_max_pool(&h, &mask).unwrap();
        let reference = crate::encoder::masked_max_pool(&h, &mask).unwrap();
        assert!(crate::compare::max_abs_diff(&fused, &reference).unwrap() < 1e-7);
        let probe = Tensor::randn(0f32, 1.0, (n, d), &device).unwrap();
        let var = Var::from_tensor(&h).unwrap();
        let grads = (fused_masked_max_pool(var.as_tensor(), &mask).unwrap() * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let analytic = values(grads.get(var.as_tensor()).unwrap());
        let numeric = finite_difference(&values(&h), &[n, s, d], &|t| {
            weighted_sum(&fused_masked_max_pool(t, &mask).unwrap(), &probe)
        });
        assert_close("dh", &analytic, &numeric, 1e-2);
        // NaN at a valid position propagates; at a padded one it is ignored.
        let mut raw = values(&h);
        raw[0] = f32::NAN; // sequence 0, step 0 (valid), channel 0
        raw[2 * s * d] = f32::NAN; // sequence 2, step 0 (padded), channel 0
        let nan_input = Tensor::from_vec(raw, (n, s, d), &device).unwrap();
        let pooled = fused_masked_max_pool(&nan_input, &mask)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!(pooled[0][0].is_nan());
        assert!(!pooled[2][0].is_nan());
    }
}
