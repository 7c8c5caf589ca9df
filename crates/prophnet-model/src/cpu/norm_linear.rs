//! LayerNorm then a dense layer, y = LN(x)·Wᵀ + b, as one training node: the forward
//! normalises each task's rows into a scratch block and runs the tiled GEMM of
//! [`super::matmul`] on it, so LN(x) is neither written whole nor kept for the
//! backward; the backward recomputes LN(x) (one pass over x) for dW, then chains dx
//! through the LayerNorm backward. A gMLP block's channel projection: the block's
//! input is kept anyway (its residual), and LN(x) was one more activation of the
//! block's width held from the forward until the end of the backward.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::layer_norm::{fused_layer_norm, layer_norm_backward, layer_norm_row, row_moments};
use super::linear::{column_sums, LINEAR_ROWS_PER_TASK};
use super::matmul::PackedB;
use super::NormWeights;
use super::{contiguous_f32, count_fast_kernel_call, runs, with_simd, Kernel, LinearWeights};

/// LN(`x`)·Wᵀ + b with the norm's and the layer's weights: `x` (…, D) → (…, out).
/// In training the fused node where the training kernels run and the layer has a
/// bias; otherwise `reference` (the LayerNorm and the dense layer, each dispatched
/// on its own).
pub fn norm_linear(
    x: &Tensor,
    norm: NormWeights,
    layer: LinearWeights,
    train: bool,
    reference: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    match layer.bias {
        Some(bias) if train && runs(Kernel::Training, x) => {
            fused_norm_linear(x, norm, layer.weight, bias)
        }
        _ => reference(),
    }
}

/// The fused node: `x` (…, D), the LayerNorm's γ, β (D) and ε, `weight` (out, D),
/// `bias` (out) → (…, out).
pub fn fused_norm_linear(
    x: &Tensor,
    norm: NormWeights,
    weight: &Tensor,
    bias: &Tensor,
) -> Result<Tensor> {
    let (out, width) = weight.dims2()?;
    if norm.weight.dims1()? != width || bias.dims1()? != out {
        candle_core::bail!(
            "norm-linear: LayerNorm of {:?} and bias of {:?} for a ({out}, {width}) weight",
            norm.weight.dims(),
            bias.dims()
        );
    }
    // [γ | β | W | b] flattened: one graph node whose gradient splits back to the four.
    let params = Tensor::cat(&[norm.weight, norm.bias, &weight.flatten_all()?, bias], 0)?;
    x.contiguous()?.apply_op2(
        &params,
        NormLinear {
            eps: norm.eps as f32,
            width,
            out,
        },
    )
}

/// (x, [γ | β | W | b]) → LN(x)·Wᵀ + b.
struct NormLinear {
    eps: f32,
    /// D: the width of x and of the LayerNorm.
    width: usize,
    /// The layer's outputs.
    out: usize,
}

impl NormLinear {
    /// The rows of `x` (…, D), checking its width.
    fn rows(&self, x: &Shape) -> Result<usize> {
        match x.dims().last() {
            Some(&last) if last == self.width => Ok(x.elem_count() / self.width),
            _ => candle_core::bail!("norm-linear: input {:?} for width {}", x.dims(), self.width),
        }
    }

    /// γ, β, W, b out of the flat parameters.
    fn split<'a>(&self, params: &'a [f32]) -> Result<[&'a [f32]; 4]> {
        let (d, out) = (self.width, self.out);
        if params.len() != 2 * d + out * d + out {
            candle_core::bail!(
                "norm-linear: {} parameters for width {d}, {out} outputs",
                params.len()
            );
        }
        let (gamma, rest) = params.split_at(d);
        let (beta, rest) = rest.split_at(d);
        let (weight, bias) = rest.split_at(out * d);
        Ok([gamma, beta, weight, bias])
    }
}

impl CustomOp2 for NormLinear {
    fn name(&self) -> &'static str {
        "train-norm-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        count_fast_kernel_call();
        let x = contiguous_f32(xs, xl, "norm-linear")?;
        let [gamma, beta, weight, bias] =
            self.split(contiguous_f32(ps, pl, "norm-linear parameters")?)?;
        let (d, out) = (self.width, self.out);
        let rows = self.rows(xl.shape())?;
        let packed = PackedB::transposed(weight, d);
        let mut y = vec![0f32; rows * out];
        y.par_chunks_mut(LINEAR_ROWS_PER_TASK * out)
            .zip(x.par_chunks(LINEAR_ROWS_PER_TASK * d))
            .for_each_init(
                || (Vec::new(), Vec::new()),
                |(a_pack, normed), (y, x)| {
                    with_simd(
                        #[inline(always)]
                        || {
                            normed.resize(x.len(), 0.0);
                            for (row, normed) in x.chunks_exact(d).zip(normed.chunks_exact_mut(d)) {
                                layer_norm_row(
                                    row,
                                    row_moments(row, self.eps),
                                    gamma,
                                    beta,
                                    normed,
                                );
                            }
                            super::matmul::gemm_rows(
                                |r| &normed[r * d..(r + 1) * d],
                                x.len() / d,
                                &packed,
                                Some(bias),
                                y,
                                out,
                                0,
                                a_pack,
                            )
                        },
                    )
                },
            );
        let mut dims = xl.dims().to_vec();
        *dims.last_mut().expect("rank ≥ 1") = out;
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (d, out) = (self.width, self.out);
        let rows = self.rows(x.shape())?;
        let params = params.detach();
        let gamma = params.narrow(0, 0, d)?;
        let beta = params.narrow(0, d, d)?;
        let weight = params.narrow(0, 2 * d, out * d)?.reshape((out, d))?;
        let x = x.detach();
        let grad = grad.detach().contiguous()?.reshape((rows, out))?;
        // LN(x) again (its inputs are detached: no graph), only while dW needs it.
        let norm = NormWeights {
            weight: &gamma,
            bias: &beta,
            eps: f64::from(self.eps),
        };
        let grad_weight = {
            let normed = fused_layer_norm(&x, norm.weight, norm.bias, norm.eps)?;
            grad.t()?.matmul(&normed.reshape((rows, d))?)?
        };
        let grad_normed = grad.matmul(&weight)?.reshape(x.shape())?;
        let grad_bias = column_sums(&grad)?;
        let (grad_x, grad_gamma, grad_beta) =
            layer_norm_backward(&x, &gamma, &grad_normed, self.eps)?;
        let grad_params = Tensor::cat(
            &[
                &grad_gamma,
                &grad_beta,
                &grad_weight.flatten_all()?,
                &grad_bias,
            ],
            0,
        )?;
        Ok((Some(grad_x), Some(grad_params)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::{Device, Var};

    #[test]
    fn norm_linear_matches_the_two_ops_and_finite_differences() {
        if skip_without_fma("norm_linear_matches_the_two_ops_and_finite_differences") {
            return;
        }
        let device = Device::Cpu;
        // More rows than one task, so that the forward splits them.
        let (rows, width, out) = (LINEAR_ROWS_PER_TASK + 7, 6, 5);
        let x = Tensor::randn(0.5f32, 2.0, (rows, width), &device).unwrap();
        let gamma = Tensor::randn(1f32, 0.5, width, &device).unwrap();
        let beta = Tensor::randn(0f32, 0.5, width, &device).unwrap();
        let weight = Tensor::randn(0f32, 0.5, (out, width), &device).unwrap();
        let bias = Tensor::randn(0f32, 0.5, out, &device).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (rows, out), &device).unwrap();
        let run = |args: [&Tensor; 5]| -> Tensor {
            let norm = NormWeights {
                weight: args[1],
                bias: args[2],
                eps: 1e-5,
            };
            fused_norm_linear(args[0], norm, args[3], args[4]).unwrap()
        };
        let inputs = [&x, &gamma, &beta, &weight, &bias];
        let before = crate::cpu::fast_kernel_calls();
        let fused = run(inputs);
        assert!(
            crate::cpu::fast_kernel_calls() > before,
            "the kernel did not run"
        );
        // The two fused ops one after the other: the same sums, so the same values.
        let two_ops = super::super::linear::fused_linear(
            &fused_layer_norm(&x, &gamma, &beta, 1e-5).unwrap(),
            &weight,
            &bias,
        )
        .unwrap();
        assert_eq!(values(&fused), values(&two_ops));
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let grads = (run([0, 1, 2, 3, 4].map(|i| vars[i].as_tensor())) * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (which, (name, var)) in ["dx", "dγ", "dβ", "dW", "db"].iter().zip(&vars).enumerate() {
            let loss = |t: &Tensor| {
                let mut args = inputs;
                args[which] = t;
                weighted_sum(&run(args), &probe)
            };
            let analytic = values(grads.get(var.as_tensor()).unwrap());
            let numeric = finite_difference(&values(inputs[which]), inputs[which].dims(), &loss);
            assert_close(name, &analytic, &numeric, 2e-2);
        }
    }
}
