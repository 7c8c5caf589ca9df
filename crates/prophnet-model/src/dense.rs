//! A linear layer that multiplies all leading dimensions as one matrix product.
//! candle's `Linear` on a rank-3/4 input broadcasts the weight and runs one small
//! GEMM per batch row; flattening to (rows, in) gives one large GEMM instead, which
//! is several times faster for the encoders' (A·B·T, D) activations.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

#[derive(Debug, Clone)]
pub struct Dense {
    inner: Linear,
}

/// Same keys as `candle_nn::linear` (`weight`, `bias`); fresh parameters start as
/// [`crate::init::linear`] says (seeded).
pub fn dense(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Dense> {
    Ok(Dense {
        inner: crate::init::linear(in_dim, out_dim, true, vb)?,
    })
}

/// Without bias.
pub fn dense_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Dense> {
    Ok(Dense {
        inner: crate::init::linear(in_dim, out_dim, false, vb)?,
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
        }
    }

    /// The layer restricted to outputs `start..start + len` (shares the weights).
    pub fn outputs(&self, start: usize, len: usize) -> Result<Self> {
        Ok(Self {
            inner: Linear::new(
                self.inner.weight().narrow(0, start, len)?,
                self.inner
                    .bias()
                    .map(|b| b.narrow(0, start, len))
                    .transpose()?,
            ),
        })
    }
}

impl Module for Dense {
    /// `x`: (…, in) → (…, out).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(bias) = self.inner.bias() {
            if crate::cpu::in_training_scope() && crate::cpu::training::applies(x) {
                // One op with a fused backward (crate::cpu::training::linear).
                return crate::cpu::training::linear(x, self.inner.weight(), bias);
            }
        }
        if x.rank() < 2 {
            return self.inner.forward(x);
        }
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let out = self
            .inner
            .forward(&x.contiguous()?.reshape((rows, in_dim))?)?;
        let mut shape = dims;
        let last = shape.len() - 1;
        shape[last] = out.dim(1)?;
        out.reshape(shape)
    }
}
