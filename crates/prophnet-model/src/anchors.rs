//! Anchor learning: self-attention over AcSR; the target token R_1 → an MLP → K
//! anchor embeddings E_anch, and a linear head predicting one endpoint per anchor.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::dense::{dense, Dense};
use crate::norm::{layer_norm, LayerNorm};

use crate::attention::AttentionLayer;
use crate::config::{AnchorKind, ModelConfig};

#[derive(Debug, Clone)]
pub struct AnchorLearner {
    layers: Vec<AttentionLayer>,
    norm: LayerNorm,
    anchor_hidden: Dense,
    anchor_out: Dense,
    endpoint_head: Dense,
    /// Re-embeds endpoints for the anchor-point ablation.
    point_embed: Option<(Dense, Dense)>,
    k: usize,
    output_scale: f64,
}

/// What anchor learning produces.
#[derive(Debug, Clone)]
pub struct AnchorOutput {
    /// E_anch (A, K, D)
    pub embeddings: Tensor,
    /// (A, K, 2) predicted endpoints (agent frame).
    pub endpoints: Tensor,
    /// R_1, the target token after self-attention (A, D).
    pub target_token: Tensor,
}

impl AnchorLearner {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        let k = cfg.num_proposals;
        let layers = (0..cfg.self_attention_layers)
            .map(|i| {
                AttentionLayer::new(
                    d,
                    cfg.attention_heads,
                    cfg.attention_ffn,
                    cfg.dropout,
                    false,
                    vb.pp(format!("layers.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        let point_embed = match cfg.anchors {
            AnchorKind::Embedding => None,
            AnchorKind::Points => Some((
                dense(2, d, vb.pp("point_embed.fc1"))?,
                dense(d, d, vb.pp("point_embed.fc2"))?,
            )),
        };
        Ok(Self {
            layers,
            norm: layer_norm(d, 1e-5, vb.pp("norm"))?,
            anchor_hidden: dense(d, d, vb.pp("anchor_mlp.fc1"))?,
            anchor_out: dense(d, k * d, vb.pp("anchor_mlp.fc2"))?,
            endpoint_head: dense(d, 2, vb.pp("endpoint_head"))?,
            point_embed,
            k,
            output_scale: cfg.output_scale,
        })
    }

    /// `scene`: AcSR S (A, 1 + B + L, D), `scene_mask`: (A, 1 + B + L).
    pub fn forward(
        &self,
        scene: &Tensor,
        scene_mask: &Tensor,
        train: bool,
    ) -> Result<AnchorOutput> {
        let (a, _s, d) = scene.dims3()?;
        let mut x = scene.clone();
        // Only R_1 is read after the last layer: it runs for the target token alone
        // (same result as the full layer at token 0, a third of the work).
        let Some((last, rest)) = self.layers.split_last() else {
            candle_core::bail!("anchor learning needs at least one self-attention layer")
        };
        for layer in rest {
            x = layer.forward(&x, None, Some(scene_mask), train)?;
        }
        let first = last.forward_first(&x, Some(scene_mask), train)?;
        let target_token = self.norm.forward_t(&first.squeeze(1)?, train)?;
        let hidden = crate::cpu::gelu(&self.anchor_hidden.forward_t(&target_token, train)?)?;
        let embeddings = self
            .anchor_out
            .forward_t(&hidden, train)?
            .reshape((a, self.k, d))?;
        let endpoints = (self.endpoint_head.forward_t(&embeddings, train)? * self.output_scale)?;
        let embeddings = match &self.point_embed {
            None => embeddings,
            Some((fc1, fc2)) => {
                let hidden = fc1.forward_t(&(&endpoints / self.output_scale)?, train)?;
                fc2.forward_t(&crate::cpu::gelu(&hidden)?, train)?
            }
        };
        Ok(AnchorOutput {
            embeddings,
            endpoints,
            target_token,
        })
    }
}
