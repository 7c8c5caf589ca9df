//! The ProphNet forward pass written out as ONNX nodes, layer for layer as the
//! candle model computes it in inference (`ProphNet::forward_t(batch, false)`):
//! gMLP encoders (the relation encoder at t0 only, the road encoder max-pooled),
//! AcSR with its key mask, cross-attention proposals, self-attention anchors (the
//! last layer for the target token only), AiP, hydra heads, the trajectory prior.
//! Each method names the candle layer it mirrors.

use std::collections::{BTreeSet, HashMap};

use prophnet_data::config::AGENT_FEATURES;
use prophnet_model::config::{AnchorKind, EncoderKind, FusionKind, ModelConfig, TrajectoryPrior};
use prophnet_model::hydra::bernstein_basis;

use crate::graph::GraphBuilder;
use crate::ExportError;

/// The checkpoint's tensors by name; every one must be used exactly once.
pub(crate) struct Weights {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    used: BTreeSet<String>,
}

impl Weights {
    pub(crate) fn new(tensors: HashMap<String, (Vec<usize>, Vec<f32>)>) -> Self {
        Self {
            tensors,
            used: BTreeSet::new(),
        }
    }

    fn get(&mut self, name: &str) -> Result<&(Vec<usize>, Vec<f32>), ExportError> {
        self.used.insert(name.to_owned());
        self.tensors
            .get(name)
            .ok_or_else(|| ExportError::MissingWeight {
                name: name.to_owned(),
            })
    }

    /// The names the export did not read (a layer it does not know of).
    pub(crate) fn unused(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .tensors
            .keys()
            .filter(|name| !self.used.contains(*name))
            .cloned()
            .collect();
        names.sort();
        names
    }
}

/// The graph's input values (names of graph inputs).
pub(crate) struct InputValues {
    /// (A, T, 6)
    pub history: String,
    /// (A, T)
    pub history_mask: String,
    /// (A, B, T, 6)
    pub neighbors: String,
    /// (A, B, T)
    pub neighbor_mask: String,
    /// (A, B)
    pub neighbor_valid: String,
    /// (A, B) int64
    pub neighbor_types: String,
    /// (A) int64
    pub target_types: String,
    /// The map inputs; `None` for a map-free model.
    pub road: Option<RoadInputs>,
}

/// The polyline inputs of a model with a map.
pub(crate) struct RoadInputs {
    /// (A, L, P, F)
    pub polylines: String,
    /// (A, L)
    pub polyline_valid: String,
    /// (A, L) int64 each
    pub polyline_kinds: String,
    pub polyline_lane_types: String,
    pub polyline_marks: String,
    pub polyline_intersections: String,
}

/// The graph's output values.
pub(crate) struct OutputValues {
    /// (A, N·M, H, 2), agent frame.
    pub trajectories: String,
    /// (A, N·M): softmax per head ÷ N.
    pub probabilities: String,
    /// (A, N·M, H, P) raw scale parameters.
    pub scales: String,
    /// (A, K, 2), agent frame.
    pub anchor_endpoints: String,
}

fn refs(values: &[String]) -> Vec<&str> {
    values.iter().map(String::as_str).collect()
}

/// Which encoding a sequence encoder returns.
#[derive(Clone, Copy)]
enum Output {
    /// (N, S, D)
    All,
    /// (N, D) at one position.
    At(usize),
    /// (N, D): max over positions (every position valid: polyline segments).
    MaxPool,
}

pub(crate) struct NetworkExport<'a> {
    pub graph: GraphBuilder,
    pub weights: Weights,
    config: &'a ModelConfig,
    subsets: &'a [Vec<u32>],
}

const NORM_EPSILON: f32 = 1e-5;
/// The score of a padded key (as `prophnet_model::attention::mask_scores`).
const MASKED_SCORE: f32 = -1e9;

impl<'a> NetworkExport<'a> {
    /// Refuses the configurations the export does not write out.
    pub(crate) fn new(
        config: &'a ModelConfig,
        subsets: &'a [Vec<u32>],
        weights: Weights,
    ) -> Result<Self, ExportError> {
        if config.encoder != EncoderKind::Gmlp {
            return Err(ExportError::Unsupported {
                what: format!(
                    "encoder {:?} (the export writes the paper's gMLP encoders only)",
                    config.encoder
                ),
            });
        }
        Ok(Self {
            graph: GraphBuilder::default(),
            weights,
            config,
            subsets,
        })
    }

    /// A weight as an initializer under its checkpoint name.
    fn param(&mut self, name: &str) -> Result<String, ExportError> {
        let (dims, values) = self.weights.get(name)?.clone();
        Ok(self.graph.weight(name, &dims, &values))
    }

    /// `Dense::forward_t`: x (…, in) → (…, out); the weight is stored transposed,
    /// (in, out), so one MatMul serves every rank.
    fn dense(&mut self, x: &str, prefix: &str) -> Result<String, ExportError> {
        let weight_name = format!("{prefix}.weight");
        let (dims, values) = self.weights.get(&weight_name)?.clone();
        let [out_dim, in_dim] = dims[..] else {
            return Err(ExportError::BadWeight {
                name: weight_name,
                problem: format!("expected (out, in), got {dims:?}"),
            });
        };
        let mut transposed = vec![0f32; values.len()];
        for o in 0..out_dim {
            for i in 0..in_dim {
                transposed[i * out_dim + o] = values[o * in_dim + i];
            }
        }
        let weight =
            self.graph
                .weight(&format!("{weight_name}.t"), &[in_dim, out_dim], &transposed);
        let product = self.graph.matmul(x, &weight);
        let bias_name = format!("{prefix}.bias");
        if self.weights.tensors.contains_key(&bias_name) {
            let bias = self.param(&bias_name)?;
            Ok(self.graph.add(&product, &bias))
        } else {
            Ok(product)
        }
    }

    /// `LayerNorm::forward_t` (ε = 1e-5).
    fn layer_norm(&mut self, x: &str, prefix: &str) -> Result<String, ExportError> {
        let weight = self.param(&format!("{prefix}.weight"))?;
        let bias = self.param(&format!("{prefix}.bias"))?;
        Ok(self.graph.layer_norm(x, &weight, &bias, NORM_EPSILON))
    }

    /// GELU, tanh form (candle's `gelu`): x · (½ + ½ tanh(√(2/π) (x + 0.044715 x³))),
    /// in primitive operators so that any runtime (and opset 17) takes it.
    fn gelu(&mut self, x: &str) -> String {
        let g = &mut self.graph;
        let square = g.mul(x, x);
        let cube = g.mul(&square, x);
        let cubic = g.scale(&cube, 0.044_715);
        let inner = g.add(x, &cubic);
        let inner = g.scale(&inner, 0.797_884_6);
        let tanh = g.tanh(&inner);
        let half_tanh = g.scale(&tanh, 0.5);
        let half = g.const_f32("half", &[], &[0.5]);
        let gate = g.add(&half_tanh, &half);
        g.mul(x, &gate)
    }

    /// `SpatialGatingUnit`'s mixing weights, masked by `mask` (N, S) as the model
    /// does (padded positions are left out of every position's mix): the (S, S)
    /// weight, or its row `at` (1, S), times the mask as columns → (N, ·, S).
    fn spatial_weights(
        &mut self,
        prefix: &str,
        mask: Option<&str>,
        sequence: usize,
        at: Option<usize>,
    ) -> Result<String, ExportError> {
        let name = format!("{prefix}.spatial_weight");
        let weight = match at {
            None => self.param(&name)?,
            Some(at) => {
                let (_dims, values) = self.weights.get(&name)?.clone();
                let row = &values[at * sequence..(at + 1) * sequence];
                self.graph
                    .weight(&format!("{name}.row{at}"), &[1, sequence], row)
            }
        };
        Ok(match mask {
            None => weight,
            Some(mask) => {
                let columns = self.graph.reshape(mask, &[-1, 1, sequence as i64]);
                self.graph.mul(&weight, &columns)
            }
        })
    }

    /// `GmlpBlock::forward` (`at` = None) or `GmlpBlock::forward_at` (x (N, S, D) →
    /// (N, 1, D)); `mask` None means every position is valid.
    fn gmlp_block(
        &mut self,
        x: &str,
        mask: Option<&str>,
        prefix: &str,
        sequence: usize,
        at: Option<usize>,
    ) -> Result<String, ExportError> {
        let ffn = self.config.gmlp_ffn as i64;
        let normed = self.layer_norm(x, &format!("{prefix}.norm"))?;
        let z = self.dense(&normed, &format!("{prefix}.channel_in"))?;
        let z = self.gelu(&z);
        let u = match at {
            None => self.graph.slice(&z, &[2], &[0], &[ffn]),
            Some(at) => self
                .graph
                .slice(&z, &[1, 2], &[at as i64, 0], &[at as i64 + 1, ffn]),
        };
        let v = self.graph.slice(&z, &[2], &[ffn], &[2 * ffn]);
        let v = self.layer_norm(&v, &format!("{prefix}.gating.norm"))?;
        let gating = format!("{prefix}.gating");
        let weights = self.spatial_weights(&gating, mask, sequence, at)?;
        let mixed = self.graph.matmul(&weights, &v);
        let bias_name = format!("{gating}.spatial_bias");
        let (_dims, bias) = self.weights.get(&bias_name)?.clone();
        let bias = match at {
            None => self.graph.weight(&bias_name, &[sequence, 1], &bias),
            Some(at) => {
                self.graph
                    .weight(&format!("{bias_name}.at{at}"), &[1, 1], &bias[at..at + 1])
            }
        };
        let mixed = self.graph.add(&mixed, &bias);
        let gated = self.graph.mul(&u, &mixed);
        let out = self.dense(&gated, &format!("{prefix}.channel_out"))?;
        let residual = match at {
            None => x.to_owned(),
            Some(at) => self.graph.slice(x, &[1], &[at as i64], &[at as i64 + 1]),
        };
        Ok(self.graph.add(&residual, &out))
    }

    /// `SequenceEncoder`: input projection, gMLP blocks, final norm; x (N, S, F).
    fn encoder(
        &mut self,
        x: &str,
        mask: Option<&str>,
        prefix: &str,
        sequence: usize,
        output: Output,
    ) -> Result<String, ExportError> {
        let mut h = self.dense(x, &format!("{prefix}.input"))?;
        let depth = self.config.gmlp_depth;
        for block in 0..depth {
            let at = match output {
                Output::At(at) if block + 1 == depth => Some(at),
                _ => None,
            };
            h = self.gmlp_block(&h, mask, &format!("{prefix}.blocks.{block}"), sequence, at)?;
        }
        let h = self.layer_norm(&h, &format!("{prefix}.norm"))?;
        Ok(match output {
            Output::All => h,
            Output::At(_) => self.graph.squeeze(&h, &[1]),
            Output::MaxPool => self.graph.reduce_max(&h, &[1]),
        })
    }

    /// `MultiHeadAttention::forward`: queries (N | 1, S_q, D), keys (N, S_k, D),
    /// key_mask (N, S_k) → (N, S_q, D).
    fn attention(
        &mut self,
        queries: &str,
        keys: &str,
        key_mask: Option<&str>,
        prefix: &str,
        key_count: usize,
    ) -> Result<String, ExportError> {
        let d = self.config.d_model as i64;
        let heads = self.config.attention_heads as i64;
        let head_dim = d / heads;
        let q = self.dense(queries, &format!("{prefix}.query"))?;
        let k = self.dense(keys, &format!("{prefix}.key"))?;
        let v = self.dense(keys, &format!("{prefix}.value"))?;
        let g = &mut self.graph;
        let q = g.scale(&q, 1.0 / (head_dim as f32).sqrt());
        let q = g.reshape(&q, &[0, 0, heads, head_dim]);
        let q = g.transpose(&q, &[0, 2, 1, 3]); // (N, H, S_q, hd)
        let k = g.reshape(&k, &[0, 0, heads, head_dim]);
        let k = g.transpose(&k, &[0, 2, 3, 1]); // (N, H, hd, S_k)
        let v = g.reshape(&v, &[0, 0, heads, head_dim]);
        let v = g.transpose(&v, &[0, 2, 1, 3]); // (N, H, S_k, hd)
        let mut scores = g.matmul(&q, &k); // (N, H, S_q, S_k)
        if let Some(mask) = key_mask {
            let valid = g.at_least(mask, 0.5);
            let valid = g.reshape(&valid, &[-1, 1, 1, key_count as i64]);
            let masked = g.const_f32("masked_score", &[], &[MASKED_SCORE]);
            scores = g.where_(&valid, &scores, &masked);
        }
        let weights = g.softmax(&scores, -1);
        let context = g.matmul(&weights, &v); // (N, H, S_q, hd)
        let context = g.transpose(&context, &[0, 2, 1, 3]);
        let context = g.reshape(&context, &[0, 0, d]);
        self.dense(&context, &format!("{prefix}.output"))
    }

    /// `FeedForward::forward_t`.
    fn feed_forward(&mut self, x: &str, prefix: &str) -> Result<String, ExportError> {
        let hidden = self.dense(x, &format!("{prefix}.fc1"))?;
        let hidden = self.gelu(&hidden);
        self.dense(&hidden, &format!("{prefix}.fc2"))
    }

    /// `AttentionLayer::forward` (`context` Some: cross-attention with a context
    /// norm) or `forward_first` (`first_only`: token 0's output, (N, 1, D)).
    fn attention_layer(
        &mut self,
        x: &str,
        context: Option<&str>,
        key_mask: Option<&str>,
        prefix: &str,
        key_count: usize,
        first_only: bool,
    ) -> Result<String, ExportError> {
        let normed = self.layer_norm(x, &format!("{prefix}.query_norm"))?;
        let attention = format!("{prefix}.attention");
        let (x, attended) = match context {
            Some(context) => {
                let keys = self.layer_norm(context, &format!("{prefix}.context_norm"))?;
                let attended = self.attention(&normed, &keys, key_mask, &attention, key_count)?;
                (x.to_owned(), attended)
            }
            None if first_only => {
                let query = self.graph.slice(&normed, &[1], &[0], &[1]);
                let attended = self.attention(&query, &normed, key_mask, &attention, key_count)?;
                (self.graph.slice(x, &[1], &[0], &[1]), attended)
            }
            None => {
                let attended = self.attention(&normed, &normed, key_mask, &attention, key_count)?;
                (x.to_owned(), attended)
            }
        };
        let x = self.graph.add(&x, &attended);
        let normed = self.layer_norm(&x, &format!("{prefix}.ffn_norm"))?;
        let h = self.feed_forward(&normed, &format!("{prefix}.ffn"))?;
        Ok(self.graph.add(&x, &h))
    }

    /// `Embedding::forward`: rows of the table for int64 indices.
    fn embedding(&mut self, indices: &str, name: &str) -> Result<String, ExportError> {
        let table = self.param(&format!("{name}.weight"))?;
        Ok(self.graph.gather(&table, indices, 0))
    }

    /// `ProphNet::encode` → (F_hist (A, T, D), S (A, 1+B+L, D), S mask (A, 1+B+L)).
    fn encode(&mut self, inputs: &InputValues) -> Result<(String, String, String), ExportError> {
        let f = &self.config.features;
        let (t, b, d) = (f.history_steps, f.max_neighbors, self.config.d_model);
        let (t_i, b_i, d_i) = (t as i64, b as i64, d as i64);
        let history = self.encoder(
            &inputs.history,
            Some(&inputs.history_mask),
            "history_encoder",
            t,
            Output::All,
        )?;
        let at_t0 = self.graph.slice(&history, &[1], &[t_i - 1], &[t_i]);
        let at_t0 = self.graph.squeeze(&at_t0, &[1]);
        let target_type = self.embedding(&inputs.target_types, "object_type_embedding")?;
        let history_compact = self.graph.add(&at_t0, &target_type);
        let neighbors = self
            .graph
            .reshape(&inputs.neighbors, &[-1, t_i, AGENT_FEATURES as i64]);
        let neighbor_mask = self.graph.reshape(&inputs.neighbor_mask, &[-1, t_i]);
        let relation = self.encoder(
            &neighbors,
            Some(&neighbor_mask),
            "relation_encoder",
            t,
            Output::At(t - 1),
        )?;
        let relation = self.graph.reshape(&relation, &[-1, b_i, d_i]);
        // The object-type table is one initializer, read by both gathers.
        let table = "object_type_embedding.weight".to_owned();
        let neighbor_type = self.graph.gather(&table, &inputs.neighbor_types, 0);
        let relation_compact = self.graph.add(&relation, &neighbor_type);
        // The target token is always valid: ones (A, 1).
        let one = self.graph.const_f32("one", &[1, 1], &[1.0]);
        let agents = self.graph.shape(&inputs.target_types);
        let column = self.graph.const_i64("one_column", &[1]);
        let ones_shape = self.graph.concat(&[&agents, &column], 0);
        let target_valid = self.graph.expand(&one, &ones_shape);
        let target_token = self.graph.unsqueeze(&history_compact, &[1]);
        let (scene, mask) = match &inputs.road {
            Some(road) => {
                let road_compact = self.road(road)?;
                let scene = self
                    .graph
                    .concat(&[&target_token, &relation_compact, &road_compact], 1);
                let mask = self.graph.concat(
                    &[&target_valid, &inputs.neighbor_valid, &road.polyline_valid],
                    1,
                );
                (scene, mask)
            }
            None => (
                self.graph.concat(&[&target_token, &relation_compact], 1),
                self.graph
                    .concat(&[&target_valid, &inputs.neighbor_valid], 1),
            ),
        };
        Ok((history, scene, mask))
    }

    /// `RoadEncoding::forward`: G_road max-pooled over each polyline's segments plus
    /// the attribute embeddings → (A, L, D).
    fn road(&mut self, road: &RoadInputs) -> Result<String, ExportError> {
        let f = &self.config.features;
        let (l, p, width) = (
            f.max_polylines,
            f.segments_per_polyline,
            f.segment_features(),
        );
        let polylines = self
            .graph
            .reshape(&road.polylines, &[-1, p as i64, width as i64]);
        let pooled = self.encoder(&polylines, None, "road_encoder", p, Output::MaxPool)?;
        let pooled = self
            .graph
            .reshape(&pooled, &[-1, l as i64, self.config.d_model as i64]);
        let kind = self.embedding(&road.polyline_kinds, "polyline_kind_embedding")?;
        let lane = self.embedding(&road.polyline_lane_types, "lane_type_embedding")?;
        let mark = self.embedding(&road.polyline_marks, "mark_type_embedding")?;
        let crossing = self.embedding(&road.polyline_intersections, "intersection_embedding")?;
        let sum = self.graph.add(&pooled, &kind);
        let sum = self.graph.add(&sum, &lane);
        let marks = self.graph.add(&mark, &crossing);
        Ok(self.graph.add(&sum, &marks))
    }

    /// The whole network: inputs → outputs.
    pub(crate) fn forward(&mut self, inputs: &InputValues) -> Result<OutputValues, ExportError> {
        let config = self.config;
        let f = &config.features;
        let (t, h) = (f.history_steps, f.future_steps);
        let (k, d) = (config.num_proposals, config.d_model);
        let (history, scene, scene_mask) = self.encode(inputs)?;
        let scene_tokens = 1
            + f.max_neighbors
            + if inputs.road.is_some() {
                f.max_polylines
            } else {
                0
            };

        // Proposals: the K queries (one copy, broadcast over agents) attend to F_hist.
        let (_dims, queries) = self.weights.get("proposals.queries")?.clone();
        let mut proposals = self.graph.weight("proposals.queries", &[1, k, d], &queries);
        for layer in 0..config.cross_attention_layers {
            proposals = self.attention_layer(
                &proposals,
                Some(&history),
                Some(&inputs.history_mask),
                &format!("proposals.layers.{layer}"),
                t,
                false,
            )?;
        }

        // Anchors: self-attention over AcSR, the last layer for R_1 only.
        let layers = config.self_attention_layers;
        if layers == 0 {
            return Err(ExportError::Unsupported {
                what: "anchor learning without a self-attention layer".into(),
            });
        }
        let mut x = scene;
        for layer in 0..layers {
            x = self.attention_layer(
                &x,
                None,
                Some(&scene_mask),
                &format!("anchors.layers.{layer}"),
                scene_tokens,
                layer + 1 == layers,
            )?;
        }
        let first = self.graph.squeeze(&x, &[1]);
        let target_token = self.layer_norm(&first, "anchors.norm")?;
        let hidden = self.dense(&target_token, "anchors.anchor_mlp.fc1")?;
        let hidden = self.gelu(&hidden);
        let embeddings = self.dense(&hidden, "anchors.anchor_mlp.fc2")?;
        let embeddings = self.graph.reshape(&embeddings, &[-1, k as i64, d as i64]);
        let endpoints = self.dense(&embeddings, "anchors.endpoint_head")?;
        let mut endpoints = self.graph.scale(&endpoints, config.output_scale as f32);
        let embeddings = match config.anchors {
            AnchorKind::Embedding => embeddings,
            AnchorKind::Points => {
                let unscaled = self
                    .graph
                    .scale(&endpoints, 1.0 / config.output_scale as f32);
                let hidden = self.dense(&unscaled, "anchors.point_embed.fc1")?;
                let hidden = self.gelu(&hidden);
                self.dense(&hidden, "anchors.point_embed.fc2")?
            }
        };

        // AiP.
        let aip = match config.fusion {
            FusionKind::Sum => self.graph.add(&proposals, &embeddings),
            FusionKind::Attention => self.attention_layer(
                &proposals,
                Some(&embeddings),
                None,
                "fusion.attention",
                k,
                false,
            )?,
        };

        // Hydra heads, concatenated: candidate c = head · M + mode.
        let (mut trajectories, scales, logits) = self.hydra(&aip)?;
        if config.trajectory_prior == TrajectoryPrior::ConstantVelocity {
            let velocity =
                self.graph
                    .slice(&inputs.history, &[1, 2], &[t as i64 - 1, 2], &[t as i64, 4]);
            let times: Vec<f32> = (1..=h).map(|s| s as f32 * 0.1).collect();
            let times = self.graph.const_f32("prior_times", &[1, h, 1], &times);
            let prior = self.graph.mul(&velocity, &times); // (A, H, 2)
            let per_candidate = self.graph.unsqueeze(&prior, &[1]);
            trajectories = self.graph.add(&trajectories, &per_candidate);
            let at_end = self.graph.slice(&prior, &[1], &[h as i64 - 1], &[h as i64]);
            endpoints = self.graph.add(&endpoints, &at_end);
        }
        let probabilities = self.graph.softmax(&logits, -1);
        let probabilities = self
            .graph
            .scale(&probabilities, 1.0 / config.num_hydra_heads as f32);
        let candidates = (config.num_hydra_heads * config.num_modes) as i64;
        let probabilities = self.graph.reshape(&probabilities, &[-1, candidates]);
        Ok(OutputValues {
            trajectories,
            probabilities,
            scales,
            anchor_endpoints: endpoints,
        })
    }

    /// `HydraHeads::forward` → (means (A, N·M, H, 2), scales (A, N·M, H, P), logits
    /// (A, N, M)).
    fn hydra(&mut self, aip: &str) -> Result<(String, String, String), ExportError> {
        let config = self.config;
        let h = config.features.future_steps as i64;
        let values_per_step = config.output_distribution.values_per_step() as i64;
        let scale_values = values_per_step - 2;
        let c = config.trajectory_basis as i64;
        let basis = (c > 0).then(|| {
            let values = bernstein_basis(h as usize, c as usize);
            self.graph
                .const_f32("bernstein_basis", &[h as usize, c as usize], &values)
        });
        let mut means = Vec::new();
        let mut scales = Vec::new();
        let mut logits = Vec::new();
        for (index, subset) in self.subsets.iter().enumerate() {
            let prefix = format!("hydra.heads.{index}");
            let m = subset.len() as i64;
            let rows: Vec<i64> = subset.iter().map(|&r| r as i64).collect();
            let rows = self.graph.const_i64(&format!("{prefix}.subset"), &rows);
            let rows = self.graph.gather(aip, &rows, 1);
            let rows = self.layer_norm(&rows, &format!("{prefix}.norm"))?;
            let hidden = self.dense(&rows, &format!("{prefix}.hidden"))?;
            let hidden = self.gelu(&hidden);
            let out = self.dense(&hidden, &format!("{prefix}.trajectory"))?;
            let (head_means, head_scales) = match &basis {
                None => {
                    let out = self.graph.reshape(&out, &[-1, m, h, values_per_step]);
                    let means = self.graph.slice(&out, &[3], &[0], &[2]);
                    let scales = self.graph.slice(&out, &[3], &[2], &[values_per_step]);
                    (means, scales)
                }
                Some(basis) => {
                    let control = self.graph.slice(&out, &[2], &[0], &[c * 2]);
                    let control = self.graph.reshape(&control, &[-1, m, c, 2]);
                    let means = self.graph.matmul(basis, &control);
                    let scales =
                        self.graph
                            .slice(&out, &[2], &[c * 2], &[c * 2 + h * scale_values]);
                    let scales = self.graph.reshape(&scales, &[-1, m, h, scale_values]);
                    (means, scales)
                }
            };
            means.push(self.graph.scale(&head_means, config.output_scale as f32));
            scales.push(head_scales);
            let logit_hidden = self.dense(&rows, &format!("{prefix}.logit_hidden"))?;
            let logit_hidden = self.gelu(&logit_hidden);
            let logit = self.dense(&logit_hidden, &format!("{prefix}.logit"))?;
            let logit = self.graph.reshape(&logit, &[-1, 1, m]);
            logits.push(logit);
        }
        let means = self.graph.concat(&refs(&means), 1);
        let scales = self.graph.concat(&refs(&scales), 1);
        let logits = self.graph.concat(&refs(&logits), 1);
        Ok((means, scales, logits))
    }
}
