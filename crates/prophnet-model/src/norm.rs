//! LayerNorm and softmax with a train/eval switch. candle's fused
//! `ops::layer_norm` / `ops::softmax_last_dim` kernels have no backward pass
//! (gradients silently stop there), so training (`train = true`) runs ops with a
//! backward (our fused kernel, or composed primitives on the reference path);
//! evaluation uses the fused single-pass kernels. The choice depends only on the
//! flag and the kernel set, so a model and its saved-and-reloaded copy give
//! bit-identical outputs in either mode.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// LayerNorm over the last dimension, with weight and bias (keys `weight`, `bias`).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub(crate) weight: Tensor,
    pub(crate) bias: Tensor,
    pub(crate) eps: f64,
}

/// Same signature as `candle_nn::layer_norm`.
pub fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get_with_hints(size, "weight", Init::Const(1.0))?,
        bias: vb.get_with_hints(size, "bias", Init::Const(0.0))?,
        eps,
    })
}

impl LayerNorm {
    /// The parameters as the CPU kernels take them.
    pub fn weights(&self) -> crate::cpu::NormWeights<'_> {
        crate::cpu::NormWeights {
            weight: &self.weight,
            bias: &self.bias,
            eps: self.eps,
        }
    }

    /// `x`: (…, size) ([`crate::cpu::layer_norm`]; the composed ops of
    /// [`Module::forward`] are its reference).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        crate::cpu::layer_norm(x, self.weights(), train, || self.forward(x))
    }
}

impl Module for LayerNorm {
    /// The differentiable (composed) path.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centered = x.broadcast_sub(&mean)?;
        let variance = centered.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centered.broadcast_div(&(variance + self.eps)?.sqrt()?)?;
        normed
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// Softmax over the last dimension (fused kernel when not training).
pub fn softmax_last(x: &Tensor, train: bool) -> Result<Tensor> {
    if train {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}
