//! Fused multi-head attention core for CPU inference: per agent, for every head,
//! scores = q·kᵀ/√d over the valid keys, softmax, and the weighted sum of values,
//! read straight from the (N, S, D) projections (no head split or merge copies, no
//! (N, H, S_q, S_k) score tensor, padded keys skipped). Evaluation only; the
//! composed candle ops in [`crate::attention`] are the reference it is tested
//! against and the path used for training.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::matmul::{gemm_rows, PackedB};
use super::{contiguous_f32, lane_sum_by, with_simd};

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

/// Whether a key-mask value marks a real key: ≥ 0.5, the same rule as the reference
/// path's [`crate::attention::mask_scores`] (masks are meant to be 0/1).
pub fn key_is_valid(mask: f32) -> bool {
    mask >= 0.5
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
        crate::cpu::count_fast_kernel_call();
        let q = contiguous_f32(q_storage, q_layout, "attention queries")?;
        let k = contiguous_f32(k_storage, k_layout, "attention keys")?;
        let v = contiguous_f32(v_storage, v_layout, "attention values")?;
        let (n, s_q, d) = q_layout.shape().dims3()?;
        let (n_k, s_k, d_k) = k_layout.shape().dims3()?;
        if n_k != n || d_k != d || v_layout.shape().dims() != k_layout.shape().dims() {
            candle_core::bail!(
                "fused attention: queries {:?}, keys {:?}, values {:?} do not match",
                q_layout.shape(),
                k_layout.shape(),
                v_layout.shape()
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
        let mut output = vec![0f32; n * s_q * d];
        output
            .par_chunks_mut(s_q * d)
            .enumerate()
            .for_each(|(agent, out)| {
                with_simd(
                    #[inline(always)]
                    || {
                        let mut scratch = Scratch::default();
                        self.agent(
                            &q[agent * s_q * d..(agent + 1) * s_q * d],
                            &k[agent * s_k * d..(agent + 1) * s_k * d],
                            &v[agent * s_k * d..(agent + 1) * s_k * d],
                            self.key_mask
                                .as_deref()
                                .map(|mask| &mask[agent * s_k..(agent + 1) * s_k]),
                            d,
                            &mut scratch,
                            out,
                        );
                    },
                )
            });
        Ok((CpuStorage::F32(output), Shape::from((n, s_q, d))))
    }
}

/// softmax(q·kᵀ/√(D/H) over valid keys)·v per head, heads merged: `q`: (N, S_q, D),
/// `k`, `v`: (N, S_k, D), `key_mask`: (N, S_k) of 1/0 → (N, S_q, D).
pub fn attention_core(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    key_mask: Option<&Tensor>,
    heads: usize,
) -> Result<Tensor> {
    let (_n, _s_q, _d) = q.dims3()?;
    let key_mask = match key_mask {
        Some(mask) => Some(mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?),
        None => None,
    };
    q.contiguous()?.apply_op3_no_bwd(
        &k.contiguous()?,
        &v.contiguous()?,
        &AttentionCore { heads, key_mask },
    )
}

#[cfg(test)]
mod tests {
    use super::exp_nonpositive;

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
}
