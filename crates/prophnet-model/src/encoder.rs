//! The sequence encoders G_hist, G_rela and G_road: an input projection followed by
//! gMLP blocks (or the MLP / 1-D CNN ablations), over a fixed-length sequence.

use candle_core::{Module, Result, Tensor};
use candle_nn::{conv1d, linear, Conv1d, Conv1dConfig, Linear, VarBuilder};

use crate::config::{EncoderKind, ModelConfig};
use crate::gmlp::GmlpBlock;
use crate::norm::{layer_norm, LayerNorm};

/// A residual block of one of the ablation encoders.
#[derive(Debug, Clone)]
enum AblationBlock {
    Mlp {
        norm: LayerNorm,
        fc1: Linear,
        fc2: Linear,
    },
    Cnn {
        norm: LayerNorm,
        conv: Conv1d,
        fc: Linear,
    },
}

impl AblationBlock {
    fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (n, s, _d) = x.dims3()?;
        match self {
            AblationBlock::Mlp { norm, fc1, fc2 } => {
                x + fc2.forward(&fc1.forward(&norm.forward(x)?)?.gelu()?)?
            }
            AblationBlock::Cnn { norm, conv, fc } => {
                // Padded steps are zeroed before the convolution so they don't leak.
                let h = norm.forward(x)?.broadcast_mul(&mask.reshape((n, s, 1))?)?;
                let h = conv
                    .forward(&h.transpose(1, 2)?.contiguous()?)?
                    .transpose(1, 2)?;
                x + fc.forward(&h.gelu()?)?
            }
        }
    }
}

#[derive(Debug, Clone)]
enum Blocks {
    Gmlp(Vec<GmlpBlock>),
    Ablation(Vec<AblationBlock>),
}

/// Encodes (N, S, F_in) sequences to (N, S, D).
#[derive(Debug, Clone)]
pub struct SequenceEncoder {
    input: Linear,
    blocks: Blocks,
    norm: LayerNorm,
}

impl SequenceEncoder {
    pub fn new(
        cfg: &ModelConfig,
        input_features: usize,
        sequence: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let d = cfg.d_model;
        let blocks = match cfg.encoder {
            EncoderKind::Gmlp => Blocks::Gmlp(
                (0..cfg.gmlp_depth)
                    .map(|i| {
                        GmlpBlock::new(d, cfg.gmlp_ffn, sequence, vb.pp(format!("blocks.{i}")))
                    })
                    .collect::<Result<_>>()?,
            ),
            EncoderKind::Mlp => Blocks::Ablation(
                (0..cfg.gmlp_depth)
                    .map(|i| {
                        let vb = vb.pp(format!("blocks.{i}"));
                        Ok(AblationBlock::Mlp {
                            norm: layer_norm(d, 1e-5, vb.pp("norm"))?,
                            fc1: linear(d, 2 * cfg.gmlp_ffn, vb.pp("fc1"))?,
                            fc2: linear(2 * cfg.gmlp_ffn, d, vb.pp("fc2"))?,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
            EncoderKind::Cnn1d => Blocks::Ablation(
                (0..cfg.gmlp_depth)
                    .map(|i| {
                        let vb = vb.pp(format!("blocks.{i}"));
                        let conv_cfg = Conv1dConfig {
                            padding: 1,
                            ..Default::default()
                        };
                        Ok(AblationBlock::Cnn {
                            norm: layer_norm(d, 1e-5, vb.pp("norm"))?,
                            conv: conv1d(d, cfg.gmlp_ffn, 3, conv_cfg, vb.pp("conv"))?,
                            fc: linear(cfg.gmlp_ffn, d, vb.pp("fc"))?,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
        };
        Ok(Self {
            input: linear(input_features, d, vb.pp("input"))?,
            blocks,
            norm: layer_norm(d, 1e-5, vb.pp("norm"))?,
        })
    }

    /// `x`: (N, S, F_in), `mask`: (N, S) → (N, S, D).
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (_n, _s, _f) = x.dims3()?;
        let mut h = self.input.forward(x)?;
        match &self.blocks {
            Blocks::Gmlp(blocks) => {
                for block in blocks {
                    h = block.forward(&h, mask)?;
                }
            }
            Blocks::Ablation(blocks) => {
                for block in blocks {
                    h = block.forward(&h, mask)?;
                }
            }
        }
        self.norm.forward(&h)
    }
}
