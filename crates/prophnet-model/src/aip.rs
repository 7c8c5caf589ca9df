//! Anchor-informed proposals: E_AiP = E_prop + E_anch (summation), or attention
//! fusion as the paper's ablation.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::attention::AttentionLayer;
use crate::config::{FusionKind, ModelConfig};

#[derive(Debug, Clone)]
pub struct AipFusion {
    attention: Option<AttentionLayer>,
}

impl AipFusion {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let attention = match cfg.fusion {
            FusionKind::Sum => None,
            FusionKind::Attention => Some(AttentionLayer::new(
                cfg.d_model,
                cfg.attention_heads,
                cfg.attention_ffn,
                cfg.dropout,
                true,
                vb.pp("attention"),
            )?),
        };
        Ok(Self { attention })
    }

    /// `proposals`, `anchors`: (A, K, D) → E_AiP (A, K, D).
    pub fn forward(&self, proposals: &Tensor, anchors: &Tensor, train: bool) -> Result<Tensor> {
        let (_a, _k, _d) = proposals.dims3()?;
        match &self.attention {
            None => proposals + anchors,
            Some(layer) => layer.forward(proposals, Some(anchors), None, train),
        }
    }
}
