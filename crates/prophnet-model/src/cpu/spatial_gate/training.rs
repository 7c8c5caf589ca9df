//! The gMLP spatial gating unit for training: one op with a fused backward,
//! u ⊙ (W_masked · LN(v) + b) at every position or at one, u and v together (z) or
//! apart (u only at the output position), on GELU's output or with the GELU before
//! it inside the op (recomputed in the backward instead of kept for it).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::gelu::{gelu_derivative, gelu_scalar};
use crate::cpu::layer_norm::{layer_norm_row, layer_norm_row_backward, row_moments};
use crate::cpu::{
    add_partials, contiguous_f32, count_fast_kernel_call, lane_sum_by_pair, with_simd,
    GatingWeights,
};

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
    input: GateInput,
}

/// What the op's u and v inputs are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateInput {
    /// GELU's output: the unit alone.
    Activated,
    /// The channel projection before GELU: the op applies GELU to each sequence's
    /// rows as it reads them, and its backward recomputes them and chains GELU′.
    /// The activation (as large as the projection, the widest tensor of a gMLP
    /// block) is then neither kept for the backward nor written at all.
    PreActivation,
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

    /// These rows after GELU, written into `buffer` (one sequence's u and v values;
    /// `len` = S).
    #[inline(always)]
    fn activated<'b>(&self, len: usize, buffer: &'b mut Vec<f32>) -> GateRows<'b> {
        let f = self.ffn;
        let activate = |out: &mut [f32], input: &[f32]| {
            for (o, &x) in out.iter_mut().zip(input) {
                *o = gelu_scalar(x);
            }
        };
        if self.u_stride == 2 * f {
            buffer.resize(len * 2 * f, 0.0);
            activate(buffer, &self.u[..len * 2 * f]);
            GateRows::combined(buffer, f)
        } else {
            buffer.resize(f + len * f, 0.0);
            let (u, v) = buffer.split_at_mut(f);
            activate(u, &self.u[..f]);
            activate(v, &self.v[..len * f]);
            let (u, v) = buffer.split_at(f);
            GateRows::split(u, v, self.u_first, f)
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
            || (vec![0f32; len * f], vec![(0f32, 0f32); len], Vec::new()),
            |(normed, moments, activated), (i, out)| {
                let mask = &self.mask[i * len..(i + 1) * len];
                with_simd(
                    #[inline(always)]
                    || {
                        let rows = self.input_rows(rows(i), activated);
                        self.forward_sequence(rows, p, mask, out, normed, moments)
                    },
                )
            },
        );
        out
    }

    /// The rows the unit reads: `rows` as they are, or after GELU (in `buffer`).
    #[inline(always)]
    fn input_rows<'b>(&self, rows: GateRows<'b>, buffer: &'b mut Vec<f32>) -> GateRows<'b> {
        match self.input {
            GateInput::Activated => rows,
            GateInput::PreActivation => rows.activated(self.sequence, buffer),
        }
    }

    /// Chains GELU′ into the gradient `grad` of the activated `input` values, where
    /// the op applied GELU itself.
    #[inline(always)]
    fn chain_activation(&self, grad: &mut [f32], input: &[f32]) {
        if self.input == GateInput::PreActivation {
            for (g, &x) in grad.iter_mut().zip(input) {
                *g *= gelu_derivative(x);
            }
        }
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
                            let mut activated = Vec::new();
                            for (((grad_z, z), grad), mask) in grad_z
                                .chunks_exact_mut(len * 2 * f)
                                .zip(z.chunks_exact(len * 2 * f))
                                .zip(grad.chunks_exact(outputs * f))
                                .zip(mask.chunks_exact(len))
                            {
                                gate.backward_sequence(
                                    gate.input_rows(GateRows::combined(z, f), &mut activated),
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
                                gate.chain_activation(grad_z, z);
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
                            let mut activated = Vec::new();
                            for (((grad_u, grad_v), (u, v)), (grad, mask)) in grad_u
                                .chunks_exact_mut(f)
                                .zip(grad_v.chunks_exact_mut(len * f))
                                .zip(u.chunks_exact(f).zip(v.chunks_exact(len * f)))
                                .zip(grad.chunks_exact(f).zip(mask.chunks_exact(len)))
                            {
                                gate.backward_sequence(
                                    gate.input_rows(GateRows::split(u, v, at, f), &mut activated),
                                    &p,
                                    mask,
                                    grad,
                                    &mut partial,
                                    &mut scratch,
                                );
                                grad_u.copy_from_slice(&scratch.grad_u);
                                grad_v.copy_from_slice(&scratch.grad_v);
                                gate.chain_activation(grad_u, u);
                                gate.chain_activation(grad_v, v);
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
/// = [u | v] (GELU's output, or its input: `input`), `mask` (N, S), the unit's
/// parameters → u ⊙ (W_masked·LN(v) + b): (N, S, F), or (N, F) at position `at` only.
pub fn spatial_gate(
    z: &Tensor,
    mask: &Tensor,
    weights: super::GatingWeights,
    at: Option<usize>,
    input: GateInput,
) -> Result<Tensor> {
    let (n, s, width) = z.dims3()?;
    let gate = spatial_gate_op(weights, mask, n, s, width / 2, at, input)?;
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
    input: GateInput,
) -> Result<Tensor> {
    let (n, s, f) = v.dims3()?;
    let gate = spatial_gate_op(weights, mask, n, s, f, Some(at), input)?;
    u.contiguous()?
        .apply_op3(&v.contiguous()?, &gate_params(weights)?, gate)
}

/// [W | b | γ | β] flattened (a graph node: its gradient splits back to the four).
fn gate_params(weights: GatingWeights) -> Result<Tensor> {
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
    input: GateInput,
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
        input,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::{Device, Var};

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
        // u and v together (every position, one position) and apart (one position);
        // on GELU's output or with the GELU inside the op.
        let run =
            |args: [&Tensor; 5], at: Option<usize>, apart: bool, input: GateInput| -> Tensor {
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
                        spatial_gate_at(&u.squeeze(1).unwrap(), &v, &mask, weights, at, input)
                            .unwrap()
                    }
                    _ => spatial_gate(args[0], &mask, weights, at, input).unwrap(),
                }
            };
        let cases = [(None, false), (Some(2), false), (Some(2), true)];
        let inputs_kinds = [GateInput::Activated, GateInput::PreActivation];
        for ((at, apart), input) in cases
            .into_iter()
            .flat_map(|case| inputs_kinds.map(|input| (case, input)))
        {
            let inputs = [&z, &weight, &bias, &gamma, &beta];
            let fused = run(inputs, at, apart, input);
            let reference = crate::cpu::with_reference_path(|| {
                let z = match input {
                    GateInput::Activated => z.clone(),
                    GateInput::PreActivation => z.gelu().unwrap(),
                };
                match at {
                    None => unit.reference(&z, &mask, true).unwrap(),
                    Some(at) => unit.reference_at(&z, &mask, at, true).unwrap(),
                }
            });
            assert!(crate::compare::max_abs_diff(&fused, &reference).unwrap() < 1e-5);
            let probe = Tensor::randn(0f32, 1.0, fused.shape(), &device).unwrap();
            let vars: Vec<Var> = inputs
                .iter()
                .map(|t| Var::from_tensor(t).unwrap())
                .collect();
            let before = crate::cpu::fast_kernel_calls();
            let var_args = [0, 1, 2, 3, 4].map(|i| vars[i].as_tensor());
            let grads = (run(var_args, at, apart, input) * &probe)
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
                    weighted_sum(&run(args, at, apart, input), &probe)
                };
                let analytic = values(grads.get(var.as_tensor()).unwrap());
                let numeric =
                    finite_difference(&values(inputs[which]), inputs[which].dims(), &loss);
                assert_close(
                    &format!("{name} at {at:?}, u apart {apart}, {input:?}"),
                    &analytic,
                    &numeric,
                    2e-2,
                );
            }
        }
    }
}
