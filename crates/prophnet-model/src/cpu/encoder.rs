//! The folded one-block gMLP encoder for evaluation: the dispatch the sequence
//! encoders call, and its kernel.
//!
//! The first gMLP block of an encoder sees `h = A·x + c`, the input projection of a
//! narrow input (F_in = 6 for agents, 9 for polyline segments). Its pre-norm
//! LayerNorm and channel projection `W_in` fold with that projection exactly:
//!
//! ```text
//! h' = A'·x + c'            (A', c': A, c with their channel means removed)
//! σ  = sqrt(|h'|² / D + ε),  |h'|² = xᵀ(A'ᵀA')x + 2(A'ᵀc')·x + |c'|²
//! W_in·LN(h) + b_in = (M·x + m) / σ + k,
//!      M = W_in·diag(γ)·A',  m = W_in·(γ ⊙ c'),  k = W_in·β + b_in
//! ```
//!
//! so the (rows × D) · (D × 2·D_ffn) product becomes a (rows × F_in) one and `h`
//! itself is never materialised. [`FusedEncoder`] runs a whole one-block encoder per
//! chunk of sequences: that projection, GELU, the gating LayerNorm, the masked
//! spatial mixing and the gate (`u` only at the output positions, `v` only at valid
//! steps — masked steps are multiplied by zero in the mixing), the output projection
//! on the tiled GEMM, then the residual (`A·x + c`, recomputed) and the encoder's
//! final LayerNorm, optionally max-pooled over the sequence (the polyline encoding).
//! Intermediates stay in per-task buffers; tasks run in parallel (rayon) and are
//! compiled for the CPU's widest SIMD through `pulp`'s runtime dispatch.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gelu::gelu_scalar;
use super::layer_norm::normalize_row;
use super::matmul::{gemm_rows, PackedB};
use super::spatial_gate::GatingParams;
use super::{
    block_of, contiguous_f32, count_fast_kernel_call, f32_values, for_each_channel_block, runs,
    with_simd, BlockWeights, ChannelBlock, Kernel, LinearWeights, NormWeights, Prepared,
};

/// The parameters of a one-block gMLP encoder, as the folded kernel takes them: the
/// input projection, the block, the final norm.
#[derive(Debug, Clone, Copy)]
pub struct FoldedEncoderWeights<'a> {
    pub input: LinearWeights<'a>,
    pub block: BlockWeights<'a>,
    pub norm: NormWeights<'a>,
}

impl<'a> FoldedEncoderWeights<'a> {
    /// Every tensor the folded kernel is made from.
    pub fn tensors(&self) -> Vec<&'a Tensor> {
        let mut all: Vec<&Tensor> = self.input.tensors().collect();
        all.extend(self.block.tensors());
        all.extend(self.norm.tensors());
        all
    }
}

/// A sequence encoder's output at `output` (all positions, one, or the max-pool):
/// in evaluation, for a one-block gMLP encoder (`weights`), the folded kernel
/// ([`FusedEncoder`]) where it runs — folded once and kept in `prepared` where the
/// weights are fixed (a loaded model), else folded per call; otherwise `reference`
/// (the encoder's layers).
pub fn folded_encoder(
    weights: Option<FoldedEncoderWeights>,
    prepared: &Prepared<FusedEncoder>,
    x: &Tensor,
    mask: &Tensor,
    output: EncoderOutput,
    train: bool,
    reference: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    match weights {
        Some(weights) if !train && runs(Kernel::FoldedEncoder, x) => prepared.with(
            &weights.tensors(),
            || FusedEncoder::new(weights.input, weights.block, weights.norm),
            |encoder| encoder.forward(x, mask, output),
        ),
        _ => reference(),
    }
}

/// The input projection and LayerNorm folded into the first block's channel
/// projection (see the module docs), plus the block's gating parameters.
#[derive(Debug, Clone)]
pub(crate) struct FoldedFirstBlock {
    input_features: usize,
    ffn: usize,
    d_model: usize,
    /// A'ᵀA' (F_in × F_in), A'ᵀc' (F_in), |c'|², in f64.
    gram: Vec<f64>,
    gram_linear: Vec<f64>,
    gram_constant: f64,
    norm_eps: f64,
    /// Mᵀ: (F_in × 2·D_ffn), row i = input feature i's contribution.
    projection_t: Vec<f32>,
    /// m and k (2·D_ffn each).
    projection_scaled_bias: Vec<f32>,
    projection_offset: Vec<f32>,
    gating: GatingParams,
}

impl FoldedFirstBlock {
    /// Folds `input` (F_in → D) into `block`'s pre-norm and channel projection.
    pub(crate) fn new(input: LinearWeights, block: BlockWeights) -> Result<Self> {
        let (d_model, input_features) = input.weight.dims2()?;
        let a = f32_values(input.weight)?;
        let c = match input.bias {
            Some(bias) => f32_values(bias)?,
            None => vec![0.0; d_model],
        };
        let (width, d_in) = block.channel_in.weight.dims2()?;
        if d_in != d_model {
            candle_core::bail!("first gMLP block expects width {d_in}, input gives {d_model}");
        }
        let ffn = width / 2;
        let w_in = f32_values(block.channel_in.weight)?;
        let b_in = match block.channel_in.bias {
            Some(bias) => f32_values(bias)?,
            None => vec![0.0; width],
        };
        let gamma = f32_values(block.norm.weight)?;
        let beta = f32_values(block.norm.bias)?;

        // Centre A's columns and c over the D channels.
        let mut a_centered = vec![0f64; d_model * input_features];
        for i in 0..input_features {
            let mean = (0..d_model)
                .map(|d| f64::from(a[d * input_features + i]))
                .sum::<f64>()
                / d_model as f64;
            for d in 0..d_model {
                a_centered[d * input_features + i] = f64::from(a[d * input_features + i]) - mean;
            }
        }
        let c_mean = c.iter().map(|&v| f64::from(v)).sum::<f64>() / d_model as f64;
        let c_centered: Vec<f64> = c.iter().map(|&v| f64::from(v) - c_mean).collect();

        let mut gram = vec![0f64; input_features * input_features];
        let mut gram_linear = vec![0f64; input_features];
        for d in 0..d_model {
            let row = &a_centered[d * input_features..(d + 1) * input_features];
            for i in 0..input_features {
                gram_linear[i] += row[i] * c_centered[d];
                for j in 0..input_features {
                    gram[i * input_features + j] += row[i] * row[j];
                }
            }
        }
        let gram_constant = c_centered.iter().map(|v| v * v).sum::<f64>();

        let mut projection_t = vec![0f32; input_features * width];
        let mut projection_scaled_bias = vec![0f32; width];
        let mut projection_offset = vec![0f32; width];
        for o in 0..width {
            let w_row = &w_in[o * d_model..(o + 1) * d_model];
            let mut m = 0f64;
            let mut k = f64::from(b_in[o]);
            let mut per_feature = vec![0f64; input_features];
            for d in 0..d_model {
                let wg = f64::from(w_row[d]) * f64::from(gamma[d]);
                m += wg * c_centered[d];
                k += f64::from(w_row[d]) * f64::from(beta[d]);
                for (i, acc) in per_feature.iter_mut().enumerate() {
                    *acc += wg * a_centered[d * input_features + i];
                }
            }
            for (i, value) in per_feature.iter().enumerate() {
                projection_t[i * width + o] = *value as f32;
            }
            projection_scaled_bias[o] = m as f32;
            projection_offset[o] = k as f32;
        }
        let gating = GatingParams::new(block.gating)?;
        if gating.ffn != ffn {
            candle_core::bail!(
                "gMLP gating width {} but channel projection to 2 × {ffn}",
                gating.ffn
            );
        }
        Ok(Self {
            input_features,
            ffn,
            d_model,
            gram,
            gram_linear,
            gram_constant,
            norm_eps: block.norm.eps,
            projection_t,
            projection_scaled_bias,
            projection_offset,
            gating,
        })
    }

    /// 1/σ of the block's pre-norm for one input row.
    #[inline(always)]
    fn inverse_sigma(&self, x: &[f32]) -> f32 {
        let f = self.input_features;
        let mut q = self.gram_constant;
        for (i, &xi) in x.iter().enumerate() {
            let mut row = 2.0 * self.gram_linear[i];
            for (g, &xj) in self.gram[i * f..(i + 1) * f].iter().zip(x) {
                row += g * f64::from(xj);
            }
            q += f64::from(xi) * row;
        }
        (1.0 / (q.max(0.0) / self.d_model as f64 + self.norm_eps).sqrt()) as f32
    }

    /// GELU((M·x + m)/σ + k) for the output channels from `start` (u: 0..F,
    /// v: F..2F): the projection one register block of channels at a time
    /// ([`ProjectBlock`]), then GELU over the row (in a pass of its own its constants
    /// stay in registers).
    #[inline(always)]
    fn project(&self, x: &[f32], inv_sigma: f32, start: usize, out: &mut [f32]) {
        for_each_channel_block(
            out,
            &mut ProjectBlock {
                folded: self,
                x,
                inv_sigma,
                start,
            },
        );
        for o in out.iter_mut() {
            *o = gelu_scalar(*o);
        }
    }

    /// The gated output of one sequence for the positions `outputs`.
    #[inline(always)]
    fn sequence(
        &self,
        x: &[f32],
        mask: &[f32],
        outputs: std::ops::Range<usize>,
        scratch: &mut Scratch,
        out: &mut [f32],
    ) {
        let (f_in, ffn) = (self.input_features, self.ffn);
        let Scratch {
            normed,
            u,
            inv_sigma,
        } = scratch;
        for (s, xs) in x.chunks_exact(f_in).enumerate() {
            inv_sigma[s] = self.inverse_sigma(xs);
        }
        let inv_sigma: &[f32] = inv_sigma;
        self.gating.gate(
            mask,
            outputs,
            normed,
            u,
            out,
            #[inline(always)]
            |s, row| self.project(&x[s * f_in..(s + 1) * f_in], inv_sigma[s], ffn, row),
            #[inline(always)]
            |s, row| self.project(&x[s * f_in..(s + 1) * f_in], inv_sigma[s], 0, row),
        );
    }
}

/// [`FoldedFirstBlock::project`] on one block of channels: m + Σ_i M_i·x_i in
/// registers (the same sums in the same order as a pass over the row per input
/// feature), then the scale and offset before the one store.
struct ProjectBlock<'a> {
    folded: &'a FoldedFirstBlock,
    x: &'a [f32],
    inv_sigma: f32,
    start: usize,
}

impl ChannelBlock for ProjectBlock<'_> {
    // Indexed loops over the fixed-size blocks: they vectorise as the GEMM tile does.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    fn block<const W: usize>(&mut self, first: usize, out: &mut [f32; W]) {
        let folded = self.folded;
        let width = 2 * folded.ffn;
        let column0 = self.start + first;
        let mut acc = *block_of::<W>(&folded.projection_scaled_bias, column0);
        for (i, &xi) in self.x.iter().enumerate() {
            let column = block_of::<W>(&folded.projection_t, i * width + column0);
            for j in 0..W {
                acc[j] = column[j].mul_add(xi, acc[j]);
            }
        }
        let offset = block_of::<W>(&folded.projection_offset, column0);
        for j in 0..W {
            out[j] = acc[j] * self.inv_sigma + offset[j];
        }
    }
}

/// Per-task buffers of [`FoldedFirstBlock::sequence`].
struct Scratch {
    /// (S × D_ffn): LN(v) at the valid steps.
    normed: Vec<f32>,
    /// (D_ffn): u at the current output position.
    u: Vec<f32>,
    /// (S)
    inv_sigma: Vec<f32>,
}

/// A rayon worker's buffers for [`FusedEncoderOp`]'s tasks (sized for the largest task).
struct TaskBuffers {
    scratch: Scratch,
    /// (rows × D_ffn): the gated rows of the task's sequences.
    gated: Vec<f32>,
    /// (rows × D): their output projection.
    projected: Vec<f32>,
    a_pack: Vec<f32>,
    /// (D): one position's residual + final norm, before the max-pool.
    row: Vec<f32>,
}

/// The encoder's output after a single gMLP block: LN_final(A·x + c + y).
#[derive(Debug, Clone)]
struct ResidualNorm {
    d_model: usize,
    /// Aᵀ (F_in × D) and c (D).
    input_t: Vec<f32>,
    input_bias: Vec<f32>,
    norm_weight: Vec<f32>,
    norm_bias: Vec<f32>,
    norm_eps: f32,
}

impl ResidualNorm {
    fn new(input: LinearWeights, norm: NormWeights) -> Result<Self> {
        let (d_model, input_features) = input.weight.dims2()?;
        let a = f32_values(input.weight)?;
        let mut input_t = vec![0f32; input_features * d_model];
        for d in 0..d_model {
            for i in 0..input_features {
                input_t[i * d_model + d] = a[d * input_features + i];
            }
        }
        Ok(Self {
            d_model,
            input_t,
            input_bias: match input.bias {
                Some(bias) => f32_values(bias)?,
                None => vec![0.0; d_model],
            },
            norm_weight: f32_values(norm.weight)?,
            norm_bias: f32_values(norm.bias)?,
            norm_eps: norm.eps as f32,
        })
    }

    /// One position: row = LN(y + A·x + c), y + A·x + c one register block of
    /// channels at a time ([`ResidualBlock`]).
    #[inline(always)]
    fn row(&self, y: &[f32], x: &[f32], row: &mut [f32]) {
        for_each_channel_block(
            row,
            &mut ResidualBlock {
                residual: self,
                y,
                x,
            },
        );
        normalize_row(row, &self.norm_weight, &self.norm_bias, self.norm_eps);
    }
}

/// y + c + Σ_i A_i·x_i on one block of channels, in registers (the same order of
/// operations as a pass over the row per input feature).
struct ResidualBlock<'a> {
    residual: &'a ResidualNorm,
    y: &'a [f32],
    x: &'a [f32],
}

impl ChannelBlock for ResidualBlock<'_> {
    // Indexed loops over the fixed-size blocks: they vectorise as the GEMM tile does.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    fn block<const W: usize>(&mut self, first: usize, out: &mut [f32; W]) {
        let d = self.residual.d_model;
        let y = block_of::<W>(self.y, first);
        let bias = block_of::<W>(&self.residual.input_bias, first);
        let mut acc = [0f32; W];
        for j in 0..W {
            acc[j] = y[j] + bias[j];
        }
        for (i, &xi) in self.x.iter().enumerate() {
            let column = block_of::<W>(&self.residual.input_t, i * d + first);
            for j in 0..W {
                acc[j] = column[j].mul_add(xi, acc[j]);
            }
        }
        *out = acc;
    }
}

/// Which positions a fused encoder returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncoderOutput {
    /// (N, S, D)
    All,
    /// (N, D) at one position.
    At(usize),
    /// (N, D), the max over positions.
    MaxPool,
}

/// A whole one-block gMLP encoder, LN_final(h + W_out·SGU(GELU(W_in·LN(h))) + b_out)
/// with h = A·x + c, evaluated per chunk of sequences: the gated rows, their output
/// projection (the tiled GEMM) and the residual + final norm (+ max-pool) stay in
/// per-task buffers, so no (rows × D) intermediate tensor is ever allocated.
#[derive(Debug)]
pub struct FusedEncoder {
    folded: FoldedFirstBlock,
    /// W_out packed for [`gemm_rows`], and b_out.
    output_weight: PackedB,
    output_bias: Vec<f32>,
    residual: ResidualNorm,
}

impl FusedEncoder {
    /// From the encoder's input projection, its single gMLP block and its final norm.
    pub fn new(input: LinearWeights, block: BlockWeights, norm: NormWeights) -> Result<Self> {
        let folded = FoldedFirstBlock::new(input, block)?;
        let (d_model, ffn) = block.channel_out.weight.dims2()?;
        if ffn != folded.ffn || d_model != folded.d_model {
            candle_core::bail!(
                "gMLP output projection ({d_model}, {ffn}) does not match the block"
            );
        }
        let weight = f32_values(block.channel_out.weight)?;
        let output_weight = PackedB::transposed(&weight, ffn);
        Ok(Self {
            folded,
            output_weight,
            output_bias: match block.channel_out.bias {
                Some(bias) => f32_values(bias)?,
                None => vec![0.0; d_model],
            },
            residual: ResidualNorm::new(input, norm)?,
        })
    }

    /// `x`: (N, S, F_in), `mask`: (N, S) → (N, S, D) or (N, D) (see [`EncoderOutput`]).
    pub fn forward(&self, x: &Tensor, mask: &Tensor, output: EncoderOutput) -> Result<Tensor> {
        let (_n, _s, _f) = x.dims3()?;
        let x = x.to_dtype(DType::F32)?.contiguous()?;
        let mask = mask.to_dtype(DType::F32)?.contiguous()?;
        x.apply_op2_no_bwd(
            &mask,
            &FusedEncoderOp {
                encoder: self,
                output,
            },
        )
    }
}

struct FusedEncoderOp<'a> {
    encoder: &'a FusedEncoder,
    output: EncoderOutput,
}

impl CustomOp2 for FusedEncoderOp<'_> {
    fn name(&self) -> &'static str {
        "fused-gmlp-encoder"
    }

    fn cpu_fwd(
        &self,
        x_storage: &CpuStorage,
        x_layout: &Layout,
        mask_storage: &CpuStorage,
        mask_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let FusedEncoder {
            folded,
            output_weight,
            output_bias,
            residual,
        } = self.encoder;
        let x = contiguous_f32(x_storage, x_layout, "gMLP input")?;
        let mask = contiguous_f32(mask_storage, mask_layout, "gMLP mask")?;
        let (n, s_len, f_in) = x_layout.shape().dims3()?;
        if s_len != folded.gating.sequence
            || f_in != folded.input_features
            || mask.len() != n * s_len
        {
            candle_core::bail!(
                "fused gMLP: input ({n}, {s_len}, {f_in}) / mask {} do not match S = {}, F_in = {}",
                mask.len(),
                folded.gating.sequence,
                folded.input_features
            );
        }
        let positions = match self.output {
            EncoderOutput::At(at) if at < s_len => at..at + 1,
            EncoderOutput::At(at) => {
                candle_core::bail!("position {at} outside the sequence of {s_len}")
            }
            EncoderOutput::All | EncoderOutput::MaxPool => 0..s_len,
        };
        let (ffn, d) = (folded.ffn, folded.d_model);
        let per_sequence_out = match self.output {
            EncoderOutput::All => s_len * d,
            EncoderOutput::At(_) | EncoderOutput::MaxPool => d,
        };
        // About 96 rows per task: enough for the GEMM tiles, small enough for L2.
        let chunk = (96 / positions.len()).max(1);
        let mut output = vec![0f32; n * per_sequence_out];
        let task_rows = chunk * positions.len();
        // One set of buffers per rayon worker, reused by its tasks: every value a task
        // reads from them it has written first (a fresh zero-filled set per task was
        // ≈ 0.3 MB of memset per task of nine polylines).
        let task_buffers = || TaskBuffers {
            scratch: Scratch {
                normed: vec![0f32; s_len * ffn],
                u: vec![0f32; ffn],
                inv_sigma: vec![0f32; s_len],
            },
            gated: vec![0f32; task_rows * ffn],
            projected: vec![0f32; task_rows * d],
            a_pack: Vec::new(),
            row: vec![0f32; d],
        };
        output
            .par_chunks_mut(chunk * per_sequence_out)
            .enumerate()
            .for_each_init(task_buffers, |buffers, (task, out_chunk)| {
                with_simd(
                    #[inline(always)]
                    || {
                        let sequences = out_chunk.len() / per_sequence_out;
                        let rows = sequences * positions.len();
                        let TaskBuffers {
                            scratch,
                            gated,
                            projected,
                            a_pack,
                            row,
                        } = buffers;
                        let gated = &mut gated[..rows * ffn];
                        let projected = &mut projected[..rows * d];
                        for (i, gated_rows) in gated.chunks_mut(positions.len() * ffn).enumerate() {
                            let seq = task * chunk + i;
                            folded.sequence(
                                &x[seq * s_len * f_in..(seq + 1) * s_len * f_in],
                                &mask[seq * s_len..(seq + 1) * s_len],
                                positions.clone(),
                                scratch,
                                gated_rows,
                            );
                        }
                        let gated: &[f32] = gated;
                        gemm_rows(
                            |r| &gated[r * ffn..(r + 1) * ffn],
                            rows,
                            output_weight,
                            Some(output_bias),
                            projected,
                            d,
                            0,
                            a_pack,
                        );
                        for (i, out) in out_chunk.chunks_mut(per_sequence_out).enumerate() {
                            let seq = task * chunk + i;
                            let x_seq = &x[seq * s_len * f_in..(seq + 1) * s_len * f_in];
                            let seq_mask = &mask[seq * s_len..(seq + 1) * s_len];
                            let mut pooled_any = false;
                            if self.output == EncoderOutput::MaxPool {
                                out.fill(f32::NEG_INFINITY);
                            }
                            for (slot, s) in positions.clone().enumerate() {
                                let r = i * positions.len() + slot;
                                let y = &projected[r * d..(r + 1) * d];
                                let x_row = &x_seq[s * f_in..(s + 1) * f_in];
                                match self.output {
                                    EncoderOutput::All => {
                                        residual.row(y, x_row, &mut out[s * d..(s + 1) * d])
                                    }
                                    EncoderOutput::At(_) => residual.row(y, x_row, out),
                                    // Max over the valid positions only; NaN propagates
                                    // (f32::max would hide it).
                                    EncoderOutput::MaxPool if seq_mask[s] >= 0.5 => {
                                        pooled_any = true;
                                        residual.row(y, x_row, row);
                                        // max, then NaN where either is NaN (as a
                                        // select of r it compiled to masked stores,
                                        // microcoded on AMD CPUs).
                                        for (o, r) in out.iter_mut().zip(row.iter()) {
                                            let nan = r.is_nan() || o.is_nan();
                                            *o = if nan { f32::NAN } else { o.max(*r) };
                                        }
                                    }
                                    EncoderOutput::MaxPool => {}
                                }
                            }
                            if self.output == EncoderOutput::MaxPool && !pooled_any {
                                out.fill(0.0);
                            }
                        }
                    },
                )
            });
        let shape = match self.output {
            EncoderOutput::All => Shape::from((n, s_len, d)),
            EncoderOutput::At(_) | EncoderOutput::MaxPool => Shape::from((n, d)),
        };
        Ok((CpuStorage::F32(output), shape))
    }
}
