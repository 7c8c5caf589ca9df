//! The ProphNet network: encoders → AcSR → proposals and anchors → AiP → hydra
//! heads, plus inference (probabilities and NMS down to M trajectories).

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Embedding, VarBuilder, VarMap};
use prophnet_data::config::{AGENT_FEATURES, NUM_LANE_TYPES, NUM_MARK_TYPES, NUM_POLYLINE_KINDS};
use prophnet_data::Batch;

use crate::aip::AipFusion;
use crate::anchors::AnchorLearner;
use crate::config::{ModeRanking, ModelConfig, TrajectoryPrior};
use crate::encoder::SequenceEncoder;
use crate::hydra::{draw_subsets, HydraHeads};
use crate::nms::select_candidates;
use crate::proposals::ProposalGenerator;

/// Everything a forward pass produces.
#[derive(Debug, Clone)]
pub struct ModelOutput {
    /// (A, N, M, H, 2) trajectory means, agent frame.
    pub means: Tensor,
    /// (A, N, M, H, P) raw scale parameters.
    pub scales: Tensor,
    /// (A, N, M) mode logits.
    pub logits: Tensor,
    /// (A, K, 2) anchor endpoints.
    pub anchor_endpoints: Tensor,
    /// (A, K, D) proposals E_prop.
    pub proposals: Tensor,
    /// (A, K, D) anchor embeddings E_anch.
    pub anchors: Tensor,
}

/// M trajectories of one agent (agent frame) with probabilities summing to 1,
/// most probable first.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentPrediction {
    /// M × H points.
    pub trajectories: Vec<Vec<[f32; 2]>>,
    pub probabilities: Vec<f32>,
}

impl AgentPrediction {
    /// One agent's forecast from every hydra candidate (what the exported ONNX model
    /// returns): `trajectories` C × H × 2 values (candidate c = head · M + mode),
    /// `probabilities` C (softmax per head ÷ N). Keeps `keep` candidates — by NMS on
    /// the endpoints when `use_nms` (N > 1), else the most probable — and
    /// renormalises their probabilities ([`select_candidates`]).
    pub fn from_candidates(
        trajectories: &[f32],
        probabilities: &[f32],
        horizon: usize,
        keep: usize,
        use_nms: bool,
        nms_threshold: f32,
    ) -> Self {
        let selection = select_candidates(
            trajectories,
            probabilities,
            horizon,
            keep,
            use_nms,
            nms_threshold,
        );
        let trajectory = |c: usize| -> Vec<[f32; 2]> {
            let base = c * horizon * 2;
            (0..horizon)
                .map(|s| [trajectories[base + 2 * s], trajectories[base + 2 * s + 1]])
                .collect()
        };
        AgentPrediction {
            trajectories: selection.indices.iter().map(|&c| trajectory(c)).collect(),
            probabilities: selection.probabilities,
        }
    }

    /// Orders the modes as `ranking` says ([`ModeRanking`]), most probable first,
    /// probabilities renormalised; the trajectories themselves are not changed.
    /// `t0_velocity` is the agent's velocity at t0 in its own frame (m/s); the
    /// trajectories are 10 Hz steps from t0, as the model forecasts them. Returns
    /// the order: the mode now at position i was at position `order[i]`.
    pub fn rank(&mut self, ranking: ModeRanking, t0_velocity: [f32; 2]) -> Vec<usize> {
        let unchanged: Vec<usize> = (0..self.probabilities.len()).collect();
        let ModeRanking::ConstantVelocityPrior { sigma } = ranking else {
            return unchanged;
        };
        let Some(horizon) = self.trajectories.first().map(Vec::len) else {
            return unchanged;
        };
        let seconds = STEP_SECONDS as f32 * horizon as f32;
        let constant_velocity_end = [t0_velocity[0] * seconds, t0_velocity[1] * seconds];
        let variance = 2.0 * (sigma as f32).powi(2);
        // Log space, shifted by the largest: a mode far from constant velocity may
        // underflow exp().
        let log_weights: Vec<f32> = self
            .trajectories
            .iter()
            .zip(&self.probabilities)
            .map(|(trajectory, &probability)| {
                let end = trajectory.last().copied().unwrap_or([0.0, 0.0]);
                let distance_sq = (end[0] - constant_velocity_end[0]).powi(2)
                    + (end[1] - constant_velocity_end[1]).powi(2);
                probability.ln() - distance_sq / variance
            })
            .collect();
        let largest = log_weights
            .iter()
            .copied()
            .filter(|w| w.is_finite())
            .fold(f32::NEG_INFINITY, f32::max);
        if !largest.is_finite() {
            return unchanged;
        }
        let mut weights: Vec<f32> = log_weights.iter().map(|w| (w - largest).exp()).collect();
        crate::nms::renormalize(&mut weights);
        let mut order: Vec<usize> = (0..weights.len()).collect();
        // By the log weights: the order of modes whose weights underflow to 0 too.
        order.sort_by(|&x, &y| log_weights[y].total_cmp(&log_weights[x]).then(x.cmp(&y)));
        self.trajectories = order
            .iter()
            .map(|&m| self.trajectories[m].clone())
            .collect();
        self.probabilities = order.iter().map(|&m| weights[m]).collect();
        order
    }
}

/// Seconds between two steps of a history or forecast (AV2 and AV1 are 10 Hz).
pub const STEP_SECONDS: f64 = 0.1;

/// (A, 1, 2): each agent's velocity at t0 in its own frame (m/s), the last history
/// step's velocity features of `batch.history` (A, T, 6).
fn t0_velocity_tensor(batch: &Batch) -> Result<Tensor> {
    let (_agents, steps, _features) = batch.history.dims3()?;
    batch.history.narrow(1, steps - 1, 1)?.narrow(2, 2, 2)
}

/// Each agent's velocity at t0 in its own frame (m/s), on the host.
pub fn t0_velocities(batch: &Batch) -> Result<Vec<[f32; 2]>> {
    let velocity = t0_velocity_tensor(batch)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    Ok(velocity.chunks(2).map(|v| [v[0], v[1]]).collect())
}

/// Seconds spent per stage of one inference.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    pub encoders: f64,
    pub proposals: f64,
    pub anchors: f64,
    pub heads: f64,
    pub decode: f64,
    pub total: f64,
}

/// G_road (shared by all polylines) and the embeddings of the polyline attributes.
#[derive(Debug, Clone)]
struct RoadEncoding {
    road_encoder: SequenceEncoder,
    polyline_kind_embedding: Embedding,
    lane_type_embedding: Embedding,
    mark_type_embedding: Embedding,
    intersection_embedding: Embedding,
}

impl RoadEncoding {
    /// Parameters sit at the top level of the model (`road_encoder`,
    /// `polyline_kind_embedding`, ...), as before map-free models existed.
    fn new(config: &ModelConfig, vb: &VarBuilder) -> Result<Self> {
        let d = config.d_model;
        let f = &config.features;
        Ok(Self {
            road_encoder: SequenceEncoder::new(
                config,
                f.segment_features(),
                f.segments_per_polyline,
                vb.pp("road_encoder"),
            )?,
            polyline_kind_embedding: crate::init::embedding(
                NUM_POLYLINE_KINDS,
                d,
                vb.pp("polyline_kind_embedding"),
            )?,
            lane_type_embedding: crate::init::embedding(
                NUM_LANE_TYPES,
                d,
                vb.pp("lane_type_embedding"),
            )?,
            mark_type_embedding: crate::init::embedding(
                NUM_MARK_TYPES,
                d,
                vb.pp("mark_type_embedding"),
            )?,
            intersection_embedding: crate::init::embedding(2, d, vb.pp("intersection_embedding"))?,
        })
    }

    /// Compact polyline encodings (A, L, D): max-pool over segments plus the
    /// attribute embeddings.
    fn forward(&self, batch: &Batch, d: usize, train: bool) -> Result<Tensor> {
        let (a, l, p, f) = batch.polylines.dims4()?;
        let polylines = batch.polylines.reshape((a * l, p, f))?;
        let segment_mask = Tensor::ones((a * l, p), polylines.dtype(), polylines.device())?;
        let road_compact = self
            .road_encoder
            .forward_max_pool(&polylines, &segment_mask, train)?
            .reshape((a, l, d))?;
        ((road_compact
            + self
                .polyline_kind_embedding
                .forward(&batch.polyline_kinds)?)?
            + self
                .lane_type_embedding
                .forward(&batch.polyline_lane_types)?)?
            + (self.mark_type_embedding.forward(&batch.polyline_marks)?
                + self
                    .intersection_embedding
                    .forward(&batch.polyline_intersections)?)?
    }
}

#[derive(Debug, Clone)]
pub struct ProphNet {
    pub config: ModelConfig,
    history_encoder: SequenceEncoder,
    relation_encoder: SequenceEncoder,
    /// G_road and the polyline attribute embeddings; `None` for a map-free model
    /// (`features.max_polylines = 0`, AV1 here).
    road: Option<RoadEncoding>,
    object_type_embedding: Embedding,
    proposals: ProposalGenerator,
    anchors: AnchorLearner,
    fusion: AipFusion,
    hydra: HydraHeads,
    /// Where every dropout of the model draws its masks.
    dropout_clock: std::sync::Arc<crate::attention::DropoutClock>,
}

impl ProphNet {
    /// Builds the network. `subsets` are the hydra subsets; `None` draws them from
    /// `config.hydra_seed` (a new model) — a loaded model passes the saved ones.
    pub fn new(
        config: &ModelConfig,
        subsets: Option<Vec<Vec<u32>>>,
        vb: VarBuilder,
    ) -> Result<Self> {
        config.validate().map_err(candle_core::Error::Msg)?;
        let clock = std::sync::Arc::new(crate::attention::DropoutClock::default());
        clock.reseed(config.init_seed);
        crate::attention::with_dropout_clock(clock.clone(), || {
            crate::init::with_init_seed(config.init_seed, || {
                Self::build(config, subsets, vb, clock.clone())
            })
        })
    }

    /// The layers, each initialising its own fresh parameters (seeded).
    fn build(
        config: &ModelConfig,
        subsets: Option<Vec<Vec<u32>>>,
        vb: VarBuilder,
        dropout_clock: std::sync::Arc<crate::attention::DropoutClock>,
    ) -> Result<Self> {
        let d = config.d_model;
        let f = &config.features;
        let subsets = subsets.unwrap_or_else(|| {
            draw_subsets(
                config.num_proposals,
                config.num_modes,
                config.num_hydra_heads,
                config.hydra_seed,
            )
        });
        Ok(Self {
            config: config.clone(),
            history_encoder: SequenceEncoder::new(
                config,
                AGENT_FEATURES,
                f.history_steps,
                vb.pp("history_encoder"),
            )?,
            relation_encoder: SequenceEncoder::new(
                config,
                AGENT_FEATURES,
                f.history_steps,
                vb.pp("relation_encoder"),
            )?,
            road: if f.map_free() {
                None
            } else {
                Some(RoadEncoding::new(config, &vb)?)
            },
            object_type_embedding: crate::init::embedding(
                config.num_object_types,
                d,
                vb.pp("object_type_embedding"),
            )?,
            proposals: ProposalGenerator::new(config, vb.pp("proposals"))?,
            anchors: AnchorLearner::new(config, vb.pp("anchors"))?,
            fusion: AipFusion::new(config, vb.pp("fusion"))?,
            hydra: HydraHeads::new(config, subsets, vb.pp("hydra"))?,
            dropout_clock,
        })
    }

    /// Seeds the dropout masks of the next forward passes (the trainer calls it
    /// before every step with a seed of its own seed, the step and the replica):
    /// the same seed gives the same masks.
    pub fn set_dropout_seed(&self, seed: u64) {
        self.dropout_clock.reseed(seed);
    }

    /// A freshly initialised model whose parameters live in `varmap` (training): the
    /// same as [`ProphNet::new`] on a var builder over `varmap`. Each layer
    /// initialises its own parameters ([`crate::init`], seeded by `config.init_seed`
    /// and the parameter's path): linear weights N(0, 1/fan_in), biases U(±1/√fan_in),
    /// embeddings N(0, 1), gMLP spatial weights U(±1e-3/S), norms 1/0, spatial biases 1,
    /// and orthonormal (or N(0, 1/D) with `query_init = random`) proposal queries.
    pub fn new_trainable(config: &ModelConfig, varmap: &VarMap, device: &Device) -> Result<Self> {
        Self::new(
            config,
            None,
            VarBuilder::from_varmap(varmap, DType::F32, device),
        )
    }

    /// The hydra subsets (N × M indices into the K AiP rows).
    pub fn hydra_subsets(&self) -> &[Vec<u32>] {
        &self.hydra.subsets
    }

    /// The proposal queries Q_prop (K, D).
    pub fn proposal_queries(&self) -> &Tensor {
        &self.proposals.queries
    }

    /// Encoders and AcSR: returns (F_hist (A, T, D), S (A, 1+B+L, D), S mask (A, 1+B+L));
    /// a map-free model has no L part.
    pub fn encode(&self, batch: &Batch, train: bool) -> Result<(Tensor, Tensor, Tensor)> {
        let (a, t, _six) = batch.history.dims3()?;
        let (_a, b, _t, _f) = batch.neighbors.dims4()?;
        let (_a, _l, p, _f) = batch.polylines.dims4()?;
        let d = self.config.d_model;
        if t != self.config.features.history_steps
            || (self.road.is_some() && p != self.config.features.segments_per_polyline)
        {
            candle_core::bail!(
                "batch has T={t}, P={p} but the model expects T={}, P={}",
                self.config.features.history_steps,
                self.config.features.segments_per_polyline
            );
        }
        // G_hist: full encoding F_hist and compact encoding at t0.
        let history_encoding =
            self.history_encoder
                .forward(&batch.history, &batch.history_mask, train)?;
        let history_compact = (history_encoding.narrow(1, t - 1, 1)?.squeeze(1)?
            + self.object_type_embedding.forward(&batch.target_types)?)?;
        // G_rela over all neighbours as one batch; compact = feature at t0.
        let neighbors = batch.neighbors.reshape((a * b, t, AGENT_FEATURES))?;
        let neighbor_mask = batch.neighbor_mask.reshape((a * b, t))?;
        let relation =
            self.relation_encoder
                .forward_at(&neighbors, &neighbor_mask, t - 1, train)?;
        let relation_compact = (relation.reshape((a, b, d))?
            + self.object_type_embedding.forward(&batch.neighbor_types)?)?;
        let target_valid = Tensor::ones(
            (a, 1),
            batch.neighbor_valid.dtype(),
            history_compact.device(),
        )?;
        let (scene, scene_mask) = match &self.road {
            // G_road over all polylines as one batch; compact = max-pool over segments.
            Some(road) => {
                let road_compact = road.forward(batch, d, train)?;
                let scene = Tensor::cat(
                    &[
                        history_compact.unsqueeze(1)?,
                        relation_compact,
                        road_compact,
                    ],
                    1,
                )?;
                let mask = Tensor::cat(
                    &[&target_valid, &batch.neighbor_valid, &batch.polyline_valid],
                    1,
                )?;
                (scene, mask)
            }
            // Map-free: the AcSR holds the target and its neighbours only.
            None => (
                Tensor::cat(&[history_compact.unsqueeze(1)?, relation_compact], 1)?,
                Tensor::cat(&[&target_valid, &batch.neighbor_valid], 1)?,
            ),
        };
        Ok((history_encoding, scene, scene_mask))
    }

    /// Full forward pass. `train` enables dropout and the differentiable norm path.
    /// It runs on the rayon pool's first thread ([`crate::cpu::on_compute_pool`]).
    pub fn forward_t(&self, batch: &Batch, train: bool) -> Result<ModelOutput> {
        crate::cpu::on_compute_pool(batch.history.device(), || {
            self.run_stages(batch, train, &mut |_| Ok(()))
        })
    }

    /// The forward pass; `stage_done` sees the output of each stage (encoders,
    /// proposals, anchors, heads) as it completes, for timing.
    fn run_stages(
        &self,
        batch: &Batch,
        train: bool,
        stage_done: &mut dyn FnMut(&Tensor) -> Result<()>,
    ) -> Result<ModelOutput> {
        let (history_encoding, scene, scene_mask) = self.encode(batch, train)?;
        stage_done(&scene)?;
        let proposals = self
            .proposals
            .forward(&history_encoding, &batch.history_mask, train)?;
        stage_done(&proposals)?;
        let anchors = self.anchors.forward(&scene, &scene_mask, train)?;
        stage_done(&anchors.embeddings)?;
        let aip = self
            .fusion
            .forward(&proposals, &anchors.embeddings, train)?;
        let hydra = self.hydra.forward(&aip, train)?;
        let (means, anchor_endpoints) = self.apply_prior(batch, hydra.means, anchors.endpoints)?;
        stage_done(&means)?;
        Ok(ModelOutput {
            means,
            scales: hydra.scales,
            logits: hydra.logits,
            anchor_endpoints,
            proposals,
            anchors: anchors.embeddings,
        })
    }

    /// Adds the trajectory prior (if any) to means (A, N, M, H, 2) and anchor
    /// endpoints (A, K, 2).
    fn apply_prior(
        &self,
        batch: &Batch,
        means: Tensor,
        endpoints: Tensor,
    ) -> Result<(Tensor, Tensor)> {
        match self.config.trajectory_prior {
            TrajectoryPrior::None => Ok((means, endpoints)),
            TrajectoryPrior::ConstantVelocity => {
                let (a, _t, _six) = batch.history.dims3()?;
                let h = self.config.features.future_steps;
                let velocity = t0_velocity_tensor(batch)?; // (A, 1, 2)
                let times = (Tensor::arange(1f32, h as f32 + 1.0, velocity.device())?
                    * STEP_SECONDS)?
                    .to_dtype(velocity.dtype())?
                    .reshape((1, h, 1))?;
                let prior = velocity.broadcast_mul(&times)?; // (A, H, 2)
                let means = means.broadcast_add(&prior.reshape((a, 1, 1, h, 2))?)?;
                let endpoints = endpoints.broadcast_add(&prior.narrow(1, h - 1, 1)?)?;
                Ok((means, endpoints))
            }
        }
    }

    /// Inference with wall-clock seconds per stage (for `prophnet-cli bench`):
    /// encoders + AcSR, proposals, anchors (self-attention), AiP + heads, decode/NMS.
    pub fn predict_timed(&self, batch: &Batch) -> Result<(Vec<AgentPrediction>, StageTimes)> {
        crate::cpu::on_compute_pool(batch.history.device(), || self.predict_timed_here(batch))
    }

    fn predict_timed_here(&self, batch: &Batch) -> Result<(Vec<AgentPrediction>, StageTimes)> {
        let clock = std::time::Instant::now();
        let mut marks = Vec::with_capacity(4);
        let output = self.run_stages(batch, false, &mut |t| {
            t.device().synchronize()?;
            marks.push(clock.elapsed().as_secs_f64());
            Ok(())
        })?;
        let mut predictions = self.decode(&output)?;
        self.rank_modes(batch, &mut predictions)?;
        let total = clock.elapsed().as_secs_f64();
        let [encoders, proposals, anchors, heads] = marks[..] else {
            candle_core::bail!("expected four stages, timed {}", marks.len())
        };
        let times = StageTimes {
            encoders,
            proposals: proposals - encoders,
            anchors: anchors - proposals,
            heads: heads - anchors,
            decode: total - heads,
            total,
        };
        Ok((predictions, times))
    }

    /// Inference: per agent, M trajectories with probabilities summing to 1
    /// (softmax per head divided by N, NMS on endpoints when N > 1), ranked as
    /// `mode_ranking` says.
    pub fn predict(&self, batch: &Batch) -> Result<Vec<AgentPrediction>> {
        let output = self.forward_t(batch, false)?;
        let mut predictions = self.decode(&output)?;
        self.rank_modes(batch, &mut predictions)?;
        Ok(predictions)
    }

    /// Applies `mode_ranking` to the decoded predictions of `batch`'s agents.
    pub fn rank_modes(&self, batch: &Batch, predictions: &mut [AgentPrediction]) -> Result<()> {
        if self.config.mode_ranking == ModeRanking::Classifier {
            return Ok(());
        }
        let velocities = t0_velocities(batch)?;
        if velocities.len() != predictions.len() {
            candle_core::bail!(
                "{} predictions for {} agents",
                predictions.len(),
                velocities.len()
            );
        }
        for (prediction, velocity) in predictions.iter_mut().zip(velocities) {
            prediction.rank(self.config.mode_ranking, velocity);
        }
        Ok(())
    }

    /// Turns raw outputs into per-agent predictions.
    pub fn decode(&self, output: &ModelOutput) -> Result<Vec<AgentPrediction>> {
        let (a, n, m, h, _two) = output.means.dims5()?;
        let probs = candle_nn::ops::softmax(&output.logits, D::Minus1)?;
        let probs = (probs / n as f64)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let means = output
            .means
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let per_agent = n * m;
        let candidate_values = per_agent * h * 2;
        let predictions = (0..a)
            .map(|agent| {
                AgentPrediction::from_candidates(
                    &means[agent * candidate_values..(agent + 1) * candidate_values],
                    &probs[agent * per_agent..(agent + 1) * per_agent],
                    h,
                    self.config.num_modes,
                    n > 1,
                    self.config.nms_threshold as f32,
                )
            })
            .collect();
        Ok(predictions)
    }
}
