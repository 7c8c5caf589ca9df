//! Analytic FLOP count per agent and parameter count.
//!
//! Convention: one multiply-add counts as **two** FLOPs (papers often quote
//! multiply-adds, i.e. half of this figure; `macs_per_agent` gives that number).
//! Only matrix products are counted (linear layers, gMLP spatial mixing, attention
//! scores and weighted sums, 1-D convolutions); element-wise work (norms,
//! activations, softmax, NMS) is left out — it is below 2 % at the paper's shapes.

use candle_nn::VarMap;

use crate::config::{EncoderKind, FusionKind, ModelConfig};

/// Input sizes a FLOP count depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shapes {
    pub neighbors: usize,
    pub polylines: usize,
}

impl Shapes {
    /// The SPEC latency shapes: B = 32 neighbours, L = 128 polylines.
    pub fn spec() -> Self {
        Self {
            neighbors: 32,
            polylines: 128,
        }
    }
}

fn encoder_macs(cfg: &ModelConfig, sequence: usize, input: usize) -> u64 {
    let (s, d, f) = (sequence as u64, cfg.d_model as u64, cfg.gmlp_ffn as u64);
    let per_block = match cfg.encoder {
        EncoderKind::Gmlp => s * d * 2 * f + f * s * s + s * f * d,
        EncoderKind::Mlp => s * d * 2 * f + s * 2 * f * d,
        EncoderKind::Cnn1d => s * d * f * 3 + s * f * d,
    };
    s * input as u64 * d + cfg.gmlp_depth as u64 * per_block
}

fn attention_macs(cfg: &ModelConfig, queries: usize, keys: usize) -> u64 {
    let (q, k, d, f) = (
        queries as u64,
        keys as u64,
        cfg.d_model as u64,
        cfg.attention_ffn as u64,
    );
    q * d * d + 2 * k * d * d + 2 * q * k * d + q * d * d + 2 * q * d * f
}

/// One query against `keys` with the key and value projections folded onto the query
/// ([`crate::attention::MultiHeadAttention::forward_single_query`]): the query, folded
/// key, folded value and output projections (D² each), scores and pooling over the keys
/// per head, and the feed-forward.
fn single_query_attention_macs(cfg: &ModelConfig, keys: usize) -> u64 {
    let (k, d, f, h) = (
        keys as u64,
        cfg.d_model as u64,
        cfg.attention_ffn as u64,
        cfg.attention_heads as u64,
    );
    4 * d * d + 2 * h * k * d + 2 * d * f
}

/// Multiply-adds per target agent.
pub fn macs_per_agent(cfg: &ModelConfig, shapes: Shapes) -> u64 {
    let t = cfg.features.history_steps;
    let p = cfg.features.segments_per_polyline;
    let (d, k) = (cfg.d_model as u64, cfg.num_proposals as u64);
    let h = cfg.features.future_steps as u64;
    let mut macs = encoder_macs(cfg, t, 6);
    macs += shapes.neighbors as u64 * encoder_macs(cfg, t, 6);
    macs += shapes.polylines as u64 * encoder_macs(cfg, p, cfg.features.segment_features());
    macs += cfg.cross_attention_layers as u64 * attention_macs(cfg, cfg.num_proposals, t);
    let tokens = 1 + shapes.neighbors + shapes.polylines;
    macs += cfg.self_attention_layers as u64 * attention_macs(cfg, tokens, tokens);
    macs += d * d + d * k * d + k * d * 2;
    if cfg.fusion == FusionKind::Attention {
        macs += attention_macs(cfg, cfg.num_proposals, cfg.num_proposals);
    }
    // The trajectory layer: H × values per step, or C control points × 2 + H × scales
    // and then the (H × C) basis product per axis.
    let (outputs, basis_macs) = if cfg.trajectory_basis == 0 {
        (h * cfg.output_distribution.values_per_step() as u64, 0)
    } else {
        let c = cfg.trajectory_basis as u64;
        let scales = cfg.output_distribution.values_per_step() as u64 - 2;
        (c * 2 + h * scales, h * c * 2)
    };
    let per_mode = d * d + d * outputs + basis_macs + d * d + d;
    macs += (cfg.num_hydra_heads * cfg.num_modes) as u64 * per_mode;
    macs
}

/// Multiply-adds of a one-block gMLP encoder on the fast CPU path
/// ([`crate::cpu::encoder`]): the folded projection for `v` at every step and for `u` at
/// the `outputs` positions, the mixing, output projection and residual there.
fn folded_encoder_macs(cfg: &ModelConfig, sequence: usize, outputs: usize, input: usize) -> u64 {
    let (s, o, i) = (sequence as u64, outputs as u64, input as u64);
    let (d, f) = (cfg.d_model as u64, cfg.gmlp_ffn as u64);
    s * (i * f + i * i) + o * (i * f + s * f + f * d + i * d)
}

/// Multiply-adds per target agent that the fast CPU inference path actually
/// executes (all steps valid): gMLP encoders with the input projection folded in
/// ([`crate::cpu::encoder`]), relation encodings at t0 only, the last AcSR layer for the
/// target token only, its key and value projections folded onto that token. `None` where that path does not apply (encoders other than
/// one-block gMLP).
pub fn executed_macs_per_agent(cfg: &ModelConfig, shapes: Shapes) -> Option<u64> {
    if cfg.encoder != EncoderKind::Gmlp || cfg.gmlp_depth != 1 || cfg.self_attention_layers == 0 {
        return None;
    }
    let t = cfg.features.history_steps;
    let p = cfg.features.segments_per_polyline;
    let tokens = 1 + shapes.neighbors + shapes.polylines;
    let analytic_encoders = encoder_macs(cfg, t, 6)
        + shapes.neighbors as u64 * encoder_macs(cfg, t, 6)
        + shapes.polylines as u64 * encoder_macs(cfg, p, cfg.features.segment_features());
    let executed_encoders = folded_encoder_macs(cfg, t, t, 6)
        + shapes.neighbors as u64 * folded_encoder_macs(cfg, t, 1, 6)
        + shapes.polylines as u64 * folded_encoder_macs(cfg, p, p, cfg.features.segment_features());
    let last_layer_saving =
        attention_macs(cfg, tokens, tokens) - single_query_attention_macs(cfg, tokens);
    Some(macs_per_agent(cfg, shapes) - analytic_encoders + executed_encoders - last_layer_saving)
}

/// FLOPs per target agent (multiply-add = 2 FLOPs).
pub fn flops_per_agent(cfg: &ModelConfig, shapes: Shapes) -> u64 {
    2 * macs_per_agent(cfg, shapes)
}

/// Number of trainable parameters in a var map.
pub fn parameter_count(varmap: &VarMap) -> usize {
    varmap
        .all_vars()
        .iter()
        .map(|v| v.as_tensor().elem_count())
        .sum()
}
