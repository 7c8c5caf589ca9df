//! The transformer layers' position-wise feed-forward branch with its residual, in
//! evaluation: `x + (W₂·GELU(W₁·h + b₁) + b₂)` for the normed input `h = LN(x)`, one
//! kernel per block of rows. Op by op the hidden activation (rows × D_ffn) is written
//! twice, before and after GELU, and the sum with the residual is one more pass: at the
//! SPEC shapes each of those hidden tensors is 21 MB, fresh pages every call. Here a
//! block of 96 rows goes through both products (the tiled GEMM of [`super::matmul`]),
//! GELU and the residual in per-worker buffers that stay in cache. The same sums in the
//! same order as the dense layers, GELU and the add on their own, so the same outputs
//! bit for bit (a test checks it).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gelu::gelu_scalar;
use super::linear::{pack_weight, LINEAR_ROWS_PER_TASK};
use super::matmul::{gemm_rows, PackedB};
use super::LinearWeights;
use super::{contiguous_f32, count_fast_kernel_call, f32_values, runs, with_simd, Kernel};

/// `residual + fc2(GELU(fc1(normed)))` in evaluation (`residual`, `normed`: (…, D)):
/// the fused kernel where the dense-layer and activation kernels run, both layers have
/// a bias and fixed weights (a loaded model: packed once, [`super::Prepared`]) and the input is
/// not tracked; otherwise `reference` (the layers one by one).
pub fn feed_forward_residual(
    residual: &Tensor,
    normed: &Tensor,
    fc1: LinearWeights,
    fc2: LinearWeights,
    reference: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    let fused = runs(Kernel::Training, normed)
        && runs(Kernel::Activation, normed)
        && !normed.track_op()
        && !residual.track_op()
        && residual.dims() == normed.dims();
    let (Some(b1), Some(b2), Some(packed1), Some(packed2)) =
        (fc1.bias, fc2.bias, fc1.packed, fc2.packed)
    else {
        return reference();
    };
    if !fused || !super::prepared::fixed(&[fc1.weight, b1, fc2.weight, b2]) {
        return reference();
    }
    let (b1_values, b2_values) = (f32_values(b1)?, f32_values(b2)?);
    packed1.with(
        &[fc1.weight, b1],
        || pack_weight(fc1.weight),
        |w1| {
            packed2.with(
                &[fc2.weight, b2],
                || pack_weight(fc2.weight),
                |w2| {
                    normed.contiguous()?.apply_op2_no_bwd(
                        &residual.contiguous()?,
                        &FeedForwardResidual {
                            w1,
                            b1: &b1_values,
                            w2,
                            b2: &b2_values,
                        },
                    )
                },
            )
        },
    )
}

/// The fused op: `W₁`, `W₂` packed as the GEMM's right operands, and their biases.
struct FeedForwardResidual<'a> {
    w1: &'a PackedB,
    b1: &'a [f32],
    w2: &'a PackedB,
    b2: &'a [f32],
}

/// A rayon worker's buffers, reused by its tasks.
struct Buffers {
    /// (rows × D_ffn): the hidden activation of one block of rows.
    hidden: Vec<f32>,
    a_pack: Vec<f32>,
}

impl CustomOp2 for FeedForwardResidual<'_> {
    fn name(&self) -> &'static str {
        "feed-forward-residual"
    }

    fn cpu_fwd(
        &self,
        normed_storage: &CpuStorage,
        normed_layout: &Layout,
        residual_storage: &CpuStorage,
        residual_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let normed = contiguous_f32(normed_storage, normed_layout, "feed-forward input")?;
        let residual = contiguous_f32(residual_storage, residual_layout, "feed-forward residual")?;
        let (d, hidden_width) = (self.w1.depth(), self.w1.cols());
        let last = normed_layout.dims().last().copied().unwrap_or(0);
        if last != d
            || self.w2.depth() != hidden_width
            || self.w2.cols() != d
            || self.b1.len() != hidden_width
            || self.b2.len() != d
            || residual.len() != normed.len()
        {
            candle_core::bail!(
                "feed-forward: input width {last}, layers ({hidden_width}, {d}) → ({}, {}), \
                 biases {} and {}, residual of {} for {} values",
                self.w2.cols(),
                self.w2.depth(),
                self.b1.len(),
                self.b2.len(),
                residual.len(),
                normed.len()
            );
        }
        let block = LINEAR_ROWS_PER_TASK * d;
        let mut out = vec![0f32; normed.len()];
        out.par_chunks_mut(block)
            .zip(normed.par_chunks(block).zip(residual.par_chunks(block)))
            .for_each_init(
                || Buffers {
                    hidden: vec![0f32; LINEAR_ROWS_PER_TASK * hidden_width],
                    a_pack: Vec::new(),
                },
                |Buffers { hidden, a_pack }, (out, (normed, residual))| {
                    with_simd(
                        #[inline(always)]
                        || {
                            let rows = normed.len() / d;
                            let hidden = &mut hidden[..rows * hidden_width];
                            gemm_rows(
                                |r| &normed[r * d..(r + 1) * d],
                                rows,
                                self.w1,
                                Some(self.b1),
                                hidden,
                                hidden_width,
                                0,
                                a_pack,
                            );
                            for value in hidden.iter_mut() {
                                *value = gelu_scalar(*value);
                            }
                            let hidden: &[f32] = hidden;
                            gemm_rows(
                                |r| &hidden[r * hidden_width..(r + 1) * hidden_width],
                                rows,
                                self.w2,
                                Some(self.b2),
                                out,
                                d,
                                0,
                                a_pack,
                            );
                            for (o, x) in out.iter_mut().zip(residual) {
                                *o += x; // x + o: IEEE addition commutes, so the residual add of the reference exactly
                            }
                        },
                    )
                },
            );
        Ok((CpuStorage::F32(out), normed_layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};

    use crate::attention::FeedForward;
    use crate::cpu::{with_kernels, Kernels};

    /// The fused kernel gives the same values bit for bit as the layers one by one
    /// (fc1, GELU, fc2 and the residual add as separate ops), with a row count that
    /// leaves a partial block and a partial GEMM tile; and it does run (the kernel
    /// counter moves by one call, where op by op it moves by at least three).
    #[test]
    fn fused_feed_forward_equals_the_layers_one_by_one() {
        if !crate::cpu::fast_kernels_available() {
            eprintln!("SKIPPED fused_feed_forward_equals_the_layers_one_by_one: this CPU has no FMA, so the fused kernel never runs");
            return;
        }
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &device);
        let trained = FeedForward::new(40, 72, vb.pp("ffn")).unwrap();
        // Fixed weights, as a loaded model has them (the fused path needs them).
        let tensors: std::collections::HashMap<String, Tensor> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(name, var)| (name.clone(), var.as_tensor().detach()))
            .collect();
        let fixed = VarBuilder::from_tensors(tensors, candle_core::DType::F32, &device);
        let ffn = FeedForward::new(40, 72, fixed.pp("ffn")).unwrap();
        drop(trained);
        let x = Tensor::randn(0f32, 1.0, (3, 101, 40), &device).unwrap();
        let normed = Tensor::randn(0f32, 1.0, (3, 101, 40), &device).unwrap();
        let op_by_op = (&x + ffn.forward_t(&normed, false).unwrap()).unwrap();
        let before = crate::cpu::fast_kernel_calls();
        let fused = ffn.forward_residual(&x, &normed, false).unwrap();
        assert_eq!(
            crate::cpu::fast_kernel_calls() - before,
            1,
            "one fused call"
        );
        let (expected, got) = (
            op_by_op.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            fused.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        assert_eq!(expected, got);
        // Without the fast kernels the same call falls back to the layers (candle's ops).
        let reference = with_kernels(Kernels::NONE, || {
            ffn.forward_residual(&x, &normed, false).unwrap()
        });
        let worst = (reference - fused)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(worst < 1e-4, "against candle's ops: |Δ| {worst}");
    }
}
