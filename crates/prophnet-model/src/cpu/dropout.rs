//! Inverted dropout: the dispatch the network's residual branches call, and the fused
//! kernel — one node whose backward regenerates the mask from a seed.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{contiguous_f32, count_fast_kernel_call, runs, Kernel};

/// Inverted dropout with probability `p`: the identity in evaluation and at p = 0
/// (candle's `Dropout` draws and applies a mask even then); in training the fused
/// node with the mask of `seed` ([`fused_dropout_seeded`]) where the training kernels
/// run, candle's op (the device's generator) elsewhere.
pub fn dropout(x: &Tensor, p: f32, train: bool, seed: u64) -> Result<Tensor> {
    if !train || p == 0.0 {
        Ok(x.clone())
    } else if runs(Kernel::Training, x) {
        fused_dropout_seeded(x, p, seed)
    } else {
        candle_nn::ops::dropout(x, p)
    }
}

/// Inverted dropout as one node: element i is kept when a hash of (seed, i) clears the
/// drop probability, and scaled by 1/(1 − p). The backward pass regenerates the same
/// mask from the seed (no mask tensor is stored), so forward and backward are one pass
/// each. (candle's `ops::dropout` draws a float tensor, compares, converts and
/// multiplies twice, and stores the mask.)
struct Dropout {
    /// Elements are dropped when their 32 hash bits are below this.
    threshold: u32,
    scale: f32,
    seed: u64,
}

impl Dropout {
    /// Whether element `index` is kept: SplitMix64's finaliser of seed + index.
    #[inline(always)]
    fn keeps(&self, index: usize) -> bool {
        let mut z = self
            .seed
            .wrapping_add((index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 32) as u32 >= self.threshold
    }

    /// out = x ⊙ mask · scale, chunk by chunk.
    fn apply(&self, x: &[f32]) -> Vec<f32> {
        const CHUNK: usize = 1 << 14;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .enumerate()
            .for_each(|(chunk, (out, x))| {
                let start = chunk * CHUNK;
                for (i, (o, &v)) in out.iter_mut().zip(x).enumerate() {
                    *o = if self.keeps(start + i) {
                        v * self.scale
                    } else {
                        0.0
                    };
                }
            });
        out
    }
}

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        "train-dropout"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let x = contiguous_f32(storage, layout, "dropout")?;
        Ok((CpuStorage::F32(self.apply(x)), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let mask = DropoutMask(self);
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&mask)?))
    }
}

/// The backward of [`Dropout`]: the same mask and scale on the gradient.
struct DropoutMask<'a>(&'a Dropout);

impl CustomOp1 for DropoutMask<'_> {
    fn name(&self) -> &'static str {
        "train-dropout-backward"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let grad = contiguous_f32(storage, layout, "dropout backward")?;
        Ok((CpuStorage::F32(self.0.apply(grad)), layout.shape().clone()))
    }
}

/// Inverted dropout with probability `p` in [0, 1) as one node, the mask given by
/// `seed` (the same seed, the same mask).
pub fn fused_dropout_seeded(x: &Tensor, p: f32, seed: u64) -> Result<Tensor> {
    if !(0.0..1.0).contains(&p) {
        candle_core::bail!("dropout probability has to be in [0, 1), got {p}")
    }
    let op = Dropout {
        threshold: (f64::from(p) * 4_294_967_296.0).min(4_294_967_295.0) as u32,
        scale: 1.0 / (1.0 - p),
        seed,
    };
    x.contiguous()?.apply_op1(op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::{Device, Var};

    #[test]
    fn dropout_keeps_the_expected_share_and_its_gradient_is_the_mask() {
        let device = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (64, 1000), &device).unwrap();
        let p = 0.25f32;
        let y = fused_dropout_seeded(&x, p, 7).unwrap();
        let (xs, ys) = (values(&x), values(&y));
        let kept = ys.iter().filter(|&&v| v != 0.0).count() as f64 / ys.len() as f64;
        assert!((kept - 0.75).abs() < 0.01, "kept {kept}");
        for (&a, &b) in xs.iter().zip(&ys) {
            assert!(b == 0.0 || (b - a / (1.0 - p)).abs() <= 1e-6 * a.abs().max(1.0));
        }
        // The same seed gives the same mask, another seed another one.
        assert_eq!(values(&fused_dropout_seeded(&x, p, 7).unwrap()), ys);
        assert_ne!(values(&fused_dropout_seeded(&x, p, 8).unwrap()), ys);
        // No dropout at p = 0; the gradient is the mask times 1/(1 − p) (finite
        // differences of a fixed mask are exact up to rounding).
        assert_eq!(values(&fused_dropout_seeded(&x, 0.0, 7).unwrap()), xs);
        let small = Tensor::randn(0f32, 1.0, (3, 7), &device).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (3, 7), &device).unwrap();
        let var = Var::from_tensor(&small).unwrap();
        let grads = (fused_dropout_seeded(var.as_tensor(), 0.5, 3).unwrap() * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let analytic = values(grads.get(var.as_tensor()).unwrap());
        let numeric = finite_difference(&values(&small), &[3, 7], &|x| {
            weighted_sum(&fused_dropout_seeded(x, 0.5, 3).unwrap(), &probe)
        });
        assert_close("dx", &analytic, &numeric, 1e-3);
        assert!(fused_dropout_seeded(&small, 1.0, 3).is_err());
    }
}
