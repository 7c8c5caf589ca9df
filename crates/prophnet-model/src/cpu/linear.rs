//! Dense layers: the dispatch every linear layer of the network calls, and the fused
//! training kernel — `y = x·Wᵀ + b` as one graph node, forward on the tiled GEMM of
//! [`super::matmul`] over rayon row blocks, backward dx = g·W and dW = gᵀ·x on
//! candle's GEMM and db = Σ_rows g in one pass. (As candle ops a dense layer is a
//! reshape, a transpose, a matmul and a bias add, each with its own zero-filled
//! gradient buffer in backward.)

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Module, Result, Shape, Tensor,
};
use rayon::prelude::*;

use super::matmul::PackedB;
use super::{
    add_partials, contiguous_f32, count_fast_kernel_call, rows_per_task, runs, with_simd, Kernel,
    LinearWeights,
};

/// `x` (…, in) → (…, out) with the layer's `weights`: with a bias, the fused node
/// ([`fused_linear`]) where the training kernels run — in training for its one-node
/// backward, in evaluation because the tiled GEMM with the bias added in place beats
/// candle's matmul + a separate broadcast add (inference at the SPEC shapes 0.965×,
/// 8 pairs 0.89–0.98; docs/benchmarks.md); otherwise candle's
/// matmul with every leading dimension flattened into one matrix product (candle's
/// `Linear` on a rank-3/4 input broadcasts the weight and runs one small GEMM per
/// batch row; one large GEMM is several times faster for the encoders' (A·B·T, D)
/// activations).
///
/// In evaluation with fixed weights (a loaded model) the packed weight is kept in the
/// layer ([`LinearWeights::packed`], [`super::Prepared`]) instead of being packed again
/// on every call: the same sums in the same order, so the same outputs.
pub fn linear(x: &Tensor, weights: LinearWeights) -> Result<Tensor> {
    if let Some(bias) = weights.bias {
        if runs(Kernel::Training, x) {
            if let Some(packed) = weights.packed {
                if !x.track_op() && super::prepared::fixed(&[weights.weight, bias]) {
                    return packed.with(
                        &[weights.weight, bias],
                        || pack_weight(weights.weight),
                        |packed| {
                            x.contiguous()?.apply_op2_no_bwd(
                                &bias.contiguous()?,
                                &PackedLinear { weight: packed },
                            )
                        },
                    );
                }
            }
            return fused_linear(x, weights.weight, bias);
        }
    }
    let layer = candle_nn::Linear::new(weights.weight.clone(), weights.bias.cloned());
    if x.rank() < 2 {
        return layer.forward(x);
    }
    let dims = x.dims().to_vec();
    let in_dim = dims[dims.len() - 1];
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let out = layer.forward(&x.contiguous()?.reshape((rows, in_dim))?)?;
    let mut shape = dims;
    let last = shape.len() - 1;
    shape[last] = out.dim(1)?;
    out.reshape(shape)
}

/// `y = x·Wᵀ + b` for `x` (…, in), `W` (out, in), `b` (out) as one graph node:
/// forward on the tiled GEMM of [`crate::cpu::matmul`] over rayon row blocks; backward
/// dx = g·W and dW = gᵀ·x on candle's GEMM and db = Σ_rows g in one pass. (As
/// candle ops a dense layer is a reshape, a transpose, a matmul and a bias add, each
/// with its own zero-filled gradient buffer in backward.)
struct Linear;

/// Rows per rayon task of the forward GEMM (a multiple of its 6-row tile).
pub(crate) const LINEAR_ROWS_PER_TASK: usize = 96;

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
        let packed = PackedB::transposed(weight, input);
        Ok(forward_rows(x, xl, &packed, bias, rows, input, out))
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
        let grad_b = column_sums(&grad)?;
        Ok((Some(grad_x), Some(grad_w), Some(grad_b)))
    }
}

/// y = x·Wᵀ + b on the tiled GEMM over rayon row blocks, W packed (`packed`).
fn forward_rows(
    x: &[f32],
    xl: &Layout,
    packed: &PackedB,
    bias: &[f32],
    rows: usize,
    input: usize,
    out: usize,
) -> (CpuStorage, Shape) {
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
                        packed,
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
    (CpuStorage::F32(y), Shape::from(dims))
}

/// W (out, in) packed as the tiled GEMM's B = Wᵀ.
pub(crate) fn pack_weight(weight: &Tensor) -> Result<PackedB> {
    let (_out, input) = weight.dims2()?;
    Ok(PackedB::transposed(&super::f32_values(weight)?, input))
}

/// Evaluation with a weight packed beforehand: `x` (…, in), `b` (out) → (…, out), no
/// backward (the weights are fixed and `x` is not tracked).
struct PackedLinear<'a> {
    weight: &'a PackedB,
}

impl CustomOp2 for PackedLinear<'_> {
    fn name(&self) -> &'static str {
        "packed-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let x = contiguous_f32(xs, xl, "linear")?;
        let bias = contiguous_f32(bs, bl, "linear bias")?;
        let (input, out) = (self.weight.depth(), self.weight.cols());
        let last = xl.dims().last().copied().unwrap_or(0);
        if last != input || input == 0 || bias.len() != out {
            candle_core::bail!(
                "linear: input width {last} and bias of {} for a packed ({out}, {input}) weight",
                bias.len()
            );
        }
        let rows = xl.shape().elem_count() / input;
        Ok(forward_rows(x, xl, self.weight, bias, rows, input, out))
    }
}

/// (…, W) → (W): the sum over all leading dimensions in one pass (candle reduces a
/// leading dimension with a strided scalar loop).
struct ColumnSums;

/// [`ColumnSums`] of `grad` (…, W) → (W), no backward: a dense layer's db.
pub(crate) fn column_sums(grad: &Tensor) -> Result<Tensor> {
    grad.apply_op1_no_bwd(&ColumnSums)
}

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
pub fn fused_linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, Linear)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::{Device, Var};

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
            let fused = fused_linear(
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
                        weighted_sum(&fused_linear(args[0], args[1], args[2]).unwrap(), &probe)
                    };
                    let numeric =
                        finite_difference(&values(inputs[which]), inputs[which].dims(), &loss);
                    assert_close(name, &values(got), &numeric, 1e-2);
                }
            }
        }
    }
}
