//! Proposal generation: K learnable, orthogonally initialised queries attend to the
//! full history encoding F_hist through cross-attention → E_prop (K × D).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::attention::AttentionLayer;
use crate::config::{ModelConfig, QueryInit};
use crate::init::ParamInit;

#[derive(Debug, Clone)]
pub struct ProposalGenerator {
    /// (K, D) learnable proposal queries Q_prop.
    pub queries: Tensor,
    layers: Vec<AttentionLayer>,
}

impl ProposalGenerator {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let (k, d) = (cfg.num_proposals, cfg.d_model);
        let init = match cfg.query_init {
            QueryInit::Orthogonal => ParamInit::OrthogonalRows,
            QueryInit::Random => ParamInit::Normal {
                std: 1.0 / (d as f64).sqrt(),
            },
        };
        let queries = crate::init::param(&vb, (k, d), "queries", init)?;
        let layers = (0..cfg.cross_attention_layers)
            .map(|i| {
                AttentionLayer::new(
                    d,
                    cfg.attention_heads,
                    cfg.attention_ffn,
                    cfg.dropout,
                    true,
                    vb.pp(format!("layers.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self { queries, layers })
    }

    /// `history_encoding`: F_hist (A, T, D), `history_mask`: (A, T) → E_prop (A, K, D).
    pub fn forward(
        &self,
        history_encoding: &Tensor,
        history_mask: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let (a, _t, d) = history_encoding.dims3()?;
        let (k, _) = self.queries.dims2()?;
        let mut x = self
            .queries
            .unsqueeze(0)?
            .broadcast_as((a, k, d))?
            .contiguous()?;
        for layer in &self.layers {
            x = layer.forward(&x, Some(history_encoding), Some(history_mask), train)?;
        }
        Ok(x)
    }
}
