//! A register-blocked single-threaded GEMM core for the fused CPU kernels
//! ([`crate::cpu::encoder`], [`crate::cpu::attention`]): 6 × 16 output tiles held in 12
//! AVX2 registers (plus two for a row of the right operand and one broadcast: 15 of
//! the 16), the right operand packed into 16-column panels, rows packed per call.
//! The kernels are compiled for pulp's x86-v3 level (AVX2 + FMA) on every x86 CPU,
//! AVX-512 ones included (pulp's `x86-v4` is off), so the tile is sized for 16 ymm
//! registers: the earlier 12 × 32 tile (48 registers' worth) spilled, and replacing
//! it made the encoders 0.6× and a paper-preset training step 0.7× as long
//! (docs/benchmarks.md). The kernels call it from inside their rayon tasks on cache-resident
//! blocks (a chunk of encoder rows, one attention head), where candle's matmul — a
//! parallel call per product — cannot go. Linear layers use candle's matmul.
//! Callers run it under [`crate::cpu::with_simd`] so that it is compiled for the
//! CPU's widest SIMD, and only on CPUs with FMA ([`cpu_has_fma`]).

/// Output tile: MR rows × NR columns.
const MR: usize = 6;
const NR: usize = 16;

/// Whether the CPU has fused multiply-add (without it `mul_add` is a library call
/// and the fused kernels would be slower than candle's ops).
pub fn cpu_has_fma() -> bool {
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
pub struct PackedB {
    data: Vec<f32>,
    depth: usize,
    cols: usize,
}

impl PackedB {
    /// K: the depth of the product.
    pub fn depth(&self) -> usize {
        self.depth
    }

    /// N: the columns of B.
    pub fn cols(&self) -> usize {
        self.cols
    }

    fn reset(&mut self, depth: usize, cols: usize) {
        self.depth = depth;
        self.cols = cols;
        self.data.clear();
        self.data.resize(cols.div_ceil(NR) * depth * NR, 0.0);
    }

    /// A new B = Wᵀ from W stored row-major (N rows of `depth` = K values), e.g. a
    /// dense layer's (out, in) weight.
    pub(crate) fn transposed(weight: &[f32], depth: usize) -> Self {
        let mut packed = Self::default();
        packed.pack_transposed(weight.chunks_exact(depth), depth);
        packed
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
    // A as [micro block][k][i], zero-padded. A full micro block is written in order,
    // MR rows' k-th values at a time (a scattered store per value was 3–10 % of a
    // kernel's time).
    a_pack.clear();
    a_pack.resize(micro_blocks * k * MR, 0.0);
    for (micro, target) in a_pack.chunks_exact_mut(k * MR).enumerate() {
        let first = micro * MR;
        if rows - first >= MR {
            let sources: [&[f32]; MR] = std::array::from_fn(|i| &a_row(first + i)[..k]);
            for (kk, column) in target.chunks_exact_mut(MR).enumerate() {
                for (value, source) in column.iter_mut().zip(&sources) {
                    *value = source[kk];
                }
            }
        } else {
            for r in first..rows {
                for (kk, &value) in a_row(r)[..k].iter().enumerate() {
                    target[kk * MR + r - first] = value;
                }
            }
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

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::{gemm_rows, PackedB};
    use crate::cpu::with_simd;

    /// Against candle's matmul, with sizes that leave partial tiles, a bias, an
    /// output stride and offset, and both ways of packing the right operand.
    #[test]
    fn gemm_rows_matches_candle() {
        let device = Device::Cpu;
        for (rows, k, n) in [(1, 3, 1), (13, 7, 33), (150, 64, 70), (73, 256, 100)] {
            let a = Tensor::randn(0f32, 1.0, (rows, k), &device).unwrap();
            let w = Tensor::randn(0f32, 1.0, (n, k), &device).unwrap();
            let bias = Tensor::randn(0f32, 1.0, n, &device).unwrap();
            let expected = a
                .matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&bias)
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            let a_values = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let w_values = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let w_t = w.t().unwrap().contiguous().unwrap();
            let w_t_values = w_t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let bias_values = bias.to_vec1::<f32>().unwrap();
            for transposed in [true, false] {
                let mut packed = PackedB::default();
                if transposed {
                    packed.pack_transposed(w_values.chunks_exact(k), k);
                } else {
                    packed.pack_rows(w_t_values.chunks_exact(n), n);
                }
                let (stride, offset) = (n + 5, 3);
                let mut out = vec![0f32; rows * stride];
                let mut a_pack = Vec::new();
                with_simd(|| {
                    gemm_rows(
                        |r| &a_values[r * k..(r + 1) * k],
                        rows,
                        &packed,
                        Some(&bias_values),
                        &mut out,
                        stride,
                        offset,
                        &mut a_pack,
                    )
                });
                let mut worst = 0f32;
                for (r, expected_row) in expected.iter().enumerate() {
                    for (c, e) in expected_row.iter().enumerate() {
                        worst = worst.max((out[r * stride + offset + c] - e).abs());
                    }
                }
                assert!(
                    worst < 1e-3,
                    "({rows}, {k}, {n}), transposed {transposed}: |Δ| {worst}"
                );
            }
        }
    }
}
