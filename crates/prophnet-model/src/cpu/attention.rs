//! The multi-head attention core (scores, masked softmax, weighted values) from
//! projected queries, keys and values: the dispatch every attention layer calls, and
//! its fused CPU kernels. Per agent, for every head,
//! scores = q·kᵀ/√d over the valid keys, softmax, and the weighted sum of values,
//! read straight from the (N, S, D) projections (no head split or merge copies, no
//! (N, H, S_q, S_k) score tensor, padded keys skipped). [`attention_core`] is the
//! evaluation op; [`attention_core_train`] runs the same forward, keeps the softmax
//! weights of the valid keys, and has a fused backward pass (dq, dk, dv per agent and
//! head on the same GEMM core). The composed candle ops in [`crate::attention`] are
//! the reference both are tested against.

use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use super::matmul::{gemm_rows, PackedB};
use super::{contiguous_f32, lane_sum_by, lane_sum_by_pair, runs, with_simd, Kernel};

/// e^x for x ≤ 0 (about 2^−126 below −87.3) with about 2e-7 relative error: x = n·ln 2 + r
/// (Cody–Waite split of ln 2, |r| ≤ ln 2 / 2), e^r by its degree-7 Taylor
/// polynomial, 2^n through the exponent bits. Branch-free, so it vectorises.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const C: [f32; 8] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
    ];
    let x = x.clamp(-87.3, 0.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = C[7];
    for &c in C[..7].iter().rev() {
        p = p * r + c;
    }
    // 2^n from the exponent bits: 2^23 + (n + 127) holds the biased exponent as the
    // low mantissa bits (no float → int conversion, which would not vectorise).
    let biased = (n + 127.0 + 8_388_608.0).to_bits() << 23;
    f32::from_bits(biased) * p
}

struct AttentionCore {
    heads: usize,
    /// (N × S_k) of 1/0, or None when every key is valid.
    key_mask: Option<Vec<f32>>,
}

/// Row `row` of an (S × D) matrix, restricted to one head's columns.
#[inline(always)]
fn head_slice(x: &[f32], row: usize, d: usize, offset: usize, head_dim: usize) -> &[f32] {
    &x[row * d + offset..row * d + offset + head_dim]
}

/// Scratch of one agent's attention.
#[derive(Default)]
struct Scratch {
    /// Valid key indices.
    keys: Vec<usize>,
    /// This head's keys as the right operand of q·kᵀ, and its values for p·v.
    keys_packed: PackedB,
    values_packed: PackedB,
    /// (S_q × valid keys): scores, then softmax weights.
    weights: Vec<f32>,
    a_pack: Vec<f32>,
}

impl AttentionCore {
    /// One agent: `q`: (S_q × D), `k`, `v`: (S_k × D) → `out`: (S_q × D). Both
    /// products run on the tiled GEMM core of [`crate::cpu::matmul`].
    #[inline(always)]
    fn agent(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        mask: Option<&[f32]>,
        d: usize,
        scratch: &mut Scratch,
        out: &mut [f32],
        mut saved: Option<&mut SavedWeights>,
    ) {
        let head_dim = d / self.heads;
        let scale = 1.0 / (head_dim as f32).sqrt();
        let (s_q, s_k) = (q.len() / d, k.len() / d);
        let Scratch {
            keys,
            keys_packed,
            values_packed,
            weights,
            a_pack,
        } = scratch;
        keys.clear();
        match mask {
            Some(mask) => keys.extend((0..s_k).filter(|&j| key_is_valid(mask[j]))),
            None => keys.extend(0..s_k),
        }
        // No valid key: uniform weights over every key, as the reference's −1e9 bias
        // on every key gives.
        let uniform = keys.is_empty();
        if uniform {
            keys.extend(0..s_k);
        }
        let valid = keys.len();
        weights.resize(s_q * valid, 0.0);
        if let Some(saved) = saved.as_deref_mut() {
            saved.keys.clone_from(keys);
            saved.uniform = uniform;
            saved.weights.clear();
            saved.weights.reserve(self.heads * s_q * valid);
        }
        for head in 0..self.heads {
            let offset = head * head_dim;
            if uniform {
                weights.fill(1.0 / valid as f32);
            } else {
                keys_packed.pack_transposed(
                    keys.iter().map(|&j| head_slice(k, j, d, offset, head_dim)),
                    head_dim,
                );
                gemm_rows(
                    |i| head_slice(q, i, d, offset, head_dim),
                    s_q,
                    keys_packed,
                    None,
                    weights,
                    valid,
                    0,
                    a_pack,
                );
                for row in weights.chunks_exact_mut(valid) {
                    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    // Exponentials and their sum in separate loops so that both vectorise.
                    for w in row.iter_mut() {
                        *w = exp_nonpositive((*w - max) * scale);
                    }
                    let inv_sum = 1.0 / lane_sum_by(row, |w| w);
                    for w in row.iter_mut() {
                        *w *= inv_sum;
                    }
                }
            }
            if let Some(saved) = saved.as_deref_mut() {
                saved.weights.extend_from_slice(weights);
            }
            values_packed.pack_rows(
                keys.iter().map(|&j| head_slice(v, j, d, offset, head_dim)),
                head_dim,
            );
            let weights_view: &[f32] = weights;
            gemm_rows(
                |i| &weights_view[i * valid..(i + 1) * valid],
                s_q,
                values_packed,
                None,
                out,
                d,
                offset,
                a_pack,
            );
        }
    }
}

/// Query rows below which a block is not worth a task of its own.
const MIN_QUERY_ROWS_PER_BLOCK: usize = 32;

/// How many blocks each agent's query rows are split into: 1 (one task per agent)
/// unless there are fewer agents than threads and this is inference (training keeps
/// each agent's softmax weights whole for its backward pass).
fn query_blocks(agents: usize, query_rows: usize, training: bool) -> usize {
    let threads = rayon::current_num_threads();
    if training || agents == 0 || agents >= threads {
        return 1;
    }
    threads
        .div_ceil(agents)
        .min(query_rows / MIN_QUERY_ROWS_PER_BLOCK)
        .max(1)
}

/// Whether a key-mask value marks a real key: ≥ 0.5, the same rule as the reference
/// path's [`crate::attention::mask_scores`] (masks are meant to be 0/1).
pub fn key_is_valid(mask: f32) -> bool {
    mask >= 0.5
}

/// One agent's softmax weights over its valid keys, kept by the training forward.
#[derive(Debug, Default, Clone)]
struct SavedWeights {
    /// The valid keys (all keys when `uniform`).
    keys: Vec<usize>,
    /// No key was valid: the weights are uniform and do not depend on q or k.
    uniform: bool,
    /// (H × S_q × keys.len()): head by head.
    weights: Vec<f32>,
}

impl AttentionCore {
    /// The forward pass over all agents, with each agent's weights when `save` is set.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        q_storage: &CpuStorage,
        q_layout: &Layout,
        k_storage: &CpuStorage,
        k_layout: &Layout,
        v_storage: &CpuStorage,
        v_layout: &Layout,
        save: bool,
    ) -> Result<(CpuStorage, Shape, Vec<SavedWeights>)> {
        crate::cpu::count_fast_kernel_call();
        let q = contiguous_f32(q_storage, q_layout, "attention queries")?;
        let k = contiguous_f32(k_storage, k_layout, "attention keys")?;
        let v = contiguous_f32(v_storage, v_layout, "attention values")?;
        let (n, s_q, d) = q_layout.shape().dims3()?;
        let (_n, s_k, _d) = self.check(q_layout.shape(), k_layout.shape(), v_layout.shape())?;
        let mut output = vec![0f32; n * s_q * d];
        let blocks = query_blocks(n, s_q, save);
        if blocks > 1 {
            // Fewer agents than threads (an onboard stack's handful of agents): each
            // agent's query rows are split into blocks on different threads. Every
            // output row is computed exactly as in one pass (the keys and values are
            // packed again per block).
            let rows_per_block = s_q.div_ceil(blocks);
            output
                .par_chunks_mut(s_q * d)
                .enumerate()
                .for_each(|(agent, agent_out)| {
                    agent_out
                        .par_chunks_mut(rows_per_block * d)
                        .enumerate()
                        .for_each(|(block, out)| {
                            let first = agent * s_q + block * rows_per_block;
                            let rows = out.len() / d;
                            with_simd(
                                #[inline(always)]
                                || {
                                    let mut scratch = Scratch::default();
                                    self.agent(
                                        &q[first * d..(first + rows) * d],
                                        &k[agent * s_k * d..(agent + 1) * s_k * d],
                                        &v[agent * s_k * d..(agent + 1) * s_k * d],
                                        self.agent_mask(agent, s_k),
                                        d,
                                        &mut scratch,
                                        out,
                                        None,
                                    );
                                },
                            )
                        })
                });
            return Ok((
                CpuStorage::F32(output),
                Shape::from((n, s_q, d)),
                Vec::new(),
            ));
        }
        let mut saved = vec![SavedWeights::default(); if save { n } else { 0 }];
        let mut saved_slots: Vec<Option<&mut SavedWeights>> = if save {
            saved.iter_mut().map(Some).collect()
        } else {
            (0..n).map(|_| None).collect()
        };
        output
            .par_chunks_mut(s_q * d)
            .zip(saved_slots.par_iter_mut())
            .enumerate()
            .for_each(|(agent, (out, slot))| {
                with_simd(
                    #[inline(always)]
                    || {
                        let mut scratch = Scratch::default();
                        self.agent(
                            &q[agent * s_q * d..(agent + 1) * s_q * d],
                            &k[agent * s_k * d..(agent + 1) * s_k * d],
                            &v[agent * s_k * d..(agent + 1) * s_k * d],
                            self.agent_mask(agent, s_k),
                            d,
                            &mut scratch,
                            out,
                            slot.as_deref_mut(),
                        );
                    },
                )
            });
        drop(saved_slots);
        Ok((CpuStorage::F32(output), Shape::from((n, s_q, d)), saved))
    }

    /// Agent `agent`'s key mask, if any.
    fn agent_mask(&self, agent: usize, s_k: usize) -> Option<&[f32]> {
        self.key_mask
            .as_deref()
            .map(|mask| &mask[agent * s_k..(agent + 1) * s_k])
    }

    /// Checks the shapes of q (N, S_q, D), k and v (N, S_k, D) and the mask; → (N, S_k, D).
    fn check(&self, q: &Shape, k: &Shape, v: &Shape) -> Result<(usize, usize, usize)> {
        let (n, _s_q, d) = q.dims3()?;
        let (n_k, s_k, d_k) = k.dims3()?;
        if n_k != n || d_k != d || v.dims() != k.dims() {
            candle_core::bail!(
                "fused attention: queries {q:?}, keys {k:?}, values {v:?} do not match"
            );
        }
        if d % self.heads != 0 {
            candle_core::bail!(
                "fused attention: width {d} is not a multiple of {} heads",
                self.heads
            );
        }
        if let Some(mask) = &self.key_mask {
            if mask.len() != n * s_k {
                candle_core::bail!(
                    "fused attention: key mask of {} for ({n}, {s_k}) keys",
                    mask.len()
                );
            }
        }
        Ok((n, s_k, d))
    }
}

impl CustomOp3 for AttentionCore {
    fn name(&self) -> &'static str {
        "fused-attention-core"
    }

    fn cpu_fwd(
        &self,
        q_storage: &CpuStorage,
        q_layout: &Layout,
        k_storage: &CpuStorage,
        k_layout: &Layout,
        v_storage: &CpuStorage,
        v_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (output, shape, _) = self.run(
            q_storage, q_layout, k_storage, k_layout, v_storage, v_layout, false,
        )?;
        Ok((output, shape))
    }
}

/// The training op: [`AttentionCore`]'s forward, which keeps the weights, and its
/// backward.
struct TrainingAttention {
    core: AttentionCore,
    saved: OnceLock<Vec<SavedWeights>>,
}

/// Scratch of one agent's backward pass.
#[derive(Default)]
struct BackwardScratch {
    /// (S_q × keys): dP, then dS.
    score_grad: Vec<f32>,
    products: ProductScratch,
}

/// Scratch of the backward pass's products.
#[derive(Default)]
struct ProductScratch {
    packed: PackedB,
    /// A transposed (keys × S_q) matrix: Pᵀ or dSᵀ.
    transposed: Vec<f32>,
    /// (keys × head_dim): dv or dk of the valid keys, before the scatter.
    compact: Vec<f32>,
    a_pack: Vec<f32>,
}

impl ProductScratch {
    /// The gradient of the valid keys' rows in one head: `target[keys[c]]`'s head
    /// columns = (matrixᵀ · x_head)[c], with `matrix` (S_q × keys) and `x` (S_q × D)
    /// — dv from P and dO, dk from dS and q.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn key_rows(
        &mut self,
        matrix: &[f32],
        x: &[f32],
        keys: &[usize],
        d: usize,
        offset: usize,
        head_dim: usize,
        target: &mut [f32],
    ) {
        let s_q = x.len() / d;
        let valid = keys.len();
        transpose_into(matrix, s_q, valid, &mut self.transposed);
        self.packed.pack_rows(
            (0..s_q).map(|i| head_slice(x, i, d, offset, head_dim)),
            head_dim,
        );
        self.compact.resize(valid * head_dim, 0.0);
        let transposed: &[f32] = &self.transposed;
        gemm_rows(
            |j| &transposed[j * s_q..(j + 1) * s_q],
            valid,
            &self.packed,
            None,
            &mut self.compact,
            head_dim,
            0,
            &mut self.a_pack,
        );
        for (row, &j) in self.compact.chunks_exact(head_dim).zip(keys) {
            target[j * d + offset..j * d + offset + head_dim].copy_from_slice(row);
        }
    }
}

/// `out` (cols × rows) = `matrix` (rows × cols)ᵀ.
#[inline(always)]
fn transpose_into(matrix: &[f32], rows: usize, cols: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(rows * cols, 0.0);
    for (i, row) in matrix.chunks_exact(cols).enumerate() {
        for (j, &value) in row.iter().enumerate() {
            out[j * rows + i] = value;
        }
    }
}

impl TrainingAttention {
    /// One agent's gradients (dq, dk, dv start zeroed): per head, with P the saved
    /// weights over the valid keys and dO the output gradient,
    /// dv = Pᵀ·dO, dP = dO·vᵀ, dS = P ⊙ (dP − rowsum(P ⊙ dP))/√d, dq = dS·k, dk = dSᵀ·q.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn agent_backward(
        &self,
        (q, k, v): (&[f32], &[f32], &[f32]),
        grad_out: &[f32],
        saved: &SavedWeights,
        d: usize,
        scratch: &mut BackwardScratch,
        (dq, dk, dv): (&mut [f32], &mut [f32], &mut [f32]),
    ) {
        let heads = self.core.heads;
        let head_dim = d / heads;
        let scale = 1.0 / (head_dim as f32).sqrt();
        let s_q = q.len() / d;
        let keys = &saved.keys;
        let valid = keys.len();
        let BackwardScratch {
            score_grad,
            products,
        } = scratch;
        for head in 0..heads {
            let offset = head * head_dim;
            let weights = &saved.weights[head * s_q * valid..(head + 1) * s_q * valid];
            // dv = Pᵀ·dO.
            products.key_rows(weights, grad_out, keys, d, offset, head_dim, dv);
            if saved.uniform {
                // Constant scores: q and k get no gradient.
                continue;
            }
            // dP = dO·vᵀ over the valid keys.
            products.packed.pack_transposed(
                keys.iter().map(|&j| head_slice(v, j, d, offset, head_dim)),
                head_dim,
            );
            score_grad.resize(s_q * valid, 0.0);
            gemm_rows(
                |i| head_slice(grad_out, i, d, offset, head_dim),
                s_q,
                &products.packed,
                None,
                score_grad,
                valid,
                0,
                &mut products.a_pack,
            );
            // dS = P ⊙ (dP − Σ P·dP), times the score scale.
            for (ds_row, p_row) in score_grad
                .chunks_exact_mut(valid)
                .zip(weights.chunks_exact(valid))
            {
                let dot = lane_sum_by_pair(p_row, ds_row);
                for (ds, &p) in ds_row.iter_mut().zip(p_row) {
                    *ds = p * (*ds - dot) * scale;
                }
            }
            // dq = dS·k (this head's columns of dq).
            products.packed.pack_rows(
                keys.iter().map(|&j| head_slice(k, j, d, offset, head_dim)),
                head_dim,
            );
            let ds: &[f32] = score_grad;
            gemm_rows(
                |i| &ds[i * valid..(i + 1) * valid],
                s_q,
                &products.packed,
                None,
                dq,
                d,
                offset,
                &mut products.a_pack,
            );
            // dk = dSᵀ·q.
            products.key_rows(ds, q, keys, d, offset, head_dim, dk);
        }
    }
}

/// A CPU f32 tensor's contiguous values (the arguments of [`TrainingAttention`] are
/// made contiguous before the op, the output gradient here).
fn tensor_values<'a>(
    storage: &'a candle_core::StorageRef<'_>,
    layout: &Layout,
    what: &str,
) -> Result<&'a [f32]> {
    match &**storage {
        Storage::Cpu(cpu) => contiguous_f32(cpu, layout, what),
        _ => candle_core::bail!("{what}: the fused attention backward runs on the CPU only"),
    }
}

impl CustomOp3 for TrainingAttention {
    fn name(&self) -> &'static str {
        "train-attention-core"
    }

    fn cpu_fwd(
        &self,
        q_storage: &CpuStorage,
        q_layout: &Layout,
        k_storage: &CpuStorage,
        k_layout: &Layout,
        v_storage: &CpuStorage,
        v_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (output, shape, saved) = self.core.run(
            q_storage, q_layout, k_storage, k_layout, v_storage, v_layout, true,
        )?;
        if self.saved.set(saved).is_err() {
            candle_core::bail!("train-attention-core: an op instance runs forward once");
        }
        Ok((output, shape))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Some(saved) = self.saved.get() else {
            candle_core::bail!("train-attention-core: backward before forward")
        };
        crate::cpu::count_fast_kernel_call();
        let grad = grad.contiguous()?;
        let (n, s_q, d) = q.dims3()?;
        let (_n, s_k, _d) = self.core.check(q.shape(), k.shape(), v.shape())?;
        if grad.dims() != q.dims() || saved.len() != n {
            candle_core::bail!(
                "train-attention-core backward: gradient {:?} for queries {:?}",
                grad.shape(),
                q.shape()
            );
        }
        let (q_ref, q_layout) = q.storage_and_layout();
        let (k_ref, k_layout) = k.storage_and_layout();
        let (v_ref, v_layout) = v.storage_and_layout();
        let (g_ref, g_layout) = grad.storage_and_layout();
        let q_values = tensor_values(&q_ref, q_layout, "attention queries")?;
        let k_values = tensor_values(&k_ref, k_layout, "attention keys")?;
        let v_values = tensor_values(&v_ref, v_layout, "attention values")?;
        let g_values = tensor_values(&g_ref, g_layout, "attention output gradient")?;
        let mut dq = vec![0f32; n * s_q * d];
        let mut dk = vec![0f32; n * s_k * d];
        let mut dv = vec![0f32; n * s_k * d];
        dq.par_chunks_mut(s_q * d)
            .zip(dk.par_chunks_mut(s_k * d))
            .zip(dv.par_chunks_mut(s_k * d))
            .enumerate()
            .for_each(|(agent, ((dq, dk), dv))| {
                with_simd(
                    #[inline(always)]
                    || {
                        let mut scratch = BackwardScratch::default();
                        let rows_q = agent * s_q * d..(agent + 1) * s_q * d;
                        let rows_k = agent * s_k * d..(agent + 1) * s_k * d;
                        self.agent_backward(
                            (
                                &q_values[rows_q.clone()],
                                &k_values[rows_k.clone()],
                                &v_values[rows_k],
                            ),
                            &g_values[rows_q],
                            &saved[agent],
                            d,
                            &mut scratch,
                            (dq, dk, dv),
                        );
                    },
                )
            });
        drop((q_ref, k_ref, v_ref, g_ref));
        let device = q.device();
        Ok((
            Some(Tensor::from_vec(dq, q.shape(), device)?),
            Some(Tensor::from_vec(dk, k.shape(), device)?),
            Some(Tensor::from_vec(dv, v.shape(), device)?),
        ))
    }
}

/// What both ops take: q, k, v contiguous and the key mask as host values.
fn core_inputs(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    key_mask: Option<&Tensor>,
) -> Result<(Tensor, Tensor, Tensor, Option<Vec<f32>>)> {
    let (_n, _s_q, _d) = q.dims3()?;
    let key_mask = key_mask
        .map(|mask| mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>())
        .transpose()?;
    Ok((q.contiguous()?, k.contiguous()?, v.contiguous()?, key_mask))
}

/// softmax(q·kᵀ/√(D/H) over valid keys)·v per head, heads merged: `q`: (N, S_q, D),
/// `k`, `v`: (N, S_k, D), `key_mask`: (N, S_k) of 1/0 → (N, S_q, D). No gradient
/// (evaluation).
pub fn attention_core(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    key_mask: Option<&Tensor>,
    heads: usize,
) -> Result<Tensor> {
    let (q, k, v, key_mask) = core_inputs(q, k, v, key_mask)?;
    q.apply_op3_no_bwd(&k, &v, &AttentionCore { heads, key_mask })
}

/// [`attention_core`] with gradients for q, k and v (one graph node; the backward
/// reuses the forward's softmax weights). Same shapes.
pub fn attention_core_train(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    key_mask: Option<&Tensor>,
    heads: usize,
) -> Result<Tensor> {
    let (q, k, v, key_mask) = core_inputs(q, k, v, key_mask)?;
    let op = TrainingAttention {
        core: AttentionCore { heads, key_mask },
        saved: OnceLock::new(),
    };
    q.apply_op3(&k, &v, op)
}

/// The attention core: `q` (N, S_q, D), `k`, `v` (N, S_k, D), `key_mask` (N, S_k)
/// of 1 for valid keys → the context (N, S_q, D), `heads` heads. In training the
/// fused op with its backward ([`attention_core_train`]) where the training kernels
/// run, in evaluation [`attention_core`] where the attention kernel runs; otherwise
/// `reference` (the composed ops).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    key_mask: Option<&Tensor>,
    heads: usize,
    train: bool,
    reference: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    let kernel = if train {
        Kernel::Training
    } else {
        Kernel::Attention
    };
    if !runs(kernel, q) {
        return reference();
    }
    if train {
        attention_core_train(q, k, v, key_mask, heads)
    } else {
        attention_core(q, k, v, key_mask, heads)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn exp_matches_std_on_the_softmax_range() {
        let mut worst = 0f32;
        for i in 0..=87_000 {
            let x = -(i as f32) * 1e-3;
            let exact = x.exp();
            let error = (exp_nonpositive(x) - exact).abs() / exact.max(f32::MIN_POSITIVE);
            worst = worst.max(error);
        }
        assert!(worst < 5e-7, "relative error {worst}");
        assert!(exp_nonpositive(-1e9) < 2e-38);
    }

    use crate::cpu::test_support::*;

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
    fn one_agent_split_across_threads_computes_what_one_thread_does() {
        // Fewer agents than threads: each agent's query rows are split into blocks
        // (inference only). Every row must come out bit for bit as in one pass, and
        // match the composed reference.
        let device = Device::Cpu;
        let (s_q, s_k, d, heads) = (161, 161, 32, 4);
        let mask = Tensor::new(
            (0..2 * s_k)
                .map(|j| f32::from(j % 7 != 3))
                .collect::<Vec<_>>(),
            &device,
        )
        .unwrap()
        .reshape((2, s_k))
        .unwrap();
        let q = Tensor::randn(0f32, 1.0, (2, s_q, d), &device).unwrap();
        let k = Tensor::randn(0f32, 1.0, (2, s_k, d), &device).unwrap();
        let v = Tensor::randn(0f32, 1.0, (2, s_k, d), &device).unwrap();
        let run = |threads: usize, agents: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                assert_eq!(
                    query_blocks(agents, s_q, false) > 1,
                    threads > agents,
                    "{threads} threads, {agents} agents"
                );
                let (q, k, v) = (
                    q.narrow(0, 0, agents).unwrap(),
                    k.narrow(0, 0, agents).unwrap(),
                    v.narrow(0, 0, agents).unwrap(),
                );
                let mask = mask.narrow(0, 0, agents).unwrap();
                values(&attention_core(&q, &k, &v, Some(&mask), heads).unwrap())
            })
        };
        for agents in [1, 2] {
            let whole = run(1, agents);
            let split = run(4, agents);
            assert_eq!(whole, split, "{agents} agents: split rows differ");
            let reference = crate::cpu::with_reference_path(|| {
                reference_attention(
                    &q.narrow(0, 0, agents).unwrap(),
                    &k.narrow(0, 0, agents).unwrap(),
                    &v.narrow(0, 0, agents).unwrap(),
                    Some(&mask.narrow(0, 0, agents).unwrap()),
                    heads,
                )
            });
            let worst = values(&reference)
                .iter()
                .zip(&split)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                worst < 1e-5,
                "{agents} agents: off the reference by {worst}"
            );
        }
        assert_eq!(query_blocks(1, s_q, true), 1, "training keeps agents whole");
        assert_eq!(query_blocks(1, 20, false), 1, "too few rows to split");
    }

    #[test]
    fn attention_core_matches_the_reference_and_finite_differences() {
        if skip_without_fma("attention_core_matches_the_reference_and_finite_differences") {
            return;
        }
        let device = Device::Cpu;
        // Agent 1 has one valid key, agent 2 none (uniform weights: no gradient for q
        // and k), agent 3 keys at 0.7 (valid) and 0.3 (padded). The large case spans
        // several GEMM tiles (6 rows × 16 columns).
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
}
