//! Model configuration: the paper's sizes by default, presets for CPU demos and
//! tests, and the ablation switches of the paper. The data sizes (T, H, B_max,
//! L_max, P) come from the embedded [`FeatureConfig`], the one place they live.

use prophnet_data::FeatureConfig;
use serde::{Deserialize, Serialize};

/// Encoder family for G_hist / G_rela / G_road (ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    /// gMLP with a masked spatial gating unit (the paper).
    Gmlp,
    /// Per-step residual MLP blocks, no mixing along the sequence.
    Mlp,
    /// Residual 1-D convolution blocks (kernel 3) along the sequence.
    Cnn1d,
}

/// How proposals and anchors are fused into AiP (ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionKind {
    /// E_AiP = E_prop + E_anch (the paper).
    Sum,
    /// Proposals attend to anchors (one attention layer, residual).
    Attention,
}

/// What the anchors pass on (ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AnchorKind {
    /// Anchor embeddings, the pre-output features of the endpoint head (the paper).
    Embedding,
    /// The predicted endpoints themselves, re-embedded by an MLP.
    Points,
}

/// Proposal-query initialisation (ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryInit {
    Orthogonal,
    Random,
}

/// What the mode classifier is trained towards (the cross-entropy's target per hydra
/// head). The regression always trains the nearest mode.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeTarget {
    /// One-hot on the mode whose endpoint is nearest the ground truth (SPEC, the paper).
    #[default]
    Nearest,
    /// softmax(−d_m / τ) over the modes' endpoint distances d_m in metres (τ =
    /// `temperature`): modes that end near the truth share the target, so the scores
    /// learn how likely each mode is, not only which one is closest.
    Soft { temperature: f64 },
}

/// How inference orders the M modes that NMS keeps, and what probability each
/// forecasts. Only inference reads it: training and the trajectories themselves are
/// the same either way.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeRanking {
    /// The classifier's probabilities (the paper).
    #[default]
    Classifier,
    /// The classifier's probabilities times a Gaussian on how far each mode ends
    /// from where constant velocity ends: p'_m ∝ p_m · exp(−d_m² / 2σ²), d_m in
    /// metres (agent frame, the t0 velocity over the horizon), σ = `sigma`;
    /// renormalised, most probable first. A product with a kinematic model, for
    /// classifiers trained on worlds whose drivers turn and stop more than real ones
    /// (docs/design.md, "Ranking the modes").
    ConstantVelocityPrior { sigma: f64 },
}

/// Per-step output distribution of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputDistribution {
    /// Bivariate Gaussian: log σx, log σy and correlation ρ per step (the paper's GMM).
    Gaussian,
    /// Independent Laplace per axis: log bx, log by per step.
    Laplace,
}

impl OutputDistribution {
    /// Values per step: 2 means plus the scale parameters.
    pub fn values_per_step(self) -> usize {
        match self {
            OutputDistribution::Gaussian => 5,
            OutputDistribution::Laplace => 4,
        }
    }
}

/// What trajectory means are relative to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrajectoryPrior {
    /// Means are absolute positions in the agent frame.
    None,
    /// Means are offsets from the constant-velocity extrapolation of the t0
    /// velocity (and so are the anchor endpoints): the heads learn corrections.
    ConstantVelocity,
}

/// The whole model configuration, saved as `config.json` beside `model.safetensors`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Featurization sizes shared with the data crate.
    pub features: FeatureConfig,
    /// Hidden size D of every gMLP and attention layer.
    pub d_model: usize,
    /// Attention heads (head size = d_model / attention_heads).
    pub attention_heads: usize,
    /// gMLP inner width D_ffn (the channel projection goes to 2·D_ffn).
    pub gmlp_ffn: usize,
    /// gMLP blocks per encoder.
    pub gmlp_depth: usize,
    /// Feed-forward width of the attention layers.
    pub attention_ffn: usize,
    /// Cross-attention layers of proposal generation.
    pub cross_attention_layers: usize,
    /// Self-attention layers over AcSR (anchor learning).
    pub self_attention_layers: usize,
    /// Number of proposals / anchors K.
    pub num_proposals: usize,
    /// Output modes M.
    pub num_modes: usize,
    /// Hydra heads N (1 = ProphNet-S, no NMS).
    pub num_hydra_heads: usize,
    /// Seed of the hydra subsets (drawn once at creation, saved with the weights).
    pub hydra_seed: u64,
    /// Seed of parameter initialisation.
    pub init_seed: u64,
    /// NMS endpoint threshold in metres.
    pub nms_threshold: f64,
    /// Dropout probability in attention layers (training only).
    pub dropout: f32,
    pub encoder: EncoderKind,
    pub fusion: FusionKind,
    pub anchors: AnchorKind,
    pub query_init: QueryInit,
    pub output_distribution: OutputDistribution,
    /// Trajectory means are the head's raw outputs times this (metres per unit), so
    /// a freshly initialised head covers realistic distances.
    pub output_scale: f64,
    pub trajectory_prior: TrajectoryPrior,
    /// Smooth trajectories: 0 = the head outputs every step's position (the paper);
    /// C > 0 = it outputs C control points per axis and the H positions are a fixed
    /// Bernstein basis of degree C applied to them (the basis term that is 1 at t0 is
    /// left out, so every trajectory starts at the agent), which makes each forecast
    /// a polynomial curve: no step-to-step zigzag. Configs without the field are 0.
    #[serde(default)]
    pub trajectory_basis: usize,
    /// Rows of the object-type embedding: 11 (AV2's ten and AV1's `others`); configs
    /// saved before AV1 support have no such field and 10 rows.
    #[serde(default = "legacy_object_types")]
    pub num_object_types: usize,
    /// The mode classifier's training target; configs without the field train
    /// towards the nearest mode.
    #[serde(default)]
    pub mode_target: ModeTarget,
    /// How inference ranks the kept modes; configs without the field use the
    /// classifier alone.
    #[serde(default)]
    pub mode_ranking: ModeRanking,
}

fn legacy_object_types() -> usize {
    prophnet_data::config::NUM_AV2_OBJECT_TYPES
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl ModelConfig {
    /// The paper's sizes (D = 256, 4 × 64 heads, 1 cross- and 3 self-attention
    /// layers, K = 12, M = 6, N = 3, T = 50, H = 60, P = 10).
    pub fn paper() -> Self {
        Self {
            features: FeatureConfig::default(),
            d_model: 256,
            attention_heads: 4,
            gmlp_ffn: 256,
            gmlp_depth: 1,
            attention_ffn: 512,
            cross_attention_layers: 1,
            self_attention_layers: 3,
            num_proposals: 12,
            num_modes: 6,
            num_hydra_heads: 3,
            hydra_seed: 2023,
            init_seed: 42,
            nms_threshold: 2.0,
            dropout: 0.1,
            encoder: EncoderKind::Gmlp,
            fusion: FusionKind::Sum,
            anchors: AnchorKind::Embedding,
            query_init: QueryInit::Orthogonal,
            output_distribution: OutputDistribution::Gaussian,
            output_scale: 10.0,
            trajectory_prior: TrajectoryPrior::None,
            num_object_types: prophnet_data::config::NUM_OBJECT_TYPES,
            trajectory_basis: 0,
            mode_target: ModeTarget::Nearest,
            mode_ranking: ModeRanking::Classifier,
        }
    }

    /// A small model for CPU training demos (D = 64, B_max = 8, L_max = 48, means
    /// relative to constant velocity, smooth trajectories: 6 Bernstein control points
    /// per axis).
    pub fn small() -> Self {
        let mut c = Self::paper();
        c.d_model = 64;
        c.attention_heads = 4;
        c.gmlp_ffn = 64;
        c.attention_ffn = 128;
        c.features.max_neighbors = 8;
        c.features.max_polylines = 48;
        c.trajectory_prior = TrajectoryPrior::ConstantVelocity;
        c.features.include_scored_targets = true;
        c.dropout = 0.0;
        c.trajectory_basis = 6;
        c
    }

    /// The small model for Argoverse 1 (map-free, T = 20, H = 30, 8 neighbours):
    /// the same widths as [`ModelConfig::small`].
    pub fn av1_small() -> Self {
        let mut c = Self::small();
        c.features = FeatureConfig {
            max_neighbors: c.features.max_neighbors,
            include_scored_targets: true,
            ..FeatureConfig::for_dataset(prophnet_data::Dataset::Av1)
        };
        c
    }

    /// A tiny model for fast tests (D = 16, K = 4, M = 2, N = 2, T = 10, H = 12).
    pub fn tiny() -> Self {
        let mut c = Self::paper();
        c.d_model = 16;
        c.attention_heads = 2;
        c.gmlp_ffn = 16;
        c.attention_ffn = 32;
        c.self_attention_layers = 2;
        c.num_proposals = 4;
        c.num_modes = 2;
        c.num_hydra_heads = 2;
        c.features.history_steps = 10;
        c.features.future_steps = 12;
        c.features.max_neighbors = 4;
        c.features.max_polylines = 8;
        c.features.segments_per_polyline = 4;
        c.dropout = 0.0;
        c
    }

    /// A preset by name: `paper`, `small`, `tiny` (AV2), `av1-small` (AV1).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" | "default" => Some(Self::paper()),
            "small" => Some(Self::small()),
            "tiny" => Some(Self::tiny()),
            "av1-small" | "av1" => Some(Self::av1_small()),
            _ => None,
        }
    }

    /// The preset for `dataset`: `name` as given for AV2; for AV1 the same widths
    /// with AV1's T, H and no map (`paper` → D = 256 map-free, `small` → `av1-small`).
    pub fn preset_for(name: &str, dataset: prophnet_data::Dataset) -> Option<Self> {
        let mut config = Self::preset(name)?;
        if dataset != config.features.dataset {
            let (t, h) = dataset.history_and_horizon();
            config.features = FeatureConfig {
                history_steps: t,
                future_steps: h,
                max_neighbors: config.features.max_neighbors,
                include_scored_targets: config.features.include_scored_targets,
                ..FeatureConfig::for_dataset(dataset)
            };
        }
        Some(config)
    }

    pub fn head_dim(&self) -> usize {
        self.d_model / self.attention_heads
    }

    /// Checks the sizes fit together.
    pub fn validate(&self) -> Result<(), String> {
        if self.attention_heads == 0 || !self.d_model.is_multiple_of(self.attention_heads) {
            return Err(format!(
                "d_model {} is not divisible by attention_heads {}",
                self.d_model, self.attention_heads
            ));
        }
        if self.num_modes == 0 || self.num_modes > self.num_proposals {
            return Err(format!(
                "num_modes {} must be in 1..=num_proposals {}",
                self.num_modes, self.num_proposals
            ));
        }
        if self.num_hydra_heads == 0 {
            return Err("num_hydra_heads must be at least 1".into());
        }
        if self.num_hydra_heads * self.num_modes < self.num_proposals {
            return Err(format!(
                "num_hydra_heads × num_modes = {} × {} cannot cover the {} proposals: every AiP row must reach a head to be trained (ProphNet-S, one head, needs num_proposals = num_modes)",
                self.num_hydra_heads, self.num_modes, self.num_proposals
            ));
        }
        if self.self_attention_layers == 0 {
            return Err("self_attention_layers must be at least 1 (the anchors read the target's token after them)".into());
        }
        if self.features.history_steps == 0 || self.features.future_steps == 0 {
            return Err("history_steps and future_steps must be positive".into());
        }
        if self.trajectory_basis > self.features.future_steps {
            return Err(format!(
                "trajectory_basis {} exceeds the {} future steps",
                self.trajectory_basis, self.features.future_steps
            ));
        }
        if self.num_object_types < prophnet_data::config::NUM_AV2_OBJECT_TYPES {
            return Err(format!(
                "num_object_types {} is below the {} object types of AV2",
                self.num_object_types,
                prophnet_data::config::NUM_AV2_OBJECT_TYPES
            ));
        }
        if self.features.dataset == prophnet_data::Dataset::Av1
            && self.num_object_types < prophnet_data::config::NUM_OBJECT_TYPES
        {
            return Err(
                "an AV1 model needs the `others` object type (num_object_types = 11)".into(),
            );
        }
        if self.features.segments_per_polyline == 0 {
            return Err("segments_per_polyline must be positive".into());
        }
        if let ModeRanking::ConstantVelocityPrior { sigma } = self.mode_ranking {
            if !(sigma.is_finite() && sigma > 0.0) {
                return Err(format!(
                    "mode_ranking.constant_velocity_prior.sigma must be a positive number of metres, not {sigma}"
                ));
            }
        }
        Ok(())
    }
}
