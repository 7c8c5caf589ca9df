//! LayerNorm over the last dimension: the dispatch every LayerNorm of the network
//! calls, and the fused training kernel — (x, γ, β) → LN(x) as one graph node whose
//! backward computes dx, dγ and dβ in one pass over the rows (per-task partial sums
//! of dγ/dβ, added at the end). A composed LayerNorm is nine candle nodes.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{
    add_partials, check_width, contiguous_f32, count_fast_kernel_call, lane_sum_by, rows_per_task,
    runs, with_simd, Kernel, NormWeights,
};

/// LN(x) over the last dimension with the layer's `weights`: in evaluation candle's
/// fused single-pass kernel (no backward pass), in training the fused kernel with its
/// backward ([`fused_layer_norm`]) where it runs, otherwise `reference` (the
/// composed, differentiable ops).
pub fn layer_norm(
    x: &Tensor,
    weights: NormWeights,
    train: bool,
    reference: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    if !train {
        return evaluation_layer_norm(x, weights);
    }
    if runs(Kernel::Training, x) {
        return fused_layer_norm(x, weights.weight, weights.bias, weights.eps);
    }
    reference()
}

/// LN(x) in evaluation: candle's fused single-pass kernel (no backward pass).
pub(crate) fn evaluation_layer_norm(x: &Tensor, weights: NormWeights) -> Result<Tensor> {
    let x = x.contiguous()?;
    candle_nn::ops::layer_norm(&x, weights.weight, weights.bias, weights.eps as f32)
}

/// In-place LayerNorm of one row (mean, then variance of the centred row).
#[inline(always)]
pub(crate) fn normalize_row(row: &mut [f32], weight: &[f32], bias: &[f32], eps: f32) {
    let n = row.len() as f32;
    let mean = lane_sum_by(row, |v| v) / n;
    for value in row.iter_mut() {
        *value -= mean;
    }
    let variance = lane_sum_by(row, |v| v * v) / n;
    let inv_std = 1.0 / (variance + eps).sqrt();
    for ((value, w), b) in row.iter_mut().zip(weight).zip(bias) {
        *value = (*value * inv_std).mul_add(*w, *b);
    }
}

/// Mean and 1/σ of one row (variance of the centred row, as the reference).
#[inline(always)]
pub(crate) fn row_moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum_by(row, |v| v) / n;
    let variance = lane_sum_by(row, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (variance + eps).sqrt())
}

/// out = LN(x) of one row given its moments: ((x − mean)·inv_std)·γ + β.
#[inline(always)]
pub(crate) fn layer_norm_row(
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
pub(crate) fn layer_norm_row_backward(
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
        let (grad_x, grad_weight, grad_bias) = layer_norm_backward(x, weight, grad, self.eps)?;
        Ok((Some(grad_x), Some(grad_weight), Some(grad_bias)))
    }
}

/// The LayerNorm backward in one pass over the rows: `x` (…, D), `weight` γ (D) and
/// the output's gradient `grad` (…, D) → (dx (…, D), dγ (D), dβ (D)).
pub(crate) fn layer_norm_backward(
    x: &Tensor,
    weight: &Tensor,
    grad: &Tensor,
    eps: f32,
) -> Result<(Tensor, Tensor, Tensor)> {
    let width = weight.dim(0)?;
    let rows = x.elem_count() / width;
    let packed = x.contiguous()?.apply_op3_no_bwd(
        &weight.contiguous()?,
        &grad.contiguous()?,
        &LayerNormBackward { eps },
    )?;
    let grad_x = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
    Ok((grad_x, packed.get(rows)?, packed.get(rows + 1)?))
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
pub fn fused_layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps: eps as f32 },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::test_support::*;
    use candle_core::{Device, Var};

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
        let fused = fused_layer_norm(&x, &weight, &bias, 1e-5).unwrap();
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
        let out = fused_layer_norm(xv.as_tensor(), wv.as_tensor(), bv.as_tensor(), 1e-5).unwrap();
        let grads = (out * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let loss_x =
            |x: &Tensor| weighted_sum(&fused_layer_norm(x, &weight, &bias, 1e-5).unwrap(), &probe);
        let loss_w =
            |w: &Tensor| weighted_sum(&fused_layer_norm(&x, w, &bias, 1e-5).unwrap(), &probe);
        let loss_b =
            |b: &Tensor| weighted_sum(&fused_layer_norm(&x, &weight, b, 1e-5).unwrap(), &probe);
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
}
