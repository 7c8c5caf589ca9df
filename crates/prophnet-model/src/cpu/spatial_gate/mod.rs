//! The gMLP spatial gating unit, SGU(GELU(z)) = u ⊙ (W_masked · LN(v) + b) with
//! z = [u | v] the block's channel projection: the dispatch every gMLP block calls
//! and its CPU kernels — [`gating`] / [`gating_at`] for evaluation (GELU, the gating
//! LayerNorm, the masked spatial mixing and the gate in one pass per sequence) and
//! [`training`]'s op with a fused backward.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gelu::{gelu, gelu_scalar};
use super::layer_norm::{evaluation_layer_norm, fused_layer_norm, normalize_row};
use super::linear::linear;
use super::norm_linear::fused_norm_linear;
use super::{
    block_of, contiguous_f32, count_fast_kernel_call, f32_values, for_each_channel_block, runs,
    with_simd, ChannelBlock, GatingWeights, Kernel, LinearWeights, NormWeights,
};

pub mod training;

use training::GateInput;

/// SGU(GELU(z)) at every position: `z` (N, S, 2·D_ffn) the channel projection before
/// GELU, `mask` (N, S) → (N, S, D_ffn). In evaluation the fused pass ([`gating`])
/// where the encoder kernels run; in training the training op
/// ([`training::spatial_gate`]) where the training kernels run — with the GELU
/// inside it where the activation kernel runs too, so GELU(z) is never kept for the
/// backward — else `reference` on GELU(z) (the composed ops).
pub fn gelu_gate(
    z: &Tensor,
    mask: &Tensor,
    weights: GatingWeights,
    train: bool,
    reference: impl FnOnce(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    if !train && runs(Kernel::Encoders, z) {
        return gating(weights, z, mask);
    }
    if runs(Kernel::Training, z) && runs(Kernel::Activation, z) {
        return training::spatial_gate(z, mask, weights, None, GateInput::PreActivation);
    }
    let activated = gelu(z)?;
    if runs(Kernel::Training, &activated) {
        return training::spatial_gate(&activated, mask, weights, None, GateInput::Activated);
    }
    reference(&activated)
}

/// SGU(GELU(·)) at position `at` only, from the block's input `x` (N, S, D), its
/// LayerNorm `norm` and its channel projection `channel_in` (2·D_ffn, D) → (N, D_ffn).
/// On the fast paths the v half of the projection is computed everywhere and the u
/// half at `at` only (evaluation: [`gating_at`]; training: [`training::spatial_gate_at`],
/// each half of LN + projection one node, [`super::norm_linear`]); otherwise
/// `reference` (the norm, the whole projection, then the composed unit at `at`).
#[allow(clippy::too_many_arguments)]
pub fn gelu_gate_at(
    x: &Tensor,
    norm: NormWeights,
    mask: &Tensor,
    channel_in: LinearWeights,
    weights: GatingWeights,
    at: usize,
    train: bool,
    reference: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    let fused_evaluation = !train && runs(Kernel::Encoders, x);
    if !fused_evaluation && !runs(Kernel::Training, x) {
        return reference();
    }
    let (n, _s, d) = x.dims3()?;
    let ffn = weights.norm.weight.dims1()?;
    let half = |start: usize| -> Result<(Tensor, Option<Tensor>)> {
        Ok((
            channel_in.weight.narrow(0, start, ffn)?,
            channel_in
                .bias
                .map(|b| b.narrow(0, start, ffn))
                .transpose()?,
        ))
    };
    let (u_weight, u_bias) = half(0)?;
    let (v_weight, v_bias) = half(ffn)?;
    let v_projection = LinearWeights {
        weight: &v_weight,
        bias: v_bias.as_ref(),
        packed: None,
    };
    let u_projection = LinearWeights {
        weight: &u_weight,
        bias: u_bias.as_ref(),
        packed: None,
    };
    let (u, v) = match (train, u_projection.bias, v_projection.bias) {
        // In training each half is LN + projection in one node: LN(x) is not kept.
        (true, Some(u_bias), Some(v_bias)) => {
            let x_at = x.narrow(1, at, 1)?.reshape((n, d))?;
            (
                fused_norm_linear(&x_at, norm, u_projection.weight, u_bias)?,
                fused_norm_linear(x, norm, v_projection.weight, v_bias)?,
            )
        }
        _ => {
            let normed = match train {
                true => fused_layer_norm(x, norm.weight, norm.bias, norm.eps)?,
                false => evaluation_layer_norm(x, norm)?,
            };
            let at_row = normed.narrow(1, at, 1)?.reshape((n, d))?;
            (
                linear(&at_row, u_projection)?,
                linear(&normed, v_projection)?,
            )
        }
    };
    if fused_evaluation {
        return gating_at(weights, &u, &v, mask, at);
    }
    if runs(Kernel::Activation, x) {
        return training::spatial_gate_at(&u, &v, mask, weights, at, GateInput::PreActivation);
    }
    training::spatial_gate_at(
        &gelu(&u)?,
        &gelu(&v)?,
        mask,
        weights,
        at,
        GateInput::Activated,
    )
}

/// A spatial gating unit's parameters as plain values.
#[derive(Debug, Clone)]
pub(crate) struct GatingParams {
    pub(crate) sequence: usize,
    pub(crate) ffn: usize,
    norm_weight: Vec<f32>,
    norm_bias: Vec<f32>,
    norm_eps: f32,
    /// (S × S) and (S).
    spatial_weight: Vec<f32>,
    spatial_bias: Vec<f32>,
}

impl GatingParams {
    pub(crate) fn new(gating: GatingWeights) -> Result<Self> {
        let (sequence, _) = gating.spatial_weight.dims2()?;
        let norm_weight = f32_values(gating.norm.weight)?;
        Ok(Self {
            sequence,
            ffn: norm_weight.len(),
            norm_weight,
            norm_bias: f32_values(gating.norm.bias)?,
            norm_eps: gating.norm.eps as f32,
            spatial_weight: f32_values(gating.spatial_weight)?,
            spatial_bias: f32_values(gating.spatial_bias)?,
        })
    }

    /// One sequence's gated rows at the positions `outputs`: `v_row(s, row)` writes
    /// GELU(v) of step s (called for valid steps only), `u_row(s, row)` GELU(u) of
    /// an output position; `out` gets u ⊙ (W·(mask ⊙ LN(v)) + b), one row per output.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn gate(
        &self,
        mask: &[f32],
        outputs: std::ops::Range<usize>,
        normed: &mut [f32],
        u: &mut [f32],
        out: &mut [f32],
        mut v_row: impl FnMut(usize, &mut [f32]),
        mut u_row: impl FnMut(usize, &mut [f32]),
    ) {
        let (s_len, ffn) = (self.sequence, self.ffn);
        for s in 0..s_len {
            if mask[s] != 0.0 {
                let row = &mut normed[s * ffn..(s + 1) * ffn];
                v_row(s, row);
                normalize_row(row, &self.norm_weight, &self.norm_bias, self.norm_eps);
            }
        }
        for (slot, s_out) in outputs.enumerate() {
            u_row(s_out, u);
            for_each_channel_block(
                &mut out[slot * ffn..(slot + 1) * ffn],
                &mut MixBlock {
                    normed,
                    mask: &mask[..s_len],
                    weights: &self.spatial_weight[s_out * s_len..(s_out + 1) * s_len],
                    bias: self.spatial_bias[s_out],
                    ffn,
                    gate: u,
                },
            );
        }
    }
}

/// One output position's gated row on one block of channels:
/// u ⊙ (b + Σ_s w_s·mask_s·LN(v)_s), the sum in registers over the valid steps (the
/// same order of operations as a pass over the row per step).
struct MixBlock<'a> {
    normed: &'a [f32],
    mask: &'a [f32],
    weights: &'a [f32],
    bias: f32,
    ffn: usize,
    gate: &'a [f32],
}

impl ChannelBlock for MixBlock<'_> {
    // Indexed loops over the fixed-size blocks: they vectorise as the GEMM tile does.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    fn block<const W: usize>(&mut self, first: usize, out: &mut [f32; W]) {
        let mut acc = [self.bias; W];
        for (s, (&m, &weight)) in self.mask.iter().zip(self.weights).enumerate() {
            if m == 0.0 {
                continue;
            }
            let w = weight * m;
            let normed = block_of::<W>(self.normed, s * self.ffn + first);
            for j in 0..W {
                acc[j] = w.mul_add(normed[j], acc[j]);
            }
        }
        let gate = block_of::<W>(self.gate, first);
        for j in 0..W {
            out[j] = acc[j] * gate[j];
        }
    }
}

/// The spatial gating unit from precomputed channel projections: `v_source` is
/// either z = W_in·LN(h) + b_in (N, S, 2·D_ffn), holding u and v, or v alone
/// (N, S, D_ffn) with `u_source` = u at the one output position (N, D_ffn).
struct GatingOp<'a> {
    params: &'a GatingParams,
    at: Option<usize>,
}

impl CustomOp3 for GatingOp<'_> {
    fn name(&self) -> &'static str {
        "fused-gmlp-gating"
    }

    fn cpu_fwd(
        &self,
        v_storage: &CpuStorage,
        v_layout: &Layout,
        u_storage: &CpuStorage,
        u_layout: &Layout,
        mask_storage: &CpuStorage,
        mask_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let params = self.params;
        let v = contiguous_f32(v_storage, v_layout, "gating input")?;
        let u = contiguous_f32(u_storage, u_layout, "gating input")?;
        let mask = contiguous_f32(mask_storage, mask_layout, "gating mask")?;
        let (n, s_len, width) = v_layout.shape().dims3()?;
        let ffn = params.ffn;
        let combined = width == 2 * ffn;
        let valid_width = combined || (width == ffn && self.at.is_some() && u.len() == n * ffn);
        if s_len != params.sequence || mask.len() != n * s_len || !valid_width {
            candle_core::bail!(
                "fused gating: input ({n}, {s_len}, {width}) does not match S = {}, D_ffn = {ffn}",
                params.sequence
            );
        }
        let positions = match self.at {
            Some(at) if at < s_len => at..at + 1,
            Some(at) => candle_core::bail!("position {at} outside the sequence of {s_len}"),
            None => 0..s_len,
        };
        let (v_offset, u_stride) = if combined { (ffn, width) } else { (0, ffn) };
        let per_sequence = positions.len() * ffn;
        let mut output = vec![0f32; n * per_sequence];
        const CHUNK: usize = 16;
        output
            .par_chunks_mut(CHUNK * per_sequence)
            .enumerate()
            .for_each(|(task, out_chunk)| {
                with_simd(
                    #[inline(always)]
                    || {
                        let mut normed = vec![0f32; s_len * ffn];
                        let mut u_buffer = vec![0f32; ffn];
                        for (i, out) in out_chunk.chunks_mut(per_sequence).enumerate() {
                            let seq = task * CHUNK + i;
                            let v_seq = &v[seq * s_len * width..(seq + 1) * s_len * width];

                            params.gate(
                                &mask[seq * s_len..(seq + 1) * s_len],
                                positions.clone(),
                                &mut normed,
                                &mut u_buffer,
                                out,
                                #[inline(always)]
                                |s, row| {
                                    let start = s * width + v_offset;
                                    gelu_into(&v_seq[start..start + ffn], row)
                                },
                                #[inline(always)]
                                |s, row| {
                                    let start = if combined {
                                        seq * s_len * width + s * u_stride
                                    } else {
                                        seq * ffn
                                    };
                                    gelu_into(&u[start..start + ffn], row)
                                },
                            );
                        }
                    },
                )
            });
        let shape = match self.at {
            Some(_) => Shape::from((n, ffn)),
            None => Shape::from((n, s_len, ffn)),
        };
        Ok((CpuStorage::F32(output), shape))
    }
}

/// row = GELU(source), element-wise.
#[inline(always)]
fn gelu_into(source: &[f32], row: &mut [f32]) {
    for (r, z) in row.iter_mut().zip(source) {
        *r = gelu_scalar(*z);
    }
}

/// SGU(GELU(z)) over every position: `z`: (N, S, 2·D_ffn) channel projections,
/// `mask`: (N, S) → (N, S, D_ffn).
pub fn gating(unit: GatingWeights, z: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (_n, _s, _w) = z.dims3()?;
    let params = GatingParams::new(unit)?;
    let z = z.contiguous()?;
    let mask = mask.to_dtype(DType::F32)?.contiguous()?;
    z.apply_op3_no_bwd(
        &z,
        &mask,
        &GatingOp {
            params: &params,
            at: None,
        },
    )
}

/// SGU(GELU(·)) at the one position `at`: `u`: (N, D_ffn) the u half of the
/// channel projection there, `v`: (N, S, D_ffn) the v half everywhere → (N, D_ffn).
pub fn gating_at(
    unit: GatingWeights,
    u: &Tensor,
    v: &Tensor,
    mask: &Tensor,
    at: usize,
) -> Result<Tensor> {
    let (_n, _s, _f) = v.dims3()?;
    let params = GatingParams::new(unit)?;
    let mask = mask.to_dtype(DType::F32)?.contiguous()?;
    v.contiguous()?.apply_op3_no_bwd(
        &u.contiguous()?,
        &mask,
        &GatingOp {
            params: &params,
            at: Some(at),
        },
    )
}
