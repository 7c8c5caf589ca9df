//! gMLP (Liu et al. 2021, "Pay Attention to MLPs") with a masked spatial gating
//! unit: the uniform encoder of ProphNet's three input sources.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::dense::{dense, Dense};
use crate::norm::{layer_norm, LayerNorm};

/// Spatial gating unit: split z into (u, v), v ← LayerNorm(v), v ← W·v + b across
/// the S sequence positions (padded positions masked out of the mixing), out = u ⊙ v.
#[derive(Debug, Clone)]
pub struct SpatialGatingUnit {
    pub(crate) norm: LayerNorm,
    /// (S, S): row s mixes every position into position s.
    pub(crate) spatial_weight: Tensor,
    /// (S)
    pub(crate) spatial_bias: Tensor,
    ffn: usize,
}

impl SpatialGatingUnit {
    pub fn new(sequence: usize, ffn: usize, vb: VarBuilder) -> Result<Self> {
        let eps = 1e-3 / sequence as f64;
        // Near 0 (the gate starts as ≈ the bias, 1), as the gMLP paper prescribes.
        let spatial_weight = crate::init::param(
            &vb,
            (sequence, sequence),
            "spatial_weight",
            crate::init::ParamInit::Uniform { bound: eps },
        )?;
        let spatial_bias = crate::init::param(
            &vb,
            sequence,
            "spatial_bias",
            crate::init::ParamInit::Const(1.0),
        )?;
        Ok(Self {
            norm: layer_norm(ffn, 1e-5, vb.pp("norm"))?,
            spatial_weight,
            spatial_bias,
            ffn,
        })
    }

    /// A unit from its parameters (tests).
    #[cfg(test)]
    pub(crate) fn from_parts(
        norm: LayerNorm,
        spatial_weight: Tensor,
        spatial_bias: Tensor,
    ) -> Self {
        let ffn = norm.weight.dims1().unwrap_or(0);
        Self {
            norm,
            spatial_weight,
            spatial_bias,
            ffn,
        }
    }

    /// The composed unit (the reference the fast kernels are tested against):
    /// `z`: (N, S, 2·D_ffn) after GELU, `mask`: (N, S) with 1 for valid steps → (N, S, D_ffn).
    pub fn reference(&self, z: &Tensor, mask: &Tensor, train: bool) -> Result<Tensor> {
        let (n, s, width) = z.dims3()?;
        if width != 2 * self.ffn {
            candle_core::bail!("spatial gating expects width {}, got {width}", 2 * self.ffn);
        }
        let u = z.narrow(D::Minus1, 0, self.ffn)?;
        let v = self
            .norm
            .forward_t(&z.narrow(D::Minus1, self.ffn, self.ffn)?, train)?;
        // W·(mask ⊙ v) = (W ⊙ mask as columns)·v: the mask goes into the (N, S, S)
        // mixing weights, so v is mixed by one batched matmul without transposes.
        let weights = self
            .spatial_weight
            .unsqueeze(0)?
            .broadcast_mul(&mask.reshape((n, 1, s))?)?;
        let mixed = weights
            .matmul(&v.contiguous()?)?
            .broadcast_add(&self.spatial_bias.reshape((1, s, 1))?)?;
        u.mul(&mixed)
    }

    /// Like [`SpatialGatingUnit::reference`] but only for sequence position `at`:
    /// `z`: (N, S, 2·D_ffn) → (N, D_ffn). One row of the spatial weight instead of
    /// the whole S × S mixing.
    pub fn reference_at(
        &self,
        z: &Tensor,
        mask: &Tensor,
        at: usize,
        train: bool,
    ) -> Result<Tensor> {
        let (n, s, _width) = z.dims3()?;
        let u = z
            .narrow(1, at, 1)?
            .narrow(D::Minus1, 0, self.ffn)?
            .squeeze(1)?;
        let v = self
            .norm
            .forward_t(&z.narrow(D::Minus1, self.ffn, self.ffn)?, train)?;
        let row = self.spatial_weight.narrow(0, at, 1)?; // (1, S)
        let weights = row.broadcast_mul(mask)?.reshape((n, 1, s))?; // mask folded in
        let mixed = weights.matmul(&v.contiguous()?)?.squeeze(1)?; // (N, D_ffn)
        let mixed = mixed.broadcast_add(&self.spatial_bias.narrow(0, at, 1)?)?;
        u.mul(&mixed)
    }

    /// The parameters as the CPU kernels take them.
    pub fn weights(&self) -> crate::cpu::GatingWeights<'_> {
        crate::cpu::GatingWeights {
            norm: self.norm.weights(),
            spatial_weight: &self.spatial_weight,
            spatial_bias: &self.spatial_bias,
        }
    }
}

/// One pre-norm gMLP block: x + W_out(SGU(GELU(W_in(LayerNorm(x))))).
#[derive(Debug, Clone)]
pub struct GmlpBlock {
    pub(crate) norm: LayerNorm,
    pub(crate) channel_in: Dense,
    pub(crate) gating: SpatialGatingUnit,
    pub(crate) channel_out: Dense,
}

impl GmlpBlock {
    pub fn new(d_model: usize, ffn: usize, sequence: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: layer_norm(d_model, 1e-5, vb.pp("norm"))?,
            channel_in: dense(d_model, 2 * ffn, vb.pp("channel_in"))?,
            gating: SpatialGatingUnit::new(sequence, ffn, vb.pp("gating"))?,
            channel_out: dense(ffn, d_model, vb.pp("channel_out"))?,
        })
    }

    /// `x`: (N, S, D), `mask`: (N, S) → (N, S, D).
    pub fn forward(&self, x: &Tensor, mask: &Tensor, train: bool) -> Result<Tensor> {
        let (_n, _s, _d) = x.dims3()?;
        let z = crate::cpu::norm_linear(
            x,
            self.norm.weights(),
            self.channel_in.weights(),
            train,
            || {
                self.channel_in
                    .forward_t(&self.norm.forward_t(x, train)?, train)
            },
        )?;
        let gated = crate::cpu::gelu_gate(&z, mask, self.gating.weights(), train, |z| {
            self.gating.reference(z, mask, train)
        })?;
        x + self.channel_out.forward_t(&gated, train)?
    }

    /// The block's output at position `at` only: `x`: (N, S, D) → (N, D).
    pub fn forward_at(&self, x: &Tensor, mask: &Tensor, at: usize, train: bool) -> Result<Tensor> {
        let (n, _s, d) = x.dims3()?;
        let gated = crate::cpu::gelu_gate_at(
            x,
            self.norm.weights(),
            mask,
            self.channel_in.weights(),
            self.gating.weights(),
            at,
            train,
            || {
                let normed = self.norm.forward_t(x, train)?;
                let z = crate::cpu::gelu(&self.channel_in.forward_t(&normed, train)?)?;
                self.gating.reference_at(&z, mask, at, train)
            },
        )?;
        x.narrow(1, at, 1)?.reshape((n, d))? + self.channel_out.forward_t(&gated, train)?
    }

    /// The parameters as the CPU kernels take them.
    pub fn weights(&self) -> crate::cpu::BlockWeights<'_> {
        crate::cpu::BlockWeights {
            norm: self.norm.weights(),
            channel_in: self.channel_in.weights(),
            gating: self.gating.weights(),
            channel_out: self.channel_out.weights(),
        }
    }
}
