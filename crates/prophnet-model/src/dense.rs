//! A linear layer over the last dimension (keys `weight`, `bias`, as candle-nn's);
//! its forward is [`crate::cpu::linear`] (all leading dimensions as one matrix
//! product; one fused node in training).

use candle_core::{Result, Tensor};
use candle_nn::{Linear, VarBuilder};

#[derive(Debug, Clone)]
pub struct Dense {
    inner: Linear,
    /// The weight packed for the tiled GEMM, kept once the weights are fixed.
    packed: crate::cpu::Prepared<crate::cpu::matmul::PackedB>,
}

/// Same keys as `candle_nn::linear` (`weight`, `bias`); fresh parameters start as
/// [`crate::init::linear`] says (seeded).
pub fn dense(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Dense> {
    Ok(Dense {
        inner: crate::init::linear(in_dim, out_dim, true, vb)?,
        packed: Default::default(),
    })
}

/// Without bias.
pub fn dense_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Dense> {
    Ok(Dense {
        inner: crate::init::linear(in_dim, out_dim, false, vb)?,
        packed: Default::default(),
    })
}

impl Dense {
    /// (out, in)
    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    /// (out)
    pub fn bias(&self) -> Option<&Tensor> {
        self.inner.bias()
    }

    /// The parameters as the CPU kernels take them.
    pub fn weights(&self) -> crate::cpu::LinearWeights<'_> {
        crate::cpu::LinearWeights {
            weight: self.inner.weight(),
            bias: self.inner.bias(),
            packed: Some(&self.packed),
        }
    }

    /// `x`: (…, in) → (…, out) ([`crate::cpu::linear`]). The same computation in
    /// training and evaluation; `_train` keeps the signature of the other layers.
    pub fn forward_t(&self, x: &Tensor, _train: bool) -> Result<Tensor> {
        crate::cpu::linear(x, self.weights())
    }
}
