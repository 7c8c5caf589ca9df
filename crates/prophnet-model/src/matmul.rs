//! The linear layer's matrix product `x·Wᵀ + b` on the CPU: a register-blocked
//! GEMM (12 × 32 output tiles held in 24 vector registers, weights packed once per
//! call into 32-column panels, rows packed per 72-row block) compiled for the CPU's
//! widest SIMD through `pulp` and parallel over row blocks with rayon. The
//! single-threaded core ([`gemm_rows`]) also serves the attention kernel. At the
//! network's shapes (≈10⁴–10⁵ rows, K and N of 256–768) it runs 2–3× faster than
//! candle's CPU matmul on the development machine (see docs/benchmarks.md).
//!
//! Used for f32 tensors on CPUs with FMA; its backward pass is candle's matmul, so
//! training goes through it too. Elsewhere, and inside
//! [`crate::fused::with_reference_path`], [`linear`] is candle's matmul.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::fused::{contiguous_f32, with_simd};

/// Output tile: MR rows × NR columns.
const MR: usize = 12;
const NR: usize = 32;
/// Rows per parallel task (a multiple of MR).
const ROW_BLOCK: usize = 6 * MR;

/// Whether the CPU has fused multiply-add (without it `mul_add` is a library call
/// and candle's matmul is the faster choice).
fn cpu_has_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("fma")
    }
    #[cfg(target_arch = "aarch64")]
    {
        true
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// One MR × NR tile: Σ_k a_pack[k][i] · b_panel[k][j].
#[inline(always)]
fn tile(a_pack: &[f32], b_panel: &[f32]) -> [[f32; NR]; MR] {
    let mut acc = [[0f32; NR]; MR];
    for (b, a) in b_panel.chunks_exact(NR).zip(a_pack.chunks_exact(MR)) {
        let b: &[f32; NR] = b.try_into().expect("NR-wide chunk");
        let a: &[f32; MR] = a.try_into().expect("MR-wide chunk");
        for i in 0..MR {
            for j in 0..NR {
                acc[i][j] = a[i].mul_add(b[j], acc[i][j]);
            }
        }
    }
    acc
}

/// The right-hand operand B (K × N) of a product, packed as ⌈N/NR⌉ panels of
/// (K × NR), zero-padded. The buffer is reused across repacks.
#[derive(Debug, Default)]
pub(crate) struct PackedB {
    data: Vec<f32>,
    depth: usize,
    cols: usize,
}

impl PackedB {
    fn reset(&mut self, depth: usize, cols: usize) {
        self.depth = depth;
        self.cols = cols;
        self.data.clear();
        self.data.resize(cols.div_ceil(NR) * depth * NR, 0.0);
    }

    /// B = Wᵀ from the rows of W (N rows of K values): row `j` of W is column `j`.
    #[inline(always)]
    pub(crate) fn pack_transposed<'a>(
        &mut self,
        rows: impl ExactSizeIterator<Item = &'a [f32]>,
        depth: usize,
    ) {
        self.reset(depth, rows.len());
        for (j, row) in rows.enumerate() {
            let panel = &mut self.data[(j / NR) * depth * NR..(j / NR + 1) * depth * NR];
            for (kk, &value) in row[..depth].iter().enumerate() {
                panel[kk * NR + j % NR] = value;
            }
        }
    }

    /// B from its own rows (K rows of N values).
    #[inline(always)]
    pub(crate) fn pack_rows<'a>(
        &mut self,
        rows: impl ExactSizeIterator<Item = &'a [f32]>,
        cols: usize,
    ) {
        self.reset(rows.len(), cols);
        let depth = self.depth;
        for (kk, row) in rows.enumerate() {
            for (p, chunk) in row[..cols].chunks(NR).enumerate() {
                let start = p * depth * NR + kk * NR;
                self.data[start..start + chunk.len()].copy_from_slice(chunk);
            }
        }
    }
}

/// One thread: out[r·out_stride + out_offset + c] = Σ_k A[r][k]·B[k][c] + bias[c]
/// for r < `rows`, with row r of A given by `a_row(r)` (at least K values).
/// `a_pack` is scratch.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_rows<'a>(
    a_row: impl Fn(usize) -> &'a [f32],
    rows: usize,
    b: &PackedB,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    out_offset: usize,
    a_pack: &mut Vec<f32>,
) {
    let (k, n) = (b.depth, b.cols);
    let micro_blocks = rows.div_ceil(MR);
    // A as [micro block][k][i], zero-padded.
    a_pack.clear();
    a_pack.resize(micro_blocks * k * MR, 0.0);
    for r in 0..rows {
        let (micro, i) = (r / MR, r % MR);
        let target = &mut a_pack[micro * k * MR..(micro + 1) * k * MR];
        for (kk, &value) in a_row(r)[..k].iter().enumerate() {
            target[kk * MR + i] = value;
        }
    }
    for p in 0..n.div_ceil(NR) {
        let panel = &b.data[p * k * NR..(p + 1) * k * NR];
        let col0 = p * NR;
        let cols = (col0 + NR).min(n) - col0;
        for micro in 0..micro_blocks {
            let acc = tile(&a_pack[micro * k * MR..(micro + 1) * k * MR], panel);
            let valid_rows = (rows - micro * MR).min(MR);
            for (i, acc_row) in acc.iter().take(valid_rows).enumerate() {
                let start = (micro * MR + i) * out_stride + out_offset + col0;
                let target = &mut out[start..start + cols];
                match bias {
                    Some(bias) => {
                        for ((t, a), b) in target.iter_mut().zip(acc_row).zip(&bias[col0..]) {
                            *t = a + b;
                        }
                    }
                    None => target.copy_from_slice(&acc_row[..cols]),
                }
            }
        }
    }
}

/// out (rows × N) = x (rows × K) · Wᵀ + bias, parallel over row blocks.
fn linear_forward(x: &[f32], k: usize, weight: &[f32], bias: Option<&[f32]>, out: &mut [f32]) {
    let n = weight.len() / k;
    let mut packed = PackedB::default();
    packed.pack_transposed(weight.chunks_exact(k), k);
    out.par_chunks_mut(ROW_BLOCK * n)
        .enumerate()
        .for_each(|(block, out_block)| {
            with_simd(
                #[inline(always)]
                || {
                    let first_row = block * ROW_BLOCK;
                    let mut a_pack = Vec::new();
                    gemm_rows(
                        |r| &x[(first_row + r) * k..(first_row + r + 1) * k],
                        out_block.len() / n,
                        &packed,
                        bias,
                        out_block,
                        n,
                        0,
                        &mut a_pack,
                    );
                },
            )
        });
}

struct LinearOp;

impl LinearOp {
    fn run(
        &self,
        x: (&CpuStorage, &Layout),
        weight: (&CpuStorage, &Layout),
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (rows, k) = x.1.shape().dims2()?;
        let (n, k_w) = weight.1.shape().dims2()?;
        if k != k_w {
            candle_core::bail!("linear: input width {k} but weight ({n}, {k_w})");
        }
        let x_values = contiguous_f32(x.0, x.1, "linear input")?;
        let w_values = contiguous_f32(weight.0, weight.1, "linear weight")?;
        let b_values = match bias {
            Some((storage, layout)) => {
                let values = contiguous_f32(storage, layout, "linear bias")?;
                if values.len() != n {
                    candle_core::bail!("linear: bias of {} for {n} outputs", values.len());
                }
                Some(values)
            }
            None => None,
        };
        let mut out = vec![0f32; rows * n];
        if rows > 0 && n > 0 {
            linear_forward(x_values, k, w_values, b_values, &mut out);
        }
        Ok((CpuStorage::F32(out), Shape::from((rows, n))))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        weight: &CpuStorage,
        weight_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run((x, x_layout), (weight, weight_layout), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.matmul(weight)?), Some(grad.t()?.matmul(x)?)))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "linear-bias"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        weight: &CpuStorage,
        weight_layout: &Layout,
        bias: &CpuStorage,
        bias_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run(
            (x, x_layout),
            (weight, weight_layout),
            Some((bias, bias_layout)),
        )
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        Ok((
            Some(grad.matmul(weight)?),
            Some(grad.t()?.matmul(x)?),
            Some(grad.sum(0)?),
        ))
    }
}

/// `x`: (rows, K), `weight`: (N, K), `bias`: (N) → (rows, N) = x·Wᵀ + b.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (_rows, _k) = x.dims2()?;
    let fast = crate::fused::enabled_kernels().matmul
        && x.device().is_cpu()
        && x.dtype() == DType::F32
        && weight.dtype() == DType::F32
        && cpu_has_fma();
    if !fast {
        let out = x.matmul(&weight.t()?)?;
        return match bias {
            Some(bias) => out.broadcast_add(bias),
            None => Ok(out),
        };
    }
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    match bias {
        Some(bias) => x.apply_op3(&weight, &bias.contiguous()?, LinearOp),
        None => x.apply_op2(&weight, LinearOp),
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::linear;

    /// Against candle's matmul, with row and column counts that leave partial
    /// tiles, and the gradients of input, weight and bias.
    #[test]
    fn linear_matches_candle_forward_and_backward() {
        let device = Device::Cpu;
        for (rows, k, n) in [(1, 3, 1), (13, 7, 33), (150, 64, 70), (73, 256, 512)] {
            let x =
                Var::from_tensor(&Tensor::randn(0f32, 1.0, (rows, k), &device).unwrap()).unwrap();
            let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (n, k), &device).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, n, &device).unwrap()).unwrap();
            let ours = linear(x.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap();
            let theirs = x
                .as_tensor()
                .matmul(&w.as_tensor().t().unwrap())
                .unwrap()
                .broadcast_add(b.as_tensor())
                .unwrap();
            let diff = crate::compare::max_abs_diff(&ours, &theirs).unwrap();
            assert!(diff < 1e-3, "({rows}, {k}, {n}): forward |Δ| = {diff}");
            let no_bias = linear(x.as_tensor(), w.as_tensor(), None).unwrap();
            let diff = crate::compare::max_abs_diff(
                &no_bias,
                &theirs.broadcast_sub(b.as_tensor()).unwrap(),
            )
            .unwrap();
            assert!(
                diff < 1e-3,
                "({rows}, {k}, {n}): no-bias forward |Δ| = {diff}"
            );

            let weights = Tensor::randn(0f32, 1.0, (rows, n), &device).unwrap();
            let grads_ours = (ours * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let grads_theirs = (theirs * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, var) in [("x", &x), ("weight", &w), ("bias", &b)] {
                let a = grads_ours.get(var.as_tensor()).expect("gradient");
                let b = grads_theirs.get(var.as_tensor()).expect("gradient");
                let diff = crate::compare::max_abs_diff(a, b).unwrap();
                assert!(diff < 1e-3, "({rows}, {k}, {n}): d{name} |Δ| = {diff}");
            }
        }
    }
}
