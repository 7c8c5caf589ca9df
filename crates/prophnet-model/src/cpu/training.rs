//! Fused CPU training kernels: candle custom ops whose backward pass is one fused
//! kernel as well, for the element-wise chains that dominate a training step.
//!
//! candle's autograd runs one graph node per primitive op; each node's backward
//! allocates a zero gradient, adds into it, and a broadcast (a bias, a LayerNorm
//! weight) reduces its gradient with a strided scalar loop. A composed LayerNorm is
//! nine nodes, GELU's analytic derivative eleven. Here each is one node:
//!
//! - [`layer_norm`]: (x, γ, β) → LN(x); backward: dx, dγ, dβ in one pass over the rows
//!   (per-task partial sums of dγ/dβ, added at the end);
//! - [`gelu_backward`]: grad ⊙ GELU′(x) (the derivative of [`crate::cpu::activation::gelu`]);
//! - [`linear`]: x·Wᵀ + b (a dense layer) as one node; backward: dx, dW (candle's
//!   GEMM) and db (one column-sum pass);
//! - [`dropout`]: inverted dropout whose backward regenerates the mask from a seed;
//! - [`spatial_gate`] / [`spatial_gate_at`]: the whole gMLP spatial gating unit;
//! - [`masked_max_pool`]: the polyline max-pool (backward through the kept argmax);
//! - [`adam_step`]: the Adam update in one pass.
//!
//! The attention core with its backward is [`crate::cpu::attention::attention_core_train`].
//!
//! Rows are split over rayon tasks and compiled for the CPU's widest SIMD through
//! `pulp`. The composed candle ops stay the reference (`Kernels::NONE`); the tests
//! compare values and finite-difference gradients against them.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

use super::{
    contiguous_f32, count_fast_kernel_call, lane_sum_by, lane_sum_by_pair, with_simd, Kernel,
};

/// Whether the training kernels run on `x` ([`super::runs`] with [`Kernel::Training`]).
pub fn applies(x: &Tensor) -> bool {
    super::runs(Kernel::Training, x)
}

/// Rows per rayon task: about 16k values, so that a task outweighs its scheduling.
fn rows_per_task(width: usize) -> usize {
    ((1 << 14) / width.max(1)).max(1)
}

/// Adds per-task partial sums into `sums` (in task order, so results are the same
/// for the same split of the work).
fn add_partials(partials: Vec<Vec<f32>>, sums: &mut [f32]) {
    for partial in partials {
        for (sum, value) in sums.iter_mut().zip(partial) {
            *sum += value;
        }
    }
}

/// Mean and 1/σ of one row (variance of the centred row, as the reference).
#[inline(always)]
fn row_moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum_by(row, |v| v) / n;
    let variance = lane_sum_by(row, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (variance + eps).sqrt())
}

/// out = LN(x) of one row given its moments: ((x − mean)·inv_std)·γ + β.
#[inline(always)]
fn layer_norm_row(
    x: &[f32],
    (mean, inv_std): (f32, f32),
    gamma: &[f32],
    beta: &[f32],
    out: &mut [f32],
) {
    for (((o, &v), &g), &b) in out.iter_mut().zip(x).zip(gamma).zip(beta) {
        *o = ((v - mean) * inv_std).mul_add(g, b);
    }
}

/// LayerNorm backward of one row given its moments: dx into `grad_x`, dγ and dβ added
/// into `grad_gamma` and `grad_beta`; `scaled` is scratch of the row's width.
#[inline(always)]
fn layer_norm_row_backward(
    x: &[f32],
    (mean, inv_std): (f32, f32),
    grad: &[f32],
    gamma: &[f32],
    grad_x: &mut [f32],
    grad_gamma: &mut [f32],
    grad_beta: &mut [f32],
    scaled: &mut [f32],
) {
    let width = x.len();
    let mut sum_scaled = 0f32;
    let mut dot = 0f32;
    for i in 0..width {
        let x_hat = (x[i] - mean) * inv_std;
        grad_gamma[i] = grad[i].mul_add(x_hat, grad_gamma[i]);
        grad_beta[i] += grad[i];
        scaled[i] = grad[i] * gamma[i];
        sum_scaled += scaled[i];
        dot = scaled[i].mul_add(x_hat, dot);
    }
    let (mean_scaled, mean_dot) = (sum_scaled / width as f32, dot / width as f32);
    for i in 0..width {
        let x_hat = (x[i] - mean) * inv_std;
        grad_x[i] = inv_std * (scaled[i] - mean_scaled - x_hat * mean_dot);
    }
}

fn check_width(what: &str, layout: &Layout, width: usize) -> Result<usize> {
    let dims = layout.dims();
    let last = dims.last().copied().unwrap_or(0);
    if last != width || width == 0 {
        candle_core::bail!(
            "{what}: last dimension {last} does not match the parameter width {width}"
        );
    }
    Ok(layout.shape().elem_count() / width)
}

struct LayerNormOp {
    eps: f32,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "train-layer-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let x = contiguous_f32(xs, xl, "layer norm")?;
        let weight = contiguous_f32(ws, wl, "layer norm weight")?;
        let bias = contiguous_f32(bs, bl, "layer norm bias")?;
        let width = weight.len();
        check_width("layer norm", xl, width)?;
        if bias.len() != width {
            candle_core::bail!("layer norm: bias of {} for width {width}", bias.len());
        }
        let eps = self.eps;
        let mut out = vec![0f32; x.len()];
        let chunk = rows_per_task(width) * width;
        out.par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk))
            .for_each(|(out, x)| {
                with_simd(
                    #[inline(always)]
                    || {
                        for (out, x) in out.chunks_exact_mut(width).zip(x.chunks_exact(width)) {
                            layer_norm_row(x, row_moments(x, eps), weight, bias, out);
                        }
                    },
                )
            });
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let width = weight.dim(0)?;
        let rows = x.elem_count() / width;
        let packed = x.contiguous()?.apply_op3_no_bwd(
            &weight.contiguous()?,
            &grad.contiguous()?,
            &LayerNormBackward { eps: self.eps },
        )?;
        let grad_x = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let grad_weight = packed.get(rows)?;
        let grad_bias = packed.get(rows + 1)?;
        Ok((Some(grad_x), Some(grad_weight), Some(grad_bias)))
    }
}

/// (x, γ, grad) → (rows + 2, width): dx row by row, then dγ, then dβ.
struct LayerNormBackward {
    eps: f32,
}

impl CustomOp3 for LayerNormBackward {
    fn name(&self) -> &'static str {
        "train-layer-norm-backward"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let x = contiguous_f32(xs, xl, "layer norm backward")?;
        let weight = contiguous_f32(ws, wl, "layer norm backward weight")?;
        let grad = contiguous_f32(gs, gl, "layer norm backward gradient")?;
        let width = weight.len();
        let rows = check_width("layer norm backward", xl, width)?;
        if grad.len() != x.len() {
            candle_core::bail!(
                "layer norm backward: gradient of {} values for {}",
                grad.len(),
                x.len()
            );
        }
        let eps = self.eps;
        let mut out = vec![0f32; (rows + 2) * width];
        let (grad_x, sums) = out.split_at_mut(rows * width);
        let chunk = rows_per_task(width) * width;
        let partials: Vec<Vec<f32>> = grad_x
            .par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk))
            .zip(grad.par_chunks(chunk))
            .map(|((grad_x, x), grad)| {
                with_simd(
                    #[inline(always)]
                    || {
                        // [dγ | dβ] of this task's rows, and g ⊙ γ of one row.
                        let mut partial = vec![0f32; 2 * width];
                        let mut scaled = vec![0f32; width];
                        for ((grad_x, x), grad) in grad_x
                            .chunks_exact_mut(width)
                            .zip(x.chunks_exact(width))
                            .zip(grad.chunks_exact(width))
                        {
                            let (grad_weight, grad_bias) = partial.split_at_mut(width);
                            layer_norm_row_backward(
                                x,
                                row_moments(x, eps),
                                grad,
                                weight,
                                grad_x,
                                grad_weight,
                                grad_bias,
                                &mut scaled,
                            );
                        }
                        partial
                    },
                )
            })
            .collect();
        add_partials(partials, sums);
        Ok((CpuStorage::F32(out), Shape::from((rows + 2, width))))
    }
}

/// LayerNorm over the last dimension with one fused kernel forward and backward.
/// `x`: (…, D), `weight`, `bias`: (D).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps: eps as f32 },
    )
}

/// GELU′(x) (tanh form): ½(1 + t) + ½x(1 − t²)·√(2/π)(1 + 3·0.044715·x²),
/// t = tanh(√(2/π)(x + 0.044715x³)).
#[inline(always)]
fn gelu_derivative(x: f32) -> f32 {
    use crate::cpu::activation::{tanh_rational, COEFF, SQRT_2_OVER_PI};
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

/// grad ⊙ GELU′(x) in one pass (the backward of [`crate::cpu::activation::gelu`]).
pub fn gelu_backward(x: &Tensor, grad: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2_no_bwd(&grad.contiguous()?, &GeluBackward)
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

/// Inverted dropout with probability `p` in [0, 1) and a fresh random mask.
pub fn dropout(x: &Tensor, p: f32) -> Result<Tensor> {
    dropout_seeded(x, p, rand::random())
}

/// [`dropout`] with the mask given by `seed` (the same seed, the same mask).
pub fn dropout_seeded(x: &Tensor, p: f32, seed: u64) -> Result<Tensor> {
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

/// `y = x·Wᵀ + b` for `x` (…, in), `W` (out, in), `b` (out) as one graph node:
/// forward on the tiled GEMM of [`crate::cpu::matmul`] over rayon row blocks; backward
/// dx = g·W and dW = gᵀ·x on candle's GEMM and db = Σ_rows g in one pass. (As
/// candle ops a dense layer is a reshape, a transpose, a matmul and a bias add, each
/// with its own zero-filled gradient buffer in backward.)
struct Linear;

/// Rows per rayon task of the forward GEMM (a multiple of its 12-row tile).
const LINEAR_ROWS_PER_TASK: usize = 96;

fn linear_dims(x: &Shape, w: &Shape) -> Result<(usize, usize, usize)> {
    let (out, input) = w.dims2()?;
    let last = x.dims().last().copied().unwrap_or(0);
    if last != input || input == 0 {
        candle_core::bail!("linear: input width {last} does not match the weight ({out}, {input})");
    }
    Ok((x.elem_count() / input, input, out))
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "train-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let x = contiguous_f32(xs, xl, "linear")?;
        let weight = contiguous_f32(ws, wl, "linear weight")?;
        let bias = contiguous_f32(bs, bl, "linear bias")?;
        let (rows, input, out) = linear_dims(xl.shape(), wl.shape())?;
        if bias.len() != out {
            candle_core::bail!("linear: bias of {} for {out} outputs", bias.len());
        }
        let mut packed = super::matmul::PackedB::default();
        packed.pack_transposed(weight.chunks_exact(input), input);
        let mut y = vec![0f32; rows * out];
        y.par_chunks_mut(LINEAR_ROWS_PER_TASK * out)
            .zip(x.par_chunks(LINEAR_ROWS_PER_TASK * input))
            .for_each_init(Vec::new, |a_pack, (y, x)| {
                with_simd(
                    #[inline(always)]
                    || {
                        super::matmul::gemm_rows(
                            |r| &x[r * input..(r + 1) * input],
                            x.len() / input,
                            &packed,
                            Some(bias),
                            y,
                            out,
                            0,
                            a_pack,
                        )
                    },
                )
            });
        let mut dims = xl.dims().to_vec();
        *dims.last_mut().expect("rank ≥ 1") = out;
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, input, out) = linear_dims(x.shape(), weight.shape())?;
        let grad = grad.detach().contiguous()?.reshape((rows, out))?;
        let x2 = x.detach().reshape((rows, input))?;
        let grad_x = grad.matmul(&weight.detach())?.reshape(x.shape())?;
        let grad_w = grad.t()?.matmul(&x2)?;
        let grad_b = grad.apply_op1_no_bwd(&ColumnSums)?;
        Ok((Some(grad_x), Some(grad_w), Some(grad_b)))
    }
}

/// (…, W) → (W): the sum over all leading dimensions in one pass (candle reduces a
/// leading dimension with a strided scalar loop).
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "train-column-sums"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let values = contiguous_f32(storage, layout, "column sums")?;
        let width = layout.dims().last().copied().unwrap_or(0);
        if width == 0 {
            candle_core::bail!("column sums of an empty tensor");
        }
        let chunk = rows_per_task(width) * width;
        let partials: Vec<Vec<f32>> = values
            .par_chunks(chunk)
            .map(|rows| {
                with_simd(
                    #[inline(always)]
                    || {
                        let mut sums = vec![0f32; width];
                        for row in rows.chunks_exact(width) {
                            for (s, &v) in sums.iter_mut().zip(row) {
                                *s += v;
                            }
                        }
                        sums
                    },
                )
            })
            .collect();
        let mut sums = vec![0f32; width];
        add_partials(partials, &mut sums);
        Ok((CpuStorage::F32(sums), Shape::from(width)))
    }
}

/// A dense layer with bias as one op with a fused backward: `x` (…, in), `weight`
/// (out, in), `bias` (out) → (…, out).
pub fn linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, Linear)
}

/// The gMLP spatial gating unit in one op: u ⊙ (W_masked · LN(v) + b) at every
/// position (N, S, F) or at one (N, F). `params` is [W (S·S) | b (S) | γ (F) | β (F)]
/// flattened; the mask (N, S) is a constant of the op (masked steps' columns of W
/// are multiplied by the mask). u and v come either together, z = [u | v]
/// (N, S, 2F), or apart — u (N, F) at the one output position and v (N, S, F) —
/// so that where one position is read the u half of the channel projection is
/// computed there only.
struct SpatialGate {
    mask: Vec<f32>,
    sequence: usize,
    ffn: usize,
    at: Option<usize>,
    eps: f32,
}

/// One sequence's u and v rows, in either input layout.
#[derive(Clone, Copy)]
struct GateRows<'a> {
    u: &'a [f32],
    v: &'a [f32],
    /// Row stride and column offset of u and v; `u_first`: the position of u's row 0.
    u_stride: usize,
    v_stride: usize,
    v_offset: usize,
    u_first: usize,
    ffn: usize,
}

impl<'a> GateRows<'a> {
    /// z = [u | v] (S × 2F).
    fn combined(z: &'a [f32], ffn: usize) -> Self {
        Self {
            u: z,
            v: z,
            u_stride: 2 * ffn,
            v_stride: 2 * ffn,
            v_offset: ffn,
            u_first: 0,
            ffn,
        }
    }

    /// u (1 × F) at position `at`, v (S × F).
    fn split(u: &'a [f32], v: &'a [f32], at: usize, ffn: usize) -> Self {
        Self {
            u,
            v,
            u_stride: ffn,
            v_stride: ffn,
            v_offset: 0,
            u_first: at,
            ffn,
        }
    }

    #[inline(always)]
    fn u(&self, s: usize) -> &'a [f32] {
        let start = (s - self.u_first) * self.u_stride;
        &self.u[start..start + self.ffn]
    }

    #[inline(always)]
    fn v(&self, t: usize) -> &'a [f32] {
        let start = t * self.v_stride + self.v_offset;
        &self.v[start..start + self.ffn]
    }
}

/// The parameters, split out of the flat `params`.
struct GateParams<'a> {
    weight: &'a [f32],
    bias: &'a [f32],
    gamma: &'a [f32],
    beta: &'a [f32],
}

/// Per-task scratch of the backward pass.
struct GateScratch {
    normed: Vec<f32>,
    moments: Vec<(f32, f32)>,
    mixed: Vec<f32>,
    grad_mixed: Vec<f32>,
    grad_normed: Vec<f32>,
    scaled: Vec<f32>,
    /// dL/du at the output positions and dL/dv at every step of one sequence.
    grad_u: Vec<f32>,
    grad_v: Vec<f32>,
}

impl SpatialGate {
    /// The output positions.
    fn positions(&self) -> std::ops::Range<usize> {
        match self.at {
            Some(at) => at..at + 1,
            None => 0..self.sequence,
        }
    }

    fn params<'a>(&self, params: &'a [f32]) -> Result<GateParams<'a>> {
        let (s, f) = (self.sequence, self.ffn);
        if params.len() != s * s + s + 2 * f {
            candle_core::bail!(
                "spatial gate: {} parameters for S = {s}, D_ffn = {f}",
                params.len()
            );
        }
        let (weight, rest) = params.split_at(s * s);
        let (bias, rest) = rest.split_at(s);
        let (gamma, beta) = rest.split_at(f);
        Ok(GateParams {
            weight,
            bias,
            gamma,
            beta,
        })
    }

    /// The number of sequences, checking the inputs' shapes.
    fn sequences(&self, v: &Layout, width: usize, u: Option<&Layout>) -> Result<usize> {
        let (s, f) = (self.sequence, self.ffn);
        let dims = v.dims();
        if dims.len() != 3 || dims[1] != s || dims[2] != width {
            candle_core::bail!(
                "spatial gate: input {dims:?} does not match S = {s}, width {width}"
            );
        }
        if let Some(u) = u {
            if u.dims() != [dims[0], f] {
                candle_core::bail!("spatial gate: u {:?} for v {dims:?}", u.dims());
            }
        }
        if self.mask.len() != dims[0] * s {
            candle_core::bail!(
                "spatial gate: mask of {} values for {dims:?}",
                self.mask.len()
            );
        }
        Ok(dims[0])
    }

    /// LN(v) of one sequence into `normed` (S × F), and each step's (mean, 1/σ).
    #[inline(always)]
    fn normalize(
        &self,
        rows: GateRows,
        p: &GateParams,
        normed: &mut [f32],
        moments: &mut [(f32, f32)],
    ) {
        let f = self.ffn;
        for (t, (out, moment)) in normed
            .chunks_exact_mut(f)
            .zip(moments.iter_mut())
            .enumerate()
        {
            let v = rows.v(t);
            *moment = row_moments(v, self.eps);
            layer_norm_row(v, *moment, p.gamma, p.beta, out);
        }
    }

    /// mixed_s = Σ_t W[s, t]·m_t·LN(v)_t + b_s for the output position `s`.
    #[inline(always)]
    fn mix(&self, p: &GateParams, mask: &[f32], normed: &[f32], s: usize, mixed: &mut [f32]) {
        let (len, f) = (self.sequence, self.ffn);
        mixed.fill(p.bias[s]);
        for t in 0..len {
            let w = p.weight[s * len + t] * mask[t];
            if w == 0.0 {
                continue;
            }
            for (m, &v) in mixed.iter_mut().zip(&normed[t * f..(t + 1) * f]) {
                *m = w.mul_add(v, *m);
            }
        }
    }

    /// The forward pass of one sequence into `out` (outputs × F).
    #[inline(always)]
    fn forward_sequence(
        &self,
        rows: GateRows,
        p: &GateParams,
        mask: &[f32],
        out: &mut [f32],
        normed: &mut [f32],
        moments: &mut [(f32, f32)],
    ) {
        let f = self.ffn;
        self.normalize(rows, p, normed, moments);
        for (s, out) in self.positions().zip(out.chunks_exact_mut(f)) {
            self.mix(p, mask, normed, s, out);
            for (o, &u) in out.iter_mut().zip(rows.u(s)) {
                *o *= u;
            }
        }
    }

    /// The forward pass of `n` sequences (rows of sequence `i`: `rows(i)`), in parallel.
    fn forward_all<'a>(
        &self,
        n: usize,
        p: &GateParams,
        rows: impl Fn(usize) -> GateRows<'a> + Sync,
    ) -> Vec<f32> {
        let (len, f) = (self.sequence, self.ffn);
        let outputs = self.positions().len();
        let mut out = vec![0f32; n * outputs * f];
        out.par_chunks_mut(outputs * f).enumerate().for_each_init(
            || (vec![0f32; len * f], vec![(0f32, 0f32); len]),
            |(normed, moments), (i, out)| {
                let mask = &self.mask[i * len..(i + 1) * len];
                with_simd(
                    #[inline(always)]
                    || self.forward_sequence(rows(i), p, mask, out, normed, moments),
                )
            },
        );
        out
    }

    fn scratch(&self) -> GateScratch {
        let (len, f) = (self.sequence, self.ffn);
        GateScratch {
            normed: vec![0f32; len * f],
            moments: vec![(0f32, 0f32); len],
            mixed: vec![0f32; f],
            grad_mixed: vec![0f32; f],
            grad_normed: vec![0f32; len * f],
            scaled: vec![0f32; f],
            grad_u: vec![0f32; self.positions().len() * f],
            grad_v: vec![0f32; len * f],
        }
    }

    /// The backward pass of one sequence: `scratch.grad_u`, `scratch.grad_v`, and the
    /// parameter gradients added into `partial` ([dW | db | dγ | dβ]).
    #[inline(always)]
    fn backward_sequence(
        &self,
        rows: GateRows,
        p: &GateParams,
        mask: &[f32],
        grad: &[f32],
        partial: &mut [f32],
        scratch: &mut GateScratch,
    ) {
        let (len, f) = (self.sequence, self.ffn);
        let GateScratch {
            normed,
            moments,
            mixed,
            grad_mixed,
            grad_normed,
            scaled,
            grad_u,
            grad_v,
        } = scratch;
        self.normalize(rows, p, normed, moments);
        grad_normed.fill(0.0);
        let (grad_weight, rest) = partial.split_at_mut(len * len);
        let (grad_bias, grad_norm) = rest.split_at_mut(len);
        for ((s, grad), grad_u) in self
            .positions()
            .zip(grad.chunks_exact(f))
            .zip(grad_u.chunks_exact_mut(f))
        {
            self.mix(p, mask, normed, s, mixed);
            let u = rows.u(s);
            let mut bias_sum = 0f32;
            for i in 0..f {
                grad_u[i] = grad[i] * mixed[i];
                grad_mixed[i] = grad[i] * u[i];
                bias_sum += grad_mixed[i];
            }
            grad_bias[s] += bias_sum;
            for t in 0..len {
                if mask[t] == 0.0 {
                    continue;
                }
                let dot = lane_sum_by_pair(grad_mixed, &normed[t * f..(t + 1) * f]);
                grad_weight[s * len + t] += mask[t] * dot;
                let w = p.weight[s * len + t] * mask[t];
                for (g, &d) in grad_normed[t * f..(t + 1) * f]
                    .iter_mut()
                    .zip(grad_mixed.iter())
                {
                    *g = w.mul_add(d, *g);
                }
            }
        }
        // LayerNorm backward of each step's v row.
        let (grad_gamma, grad_beta) = grad_norm.split_at_mut(f);
        for t in 0..len {
            layer_norm_row_backward(
                rows.v(t),
                moments[t],
                &grad_normed[t * f..(t + 1) * f],
                p.gamma,
                &mut grad_v[t * f..(t + 1) * f],
                grad_gamma,
                grad_beta,
                scaled,
            );
        }
    }

    fn output_shape(&self, n: usize) -> Shape {
        match self.at {
            Some(_) => Shape::from((n, self.ffn)),
            None => Shape::from((n, self.sequence, self.ffn)),
        }
    }

    /// Sequences per backward task: enough work to outweigh a task's partial sums.
    fn per_task(&self) -> usize {
        (4096 / (self.sequence * self.ffn).max(1)).max(1)
    }
}

/// u and v together: (z, params) → output.
impl CustomOp2 for SpatialGate {
    fn name(&self) -> &'static str {
        "train-spatial-gate"
    }

    fn cpu_fwd(
        &self,
        zs: &CpuStorage,
        zl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let z = contiguous_f32(zs, zl, "spatial gate")?;
        let p = self.params(contiguous_f32(ps, pl, "spatial gate parameters")?)?;
        let (len, f) = (self.sequence, self.ffn);
        let n = self.sequences(zl, 2 * f, None)?;
        let out = self.forward_all(n, &p, |i| {
            GateRows::combined(&z[i * len * 2 * f..(i + 1) * len * 2 * f], f)
        });
        Ok((CpuStorage::F32(out), self.output_shape(n)))
    }

    fn bwd(
        &self,
        z: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = z.contiguous()?.apply_op3_no_bwd(
            &params.contiguous()?,
            &grad.contiguous()?,
            &SpatialGateBackward(self),
        )?;
        let values = z.elem_count();
        let grad_z = packed.narrow(0, 0, values)?.reshape(z.shape())?;
        let grad_params = packed.narrow(0, values, params.elem_count())?;
        Ok((Some(grad_z), Some(grad_params)))
    }
}

/// u apart: (u, v, params) → output at `at`.
impl CustomOp3 for SpatialGate {
    fn name(&self) -> &'static str {
        "train-spatial-gate-at"
    }

    fn cpu_fwd(
        &self,
        us: &CpuStorage,
        ul: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let u = contiguous_f32(us, ul, "spatial gate u")?;
        let v = contiguous_f32(vs, vl, "spatial gate v")?;
        let p = self.params(contiguous_f32(ps, pl, "spatial gate parameters")?)?;
        let (len, f) = (self.sequence, self.ffn);
        let n = self.sequences(vl, f, Some(ul))?;
        let Some(at) = self.at else {
            candle_core::bail!("spatial gate: u apart needs an output position");
        };
        let out = self.forward_all(n, &p, |i| {
            GateRows::split(
                &u[i * f..(i + 1) * f],
                &v[i * len * f..(i + 1) * len * f],
                at,
                f,
            )
        });
        Ok((CpuStorage::F32(out), self.output_shape(n)))
    }

    fn bwd(
        &self,
        u: &Tensor,
        v: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let u_v = Tensor::cat(&[&u.detach().flatten_all()?, &v.detach().flatten_all()?], 0)?;
        let packed = u_v.apply_op3_no_bwd(
            &params.contiguous()?,
            &grad.contiguous()?,
            &SpatialGateBackward(self),
        )?;
        let (u_len, v_len) = (u.elem_count(), v.elem_count());
        let grad_u = packed.narrow(0, 0, u_len)?.reshape(u.shape())?;
        let grad_v = packed.narrow(0, u_len, v_len)?.reshape(v.shape())?;
        let grad_params = packed.narrow(0, u_len + v_len, params.elem_count())?;
        Ok((Some(grad_u), Some(grad_v), Some(grad_params)))
    }
}

/// (inputs, params, grad) → [d inputs | dparams] flattened. The inputs are z
/// (N, S, 2F) for u and v together, or [u (N·F) | v (N·S·F)] flattened for u apart
/// (`at` set and the length tells which).
struct SpatialGateBackward<'a>(&'a SpatialGate);

impl CustomOp3 for SpatialGateBackward<'_> {
    fn name(&self) -> &'static str {
        "train-spatial-gate-backward"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let gate = self.0;
        let inputs = contiguous_f32(xs, xl, "spatial gate backward")?;
        let params = contiguous_f32(ps, pl, "spatial gate backward parameters")?;
        let p = gate.params(params)?;
        let grad = contiguous_f32(gs, gl, "spatial gate backward gradient")?;
        let (len, f) = (gate.sequence, gate.ffn);
        let outputs = gate.positions().len();
        let n = gate.mask.len() / len;
        if grad.len() != n * outputs * f {
            candle_core::bail!(
                "spatial gate backward: gradient of {} values for {n} sequences",
                grad.len()
            );
        }
        let combined = inputs.len() == n * len * 2 * f;
        let split = gate.at.is_some() && inputs.len() == n * f + n * len * f;
        if !combined && !split {
            candle_core::bail!(
                "spatial gate backward: {} input values for {n} sequences",
                inputs.len()
            );
        }
        let mut out = vec![0f32; inputs.len() + params.len()];
        let (grad_inputs, grad_params) = out.split_at_mut(inputs.len());
        let per_task = gate.per_task();
        let partials: Vec<Vec<f32>> = if combined {
            grad_inputs
                .par_chunks_mut(per_task * len * 2 * f)
                .zip(inputs.par_chunks(per_task * len * 2 * f))
                .zip(grad.par_chunks(per_task * outputs * f))
                .zip(gate.mask.par_chunks(per_task * len))
                .map(|(((grad_z, z), grad), mask)| {
                    with_simd(
                        #[inline(always)]
                        || {
                            let mut partial = vec![0f32; params.len()];
                            let mut scratch = gate.scratch();
                            for (((grad_z, z), grad), mask) in grad_z
                                .chunks_exact_mut(len * 2 * f)
                                .zip(z.chunks_exact(len * 2 * f))
                                .zip(grad.chunks_exact(outputs * f))
                                .zip(mask.chunks_exact(len))
                            {
                                gate.backward_sequence(
                                    GateRows::combined(z, f),
                                    &p,
                                    mask,
                                    grad,
                                    &mut partial,
                                    &mut scratch,
                                );
                                for (s, grad_u) in
                                    gate.positions().zip(scratch.grad_u.chunks_exact(f))
                                {
                                    grad_z[s * 2 * f..s * 2 * f + f].copy_from_slice(grad_u);
                                }
                                for (t, grad_v) in scratch.grad_v.chunks_exact(f).enumerate() {
                                    grad_z[t * 2 * f + f..(t + 1) * 2 * f].copy_from_slice(grad_v);
                                }
                            }
                            partial
                        },
                    )
                })
                .collect()
        } else {
            let at = gate.at.expect("split inputs have a position");
            let (u, v) = inputs.split_at(n * f);
            let (grad_u_all, grad_v_all) = grad_inputs.split_at_mut(n * f);
            grad_u_all
                .par_chunks_mut(per_task * f)
                .zip(grad_v_all.par_chunks_mut(per_task * len * f))
                .zip(
                    u.par_chunks(per_task * f)
                        .zip(v.par_chunks(per_task * len * f)),
                )
                .zip(
                    grad.par_chunks(per_task * f)
                        .zip(gate.mask.par_chunks(per_task * len)),
                )
                .map(|(((grad_u, grad_v), (u, v)), (grad, mask))| {
                    with_simd(
                        #[inline(always)]
                        || {
                            let mut partial = vec![0f32; params.len()];
                            let mut scratch = gate.scratch();
                            for (((grad_u, grad_v), (u, v)), (grad, mask)) in grad_u
                                .chunks_exact_mut(f)
                                .zip(grad_v.chunks_exact_mut(len * f))
                                .zip(u.chunks_exact(f).zip(v.chunks_exact(len * f)))
                                .zip(grad.chunks_exact(f).zip(mask.chunks_exact(len)))
                            {
                                gate.backward_sequence(
                                    GateRows::split(u, v, at, f),
                                    &p,
                                    mask,
                                    grad,
                                    &mut partial,
                                    &mut scratch,
                                );
                                grad_u.copy_from_slice(&scratch.grad_u);
                                grad_v.copy_from_slice(&scratch.grad_v);
                            }
                            partial
                        },
                    )
                })
                .collect()
        };
        add_partials(partials, grad_params);
        let total = out.len();
        Ok((CpuStorage::F32(out), Shape::from(total)))
    }
}

/// The whole spatial gating unit as one op with a fused backward: `z` (N, S, 2F)
/// = [u | v], `mask` (N, S), the unit's parameters → u ⊙ (W_masked·LN(v) + b):
/// (N, S, F), or (N, F) at position `at` only.
pub fn spatial_gate(
    z: &Tensor,
    mask: &Tensor,
    weights: super::GatingWeights,
    at: Option<usize>,
) -> Result<Tensor> {
    let (n, s, width) = z.dims3()?;
    let gate = spatial_gate_op(weights, mask, n, s, width / 2, at)?;
    z.contiguous()?.apply_op2(&gate_params(weights)?, gate)
}

/// [`spatial_gate`] at position `at` with u apart: `u` (N, F) — the u half of the
/// channel projection at `at` only — and `v` (N, S, F) → (N, F).
pub fn spatial_gate_at(
    u: &Tensor,
    v: &Tensor,
    mask: &Tensor,
    weights: super::GatingWeights,
    at: usize,
) -> Result<Tensor> {
    let (n, s, f) = v.dims3()?;
    let gate = spatial_gate_op(weights, mask, n, s, f, Some(at))?;
    u.contiguous()?
        .apply_op3(&v.contiguous()?, &gate_params(weights)?, gate)
}

/// [W | b | γ | β] flattened (a graph node: its gradient splits back to the four).
fn gate_params(weights: super::GatingWeights) -> Result<Tensor> {
    Tensor::cat(
        &[
            &weights.spatial_weight.flatten_all()?,
            weights.spatial_bias,
            weights.norm.weight,
            weights.norm.bias,
        ],
        0,
    )
}

fn spatial_gate_op(
    weights: super::GatingWeights,
    mask: &Tensor,
    n: usize,
    s: usize,
    ffn: usize,
    at: Option<usize>,
) -> Result<SpatialGate> {
    let mask = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    if mask.len() != n * s {
        candle_core::bail!("spatial gate: mask of {} values for ({n}, {s})", mask.len());
    }
    if at.is_some_and(|at| at >= s) {
        candle_core::bail!("spatial gate: position {at:?} outside S = {s}");
    }
    if weights.norm.weight.dims1()? != ffn || weights.spatial_weight.dims2()? != (s, s) {
        candle_core::bail!("spatial gate: parameters do not match S = {s}, D_ffn = {ffn}");
    }
    Ok(SpatialGate {
        mask,
        sequence: s,
        ffn,
        at,
        eps: weights.norm.eps as f32,
    })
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
pub fn masked_max_pool(h: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let mask = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    h.contiguous()?.apply_op1(MaskedMaxPool {
        mask,
        argmax: std::sync::Mutex::new(Vec::new()),
    })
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
    use candle_core::{Device, Var};

    /// Central finite differences of `loss(x)` along every coordinate of `x`
    /// (f64 on the host, evaluated through `f32` tensors).
    fn finite_difference(x: &[f32], shape: &[usize], loss: &dyn Fn(&Tensor) -> f64) -> Vec<f64> {
        let h = 1e-2f32;
        (0..x.len())
            .map(|i| {
                let mut plus = x.to_vec();
                plus[i] += h;
                let mut minus = x.to_vec();
                minus[i] -= h;
                let at = |v: Vec<f32>| loss(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap());
                (at(plus) - at(minus)) / (2.0 * f64::from(h))
            })
            .collect()
    }

    fn weighted_sum(y: &Tensor, probe: &Tensor) -> f64 {
        (y * probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    fn assert_close(what: &str, analytic: &[f32], numeric: &[f64], tolerance: f64) {
        assert_eq!(analytic.len(), numeric.len(), "{what}: lengths");
        for (i, (&a, &n)) in analytic.iter().zip(numeric).enumerate() {
            let error = (f64::from(a) - n).abs();
            assert!(
                error <= tolerance * (1.0 + n.abs()),
                "{what}[{i}]: analytic {a} vs finite difference {n}"
            );
        }
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn skip_without_fma(name: &str) -> bool {
        if !crate::cpu::fast_kernels_available() {
            eprintln!("SKIPPED {name}: this CPU has no FMA, so the training kernels never run");
            return true;
        }
        false
    }

    #[test]
    fn layer_norm_matches_the_reference_and_finite_differences() {
        if skip_without_fma("layer_norm_matches_the_reference_and_finite_differences") {
            return;
        }
        let device = Device::Cpu;
        let (rows, width) = (7, 12);
        let x = Tensor::randn(0.5f32, 2.0, (rows, width), &device).unwrap();
        let weight = Tensor::randn(1f32, 0.5, width, &device).unwrap();
        let bias = Tensor::randn(0f32, 0.5, width, &device).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (rows, width), &device).unwrap();
        let reference = crate::norm::LayerNorm {
            weight: weight.clone(),
            bias: bias.clone(),
            eps: 1e-5,
        };
        let before = crate::cpu::fast_kernel_calls();
        let fused = layer_norm(&x, &weight, &bias, 1e-5).unwrap();
        assert!(
            crate::cpu::fast_kernel_calls() > before,
            "the kernel did not run"
        );
        let composed = candle_core::Module::forward(&reference, &x).unwrap();
        assert!(crate::compare::max_abs_diff(&fused, &composed).unwrap() < 1e-5);

        let (xv, wv, bv) = (
            Var::from_tensor(&x).unwrap(),
            Var::from_tensor(&weight).unwrap(),
            Var::from_tensor(&bias).unwrap(),
        );
        let out = layer_norm(xv.as_tensor(), wv.as_tensor(), bv.as_tensor(), 1e-5).unwrap();
        let grads = (out * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let loss_x =
            |x: &Tensor| weighted_sum(&layer_norm(x, &weight, &bias, 1e-5).unwrap(), &probe);
        let loss_w = |w: &Tensor| weighted_sum(&layer_norm(&x, w, &bias, 1e-5).unwrap(), &probe);
        let loss_b = |b: &Tensor| weighted_sum(&layer_norm(&x, &weight, b, 1e-5).unwrap(), &probe);
        for (what, var, loss, shape) in [
            (
                "dx",
                &xv,
                &loss_x as &dyn Fn(&Tensor) -> f64,
                vec![rows, width],
            ),
            ("dγ", &wv, &loss_w, vec![width]),
            ("dβ", &bv, &loss_b, vec![width]),
        ] {
            let analytic = values(grads.get(var.as_tensor()).unwrap());
            let numeric = finite_difference(&values(var.as_tensor()), &shape, loss);
            assert_close(what, &analytic, &numeric, 2e-2);
        }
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
            weighted_sum(&crate::cpu::activation::gelu(x).unwrap(), &probe)
        });
        assert_close("GELU′", &analytic, &numeric, 1e-2);
    }

    #[test]
    fn linear_matches_candle_and_finite_differences() {
        if skip_without_fma("linear_matches_candle_and_finite_differences") {
            return;
        }
        let device = Device::Cpu;
        // Small (finite differences) and large (the multi-threaded GEMM).
        for (lead, input, out, check_numeric) in [((2, 7), 5, 3, true), ((6, 50), 40, 30, false)] {
            let x = Tensor::randn(0f32, 1.0, (lead.0, lead.1, input), &device).unwrap();
            let weight = Tensor::randn(0f32, 0.5, (out, input), &device).unwrap();
            let bias = Tensor::randn(0f32, 0.5, out, &device).unwrap();
            let probe = Tensor::randn(0f32, 1.0, (lead.0, lead.1, out), &device).unwrap();
            let vars: Vec<Var> = [&x, &weight, &bias]
                .iter()
                .map(|t| Var::from_tensor(t).unwrap())
                .collect();
            let fused = linear(
                vars[0].as_tensor(),
                vars[1].as_tensor(),
                vars[2].as_tensor(),
            )
            .unwrap();
            let candle = candle_nn::Linear::new(
                vars[1].as_tensor().clone(),
                Some(vars[2].as_tensor().clone()),
            );
            let reference = candle_core::Module::forward(&candle, vars[0].as_tensor()).unwrap();
            assert!(crate::compare::max_abs_diff(&fused, &reference).unwrap() < 1e-4);
            let grads = (fused * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let expected = (reference * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let inputs = [&x, &weight, &bias];
            for (which, (name, var)) in ["dx", "dW", "db"].iter().zip(&vars).enumerate() {
                let got = grads.get(var.as_tensor()).unwrap();
                let want = expected.get(var.as_tensor()).unwrap();
                let diff = crate::compare::max_abs_diff(got, want).unwrap();
                assert!(diff < 1e-3, "{name}: {diff} from candle's autograd");
                if check_numeric {
                    let loss = |t: &Tensor| {
                        let mut args = inputs;
                        args[which] = t;
                        weighted_sum(&linear(args[0], args[1], args[2]).unwrap(), &probe)
                    };
                    let numeric =
                        finite_difference(&values(inputs[which]), inputs[which].dims(), &loss);
                    assert_close(name, &values(got), &numeric, 1e-2);
                }
            }
        }
    }

    #[test]
    fn dropout_keeps_the_expected_share_and_its_gradient_is_the_mask() {
        let device = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (64, 1000), &device).unwrap();
        let p = 0.25f32;
        let y = dropout_seeded(&x, p, 7).unwrap();
        let (xs, ys) = (values(&x), values(&y));
        let kept = ys.iter().filter(|&&v| v != 0.0).count() as f64 / ys.len() as f64;
        assert!((kept - 0.75).abs() < 0.01, "kept {kept}");
        for (&a, &b) in xs.iter().zip(&ys) {
            assert!(b == 0.0 || (b - a / (1.0 - p)).abs() <= 1e-6 * a.abs().max(1.0));
        }
        // The same seed gives the same mask, another seed another one.
        assert_eq!(values(&dropout_seeded(&x, p, 7).unwrap()), ys);
        assert_ne!(values(&dropout_seeded(&x, p, 8).unwrap()), ys);
        // No dropout at p = 0; the gradient is the mask times 1/(1 − p) (finite
        // differences of a fixed mask are exact up to rounding).
        assert_eq!(values(&dropout_seeded(&x, 0.0, 7).unwrap()), xs);
        let small = Tensor::randn(0f32, 1.0, (3, 7), &device).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (3, 7), &device).unwrap();
        let var = Var::from_tensor(&small).unwrap();
        let grads = (dropout_seeded(var.as_tensor(), 0.5, 3).unwrap() * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let analytic = values(grads.get(var.as_tensor()).unwrap());
        let numeric = finite_difference(&values(&small), &[3, 7], &|x| {
            weighted_sum(&dropout_seeded(x, 0.5, 3).unwrap(), &probe)
        });
        assert_close("dx", &analytic, &numeric, 1e-3);
        assert!(dropout_seeded(&small, 1.0, 3).is_err());
    }

    /// The composed attention core the fused training op replaces: heads split,
    /// scaled scores, −1e9 on padded keys, softmax, weighted values, heads merged.
    fn reference_attention(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
        heads: usize,
    ) -> Tensor {
        let (n, s_q, d) = q.dims3().unwrap();
        let head_dim = d / heads;
        let split = |x: &Tensor| {
            let s = x.dim(1).unwrap();
            x.reshape((n, s, heads, head_dim))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let q = (split(q) / (head_dim as f64).sqrt()).unwrap();
        let mut scores = q.matmul(&split(k).t().unwrap()).unwrap();
        if let Some(mask) = mask {
            scores = crate::attention::mask_scores(&scores, mask).unwrap();
        }
        candle_nn::ops::softmax(&scores, candle_core::D::Minus1)
            .unwrap()
            .matmul(&split(v))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((n, s_q, d))
            .unwrap()
    }

    /// Gradients of Σ probe ⊙ attention(q, k, v) with respect to q, k and v.
    fn attention_grads(
        attention: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
        inputs: [&Tensor; 3],
        probe: &Tensor,
    ) -> Vec<Vec<f32>> {
        let vars = inputs.map(|x| Var::from_tensor(x).unwrap());
        let out = attention(
            vars[0].as_tensor(),
            vars[1].as_tensor(),
            vars[2].as_tensor(),
        );
        let grads = (out * probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        vars.iter()
            .map(|var| values(grads.get(var.as_tensor()).unwrap()))
            .collect()
    }

    #[test]
    fn attention_core_matches_the_reference_and_finite_differences() {
        if skip_without_fma("attention_core_matches_the_reference_and_finite_differences") {
            return;
        }
        let device = Device::Cpu;
        // Agent 1 has one valid key, agent 2 none (uniform weights: no gradient for q
        // and k), agent 3 keys at 0.7 (valid) and 0.3 (padded). The large case spans
        // several GEMM tiles (12 rows × 32 columns).
        for (n, s_q, s_k, d, heads) in [(4, 3, 5, 8, 2), (4, 1, 5, 8, 2), (4, 30, 40, 32, 4)] {
            let pattern = [
                vec![1f32; s_k],
                (0..s_k).map(|j| f32::from(j == 2)).collect::<Vec<_>>(),
                vec![0f32; s_k],
                (0..s_k)
                    .map(|j| [1., 0.7, 0.3, 1., 0.][j % 5])
                    .collect::<Vec<_>>(),
            ];
            let mask = Tensor::new(pattern.concat(), &device)
                .unwrap()
                .reshape((n, s_k))
                .unwrap();
            let q = Tensor::randn(0f32, 1.0, (n, s_q, d), &device).unwrap();
            let k = Tensor::randn(0f32, 1.0, (n, s_k, d), &device).unwrap();
            let v = Tensor::randn(0f32, 1.0, (n, s_k, d), &device).unwrap();
            let probe = Tensor::randn(0f32, 1.0, (n, s_q, d), &device).unwrap();
            for mask in [Some(&mask), None] {
                let fused = |q: &Tensor, k: &Tensor, v: &Tensor| {
                    crate::cpu::attention::attention_core_train(q, k, v, mask, heads).unwrap()
                };
                let reference = |q: &Tensor, k: &Tensor, v: &Tensor| {
                    crate::cpu::with_reference_path(|| reference_attention(q, k, v, mask, heads))
                };
                let diff = crate::compare::max_abs_diff(&fused(&q, &k, &v), &reference(&q, &k, &v))
                    .unwrap();
                assert!(
                    diff < 1e-5,
                    "({n}, {s_q}, {s_k}, {d}): values differ by {diff}"
                );
                let ours = attention_grads(&fused, [&q, &k, &v], &probe);
                let theirs = attention_grads(&reference, [&q, &k, &v], &probe);
                for (name, (a, b)) in ["dq", "dk", "dv"].iter().zip(ours.iter().zip(&theirs)) {
                    let scale = b.iter().fold(1f32, |m, x| m.max(x.abs()));
                    let worst = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
                    assert!(
                        worst <= 1e-5 * scale,
                        "({n}, {s_q}, {s_k}, {d}) {name}: off by {worst} (scale {scale})"
                    );
                }
                if d == 8 {
                    // Finite differences of the fused op itself, for each input.
                    let inputs = [&q, &k, &v];
                    for (which, name) in ["dq", "dk", "dv"].iter().enumerate() {
                        let numeric =
                            finite_difference(&values(inputs[which]), inputs[which].dims(), &|x| {
                                let mut args = inputs.map(Tensor::clone);
                                args[which] = x.clone();
                                weighted_sum(&fused(&args[0], &args[1], &args[2]), &probe)
                            });
                        assert_close(name, &ours[which], &numeric, 1e-2);
                    }
                }
            }
        }
    }

    #[test]
    fn spatial_gate_matches_the_reference_and_finite_differences() {
        if skip_without_fma("spatial_gate_matches_the_reference_and_finite_differences") {
            return;
        }
        let device = Device::Cpu;
        let (n, s, f) = (3, 4, 5);
        let z = Tensor::randn(0f32, 1.0, (n, s, 2 * f), &device).unwrap();
        let mask = Tensor::new(
            &[[1f32, 1., 1., 1.], [1., 0., 1., 0.], [0.7, 1., 0., 1.]],
            &device,
        )
        .unwrap();
        let weight = Tensor::randn(0f32, 0.5, (s, s), &device).unwrap();
        let bias = Tensor::randn(1f32, 0.5, s, &device).unwrap();
        let gamma = Tensor::randn(1f32, 0.3, f, &device).unwrap();
        let beta = Tensor::randn(0f32, 0.3, f, &device).unwrap();
        let eps = 1e-5;
        // The reference: the composed unit of `crate::gmlp`.
        let unit = crate::gmlp::SpatialGatingUnit::from_parts(
            crate::norm::LayerNorm {
                weight: gamma.clone(),
                bias: beta.clone(),
                eps,
            },
            weight.clone(),
            bias.clone(),
        );
        // u and v together (every position, one position) and apart (one position).
        let run = |args: [&Tensor; 5], at: Option<usize>, apart: bool| -> Tensor {
            let weights = crate::cpu::GatingWeights {
                norm: crate::cpu::NormWeights {
                    weight: args[3],
                    bias: args[4],
                    eps,
                },
                spatial_weight: args[1],
                spatial_bias: args[2],
            };
            match (at, apart) {
                (Some(at), true) => {
                    let u = args[0].narrow(1, at, 1).unwrap().narrow(2, 0, f).unwrap();
                    let v = args[0].narrow(2, f, f).unwrap();
                    spatial_gate_at(&u.squeeze(1).unwrap(), &v, &mask, weights, at).unwrap()
                }
                _ => spatial_gate(args[0], &mask, weights, at).unwrap(),
            }
        };
        for (at, apart) in [(None, false), (Some(2), false), (Some(2), true)] {
            let inputs = [&z, &weight, &bias, &gamma, &beta];
            let fused = run(inputs, at, apart);
            let reference = crate::cpu::with_reference_path(|| match at {
                None => unit.forward(&z, &mask, true).unwrap(),
                Some(at) => unit.forward_at(&z, &mask, at, true).unwrap(),
            });
            assert!(crate::compare::max_abs_diff(&fused, &reference).unwrap() < 1e-5);
            let probe = Tensor::randn(0f32, 1.0, fused.shape(), &device).unwrap();
            let vars: Vec<Var> = inputs
                .iter()
                .map(|t| Var::from_tensor(t).unwrap())
                .collect();
            let before = crate::cpu::fast_kernel_calls();
            let var_args = [0, 1, 2, 3, 4].map(|i| vars[i].as_tensor());
            let grads = (run(var_args, at, apart) * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            assert!(
                crate::cpu::fast_kernel_calls() >= before + 2,
                "forward and backward kernels"
            );
            for (which, (name, var)) in ["dz", "dW", "db", "dγ", "dβ"].iter().zip(&vars).enumerate()
            {
                let loss = |t: &Tensor| {
                    let mut args = inputs;
                    args[which] = t;
                    weighted_sum(&run(args, at, apart), &probe)
                };
                let analytic = values(grads.get(var.as_tensor()).unwrap());
                let numeric =
                    finite_difference(&values(inputs[which]), inputs[which].dims(), &loss);
                assert_close(
                    &format!("{name} at {at:?}, u apart {apart}"),
                    &analytic,
                    &numeric,
                    2e-2,
                );
            }
        }
    }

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
        let fused = masked_max_pool(&h, &mask).unwrap();
        let reference = crate::encoder::masked_max_pool(&h, &mask).unwrap();
        assert!(crate::compare::max_abs_diff(&fused, &reference).unwrap() < 1e-7);
        let probe = Tensor::randn(0f32, 1.0, (n, d), &device).unwrap();
        let var = Var::from_tensor(&h).unwrap();
        let grads = (masked_max_pool(var.as_tensor(), &mask).unwrap() * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let analytic = values(grads.get(var.as_tensor()).unwrap());
        let numeric = finite_difference(&values(&h), &[n, s, d], &|t| {
            weighted_sum(&masked_max_pool(t, &mask).unwrap(), &probe)
        });
        assert_close("dh", &analytic, &numeric, 1e-2);
        // NaN at a valid position propagates; at a padded one it is ignored.
        let mut raw = values(&h);
        raw[0] = f32::NAN; // sequence 0, step 0 (valid), channel 0
        raw[2 * s * d] = f32::NAN; // sequence 2, step 0 (padded), channel 0
        let nan_input = Tensor::from_vec(raw, (n, s, d), &device).unwrap();
        let pooled = masked_max_pool(&nan_input, &mask)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!(pooled[0][0].is_nan());
        assert!(!pooled[2][0].is_nan());
    }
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
