//! Multi-head attention with a key-padding mask, and the pre-norm transformer
//! layers built on it (self-attention over AcSR, cross-attention for proposals).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::dense::{dense, Dense};
use crate::norm::{layer_norm, softmax_last, LayerNorm};

/// Multi-head scaled dot-product attention.
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    query: Dense,
    key: Dense,
    value: Dense,
    output: Dense,
    heads: usize,
    head_dim: usize,
}

/// Masks attention scores (N, H, S_q, S_k) with a key mask (N, S_k): scores of
/// padded keys (mask < 0.5, the rule of [`crate::cpu::attention::key_is_valid`])
/// become −1e9 exactly, so a row with no real key has equal scores and uniform
/// weights — the same as the fast path, whatever the scores' size. In f16, whose
/// range ends at ±65504, they become −65504 (−1e9 would be −∞, and a row of −∞ NaN).
pub fn mask_scores(scores: &Tensor, key_mask: &Tensor) -> Result<Tensor> {
    let (n, s) = key_mask.dims2()?;
    let valid = key_mask
        .ge(0.5)?
        .reshape((n, 1, 1, s))?
        .broadcast_as(scores.shape())?;
    let masked_score = if scores.dtype() == candle_core::DType::F16 {
        -65504f32
    } else {
        -1e9f32
    };
    let padded =
        Tensor::full(masked_score, scores.shape(), scores.device())?.to_dtype(scores.dtype())?;
    valid.where_cond(scores, &padded)
}

impl MultiHeadAttention {
    pub fn new(d_model: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            query: dense(d_model, d_model, vb.pp("query"))?,
            key: dense(d_model, d_model, vb.pp("key"))?,
            value: dense(d_model, d_model, vb.pp("value"))?,
            output: dense(d_model, d_model, vb.pp("output"))?,
            heads,
            head_dim: d_model / heads,
        })
    }

    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (n, s, _d) = x.dims3()?;
        x.reshape((n, s, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `queries`: (N, S_q, D), `keys`: (N, S_k, D), `key_mask`: (N, S_k) of 1 for
    /// valid keys → (N, S_q, D).
    pub fn forward(
        &self,
        queries: &Tensor,
        keys: &Tensor,
        key_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (_n, _s_q, _d) = queries.dims3()?;
        let (_n, _s_k, _d) = keys.dims3()?;
        let q = self.query.forward_t(queries, train)?;
        let k = self.key.forward_t(keys, train)?;
        let v = self.value.forward_t(keys, train)?;
        let context = crate::cpu::attention(&q, &k, &v, key_mask, self.heads, train, || {
            self.reference_context(&q, &k, &v, key_mask, train)
        })?;
        self.output.forward_t(&context, train)
    }

    /// [`MultiHeadAttention::forward`] for one query per row, with the key and value
    /// projections folded onto the query side: head h scores key j as
    /// (W_k,hᵀ q_h)·x_j + q_h·b_k,h and returns W_v,h (Σ_j p_j x_j) + b_v,h (the
    /// weights sum to 1, padded keys included as in `forward`). The same function as
    /// `forward` up to rounding, in D² + 2·H·S·D multiply-adds per row instead of
    /// 2·S·D² for projecting every key — what lets the last AcSR layer, read only at
    /// the target token, skip projecting the scene's 161 tokens.
    ///
    /// `query`: (N, 1, D), `keys`: (N, S, D), `key_mask`: (N, S) → (N, 1, D).
    pub fn forward_single_query(
        &self,
        query: &Tensor,
        keys: &Tensor,
        key_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (n, one, d) = query.dims3()?;
        let (_n, s, _d) = keys.dims3()?;
        if one != 1 {
            candle_core::bail!("forward_single_query takes one query per row, got {one}");
        }
        let (heads, head_dim) = (self.heads, self.head_dim);
        let scale = 1.0 / (head_dim as f64).sqrt();
        // (H, N, d_h)
        let q = self
            .query
            .forward_t(query, train)?
            .reshape((n, heads, head_dim))?
            .transpose(0, 1)?
            .contiguous()?;
        // W_k,hᵀ q_h: (H, N, d_h) × (H, d_h, D) → (N, H, D)
        let key_weight = self.key.weight().reshape((heads, head_dim, d))?;
        let folded_query = (q.matmul(&key_weight)?.transpose(0, 1)?.contiguous()? * scale)?;
        let mut scores = folded_query.matmul(&keys.t()?)?; // (N, H, S)
        if let Some(key_bias) = self.key.bias() {
            // q_h·b_k,h: the same for every key (softmax ignores it; kept so that this
            // is `forward`'s function term for term).
            let bias_scores = q
                .matmul(&key_bias.reshape((heads, head_dim, 1))?)?
                .transpose(0, 1)?; // (N, H, 1)
            scores = scores.broadcast_add(&(bias_scores * scale)?)?;
        }
        if let Some(mask) = key_mask {
            scores =
                mask_scores(&scores.reshape((n, heads, 1, s))?, mask)?.reshape((n, heads, s))?;
        }
        let weights = softmax_last(&scores, train)?;
        // Σ_j p_j x_j: (N, H, D), then W_v,h per head: (H, N, D) × (H, D, d_h).
        let pooled = weights.matmul(keys)?.transpose(0, 1)?.contiguous()?;
        let value_weight = self.value.weight().reshape((heads, head_dim, d))?;
        let mut context = pooled
            .matmul(&value_weight.t()?)?
            .transpose(0, 1)?
            .reshape((n, 1, heads * head_dim))?;
        if let Some(value_bias) = self.value.bias() {
            context = context.broadcast_add(value_bias)?;
        }
        self.output.forward_t(&context, train)
    }

    /// Scaled dot-product attention of projected queries, keys and values, heads
    /// split and merged (the composed reference of [`crate::cpu::attention`]).
    fn reference_context(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        key_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (n, s_q, d) = q.dims3()?;
        let q = (self.split_heads(q)? / (self.head_dim as f64).sqrt())?;
        let k = self.split_heads(k)?;
        let v = self.split_heads(v)?;
        let mut scores = q.matmul(&k.t()?)?;
        if let Some(mask) = key_mask {
            scores = mask_scores(&scores, mask)?;
        }
        let weights = softmax_last(&scores, train)?;
        weights.matmul(&v)?.transpose(1, 2)?.reshape((n, s_q, d))
    }
}

/// Position-wise feed-forward: Dense → GELU → Dense.
#[derive(Debug, Clone)]
pub struct FeedForward {
    fc1: Dense,
    fc2: Dense,
}

impl FeedForward {
    pub fn new(d_model: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: dense(d_model, hidden, vb.pp("fc1"))?,
            fc2: dense(hidden, d_model, vb.pp("fc2"))?,
        })
    }
}

impl FeedForward {
    /// `x`: (…, D) → (…, D).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let hidden = crate::cpu::gelu(&self.fc1.forward_t(x, train)?)?;
        self.fc2.forward_t(&hidden, train)
    }

    /// `residual + forward_t(normed)` (both (…, D)), the pre-norm layer's residual
    /// branch without dropout: in evaluation one fused kernel where it runs
    /// ([`crate::cpu::feed_forward_residual`]), otherwise the layers one by one.
    pub fn forward_residual(
        &self,
        residual: &Tensor,
        normed: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let op_by_op = || residual + self.forward_t(normed, train)?;
        if train {
            return op_by_op();
        }
        crate::cpu::feed_forward_residual(
            residual,
            normed,
            self.fc1.weights(),
            self.fc2.weights(),
            op_by_op,
        )
    }
}

/// The source of a model's dropout masks: one seed per training step (set by the
/// trainer, [`crate::ProphNet::set_dropout_seed`]) and a counter of the masks drawn
/// since, so that the same seed, data and step give the same masks — a run is
/// reproducible and a resumed one draws the masks the uninterrupted one drew.
#[derive(Debug, Default)]
pub struct DropoutClock {
    seed: AtomicU64,
    calls: AtomicU64,
}

impl DropoutClock {
    /// Starts a new sequence of masks from `seed`.
    pub fn reseed(&self, seed: u64) {
        self.seed.store(seed, Ordering::SeqCst);
        self.calls.store(0, Ordering::SeqCst);
    }

    /// The seed of the next mask (SplitMix64 of the step seed and the mask's number).
    fn next_mask_seed(&self) -> u64 {
        let call = self.calls.fetch_add(1, Ordering::SeqCst);
        let mut z = self
            .seed
            .load(Ordering::SeqCst)
            .wrapping_add(call.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

thread_local! {
    /// The clock the layers built in this scope share ([`with_dropout_clock`]).
    static BUILD_CLOCK: std::cell::RefCell<Option<Arc<DropoutClock>>> =
        const { std::cell::RefCell::new(None) };
}

/// Builds layers with `build` whose dropouts all draw from `clock` (what
/// `ProphNet::new` does, as `init::with_init_seed` does for the weights).
pub fn with_dropout_clock<R>(clock: Arc<DropoutClock>, build: impl FnOnce() -> R) -> R {
    struct Restore(Option<Arc<DropoutClock>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            BUILD_CLOCK.with(|c| *c.borrow_mut() = self.0.take());
        }
    }
    let _restore = Restore(BUILD_CLOCK.with(|c| c.borrow_mut().replace(clock)));
    build()
}

/// Inverted dropout on the residual branches ([`crate::cpu::dropout`]); its masks
/// come from the model's [`DropoutClock`].
#[derive(Debug, Clone)]
pub struct Dropout {
    probability: f32,
    clock: Arc<DropoutClock>,
}

impl Dropout {
    pub fn new(probability: f32) -> Self {
        let clock = BUILD_CLOCK.with(|c| c.borrow().clone()).unwrap_or_default();
        Self { probability, clock }
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.probability == 0.0 {
            return Ok(x.clone());
        }
        crate::cpu::dropout(x, self.probability, train, self.clock.next_mask_seed())
    }
}

/// A pre-norm transformer layer; self-attention when `context` is None, otherwise
/// cross-attention of the queries to `context`.
#[derive(Debug, Clone)]
pub struct AttentionLayer {
    query_norm: LayerNorm,
    context_norm: Option<LayerNorm>,
    attention: MultiHeadAttention,
    ffn_norm: LayerNorm,
    ffn: FeedForward,
    dropout: Dropout,
}

impl AttentionLayer {
    pub fn new(
        d_model: usize,
        heads: usize,
        ffn: usize,
        dropout: f32,
        cross: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            query_norm: layer_norm(d_model, 1e-5, vb.pp("query_norm"))?,
            context_norm: if cross {
                Some(layer_norm(d_model, 1e-5, vb.pp("context_norm"))?)
            } else {
                None
            },
            attention: MultiHeadAttention::new(d_model, heads, vb.pp("attention"))?,
            ffn_norm: layer_norm(d_model, 1e-5, vb.pp("ffn_norm"))?,
            ffn: FeedForward::new(d_model, ffn, vb.pp("ffn"))?,
            dropout: Dropout::new(dropout),
        })
    }

    /// `x`: (N, S_q, D); `context`: (N, S_k, D) for cross-attention; `key_mask`:
    /// (N, S_k) of 1 for valid keys → (N, S_q, D).
    pub fn forward(
        &self,
        x: &Tensor,
        context: Option<&Tensor>,
        key_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (_n, _s, _d) = x.dims3()?;
        let q = self.query_norm.forward_t(x, train)?;
        let attended = match (context, &self.context_norm) {
            (Some(context), Some(norm)) => {
                self.attention
                    .forward(&q, &norm.forward_t(context, train)?, key_mask, train)?
            }
            (Some(context), None) => self.attention.forward(&q, context, key_mask, train)?,
            (None, _) => self.attention.forward(&q, &q, key_mask, train)?,
        };
        let x = (x + self.dropout.forward(&attended, train)?)?;
        self.feed_forward_branch(&x, train)
    }

    /// x + dropout(FFN(LN(x))); in evaluation (no dropout) the FFN and the residual
    /// are one fused kernel where it runs ([`FeedForward::forward_residual`]).
    fn feed_forward_branch(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let normed = self.ffn_norm.forward_t(x, train)?;
        if !train {
            return self.ffn.forward_residual(x, &normed, train);
        }
        let h = self.ffn.forward_t(&normed, train)?;
        x + self.dropout.forward(&h, train)?
    }
}

impl AttentionLayer {
    /// A self-attention layer's output for the first token only: `x`: (N, S, D) →
    /// (N, 1, D), equal to `forward(x, None, ..)` at token 0.
    pub fn forward_first(
        &self,
        x: &Tensor,
        key_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (_n, _s, _d) = x.dims3()?;
        let normed = self.query_norm.forward_t(x, train)?;
        let query = normed.narrow(1, 0, 1)?;
        let attended = self
            .attention
            .forward_single_query(&query, &normed, key_mask, train)?;
        let first = (x.narrow(1, 0, 1)? + self.dropout.forward(&attended, train)?)?;
        self.feed_forward_branch(&first, train)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};

    use super::AttentionLayer;

    /// The fused attention core against the composed reference, with random
    /// weights and padded keys (one agent with a single valid key).
    #[test]
    fn fused_attention_equals_the_reference_path() {
        if !crate::cpu::fast_kernels_available() {
            eprintln!("SKIPPED fused_attention_equals_the_reference_path: this CPU has no FMA, so the fast kernels never run and there is nothing to compare");
            return;
        }
        let device = Device::Cpu;
        let (n, s_q, s_k, d) = (5, 7, 11, 32);
        for cross in [false, true] {
            let varmap = VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
            let layer = AttentionLayer::new(d, 4, 64, 0.1, cross, vb).unwrap();
            for var in varmap.all_vars() {
                var.set(&Tensor::randn(0f32, 0.5, var.dims(), &device).unwrap())
                    .unwrap();
            }
            let s_keys = if cross { s_k } else { s_q };
            let x = Tensor::randn(0f32, 1.0, (n, s_q, d), &device).unwrap();
            let context = Tensor::randn(0f32, 1.0, (n, s_keys, d), &device).unwrap();
            let mut mask = Tensor::rand(0f32, 1.0, (n, s_keys), &device)
                .unwrap()
                .ge(0.4)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            for row in mask.iter_mut() {
                row[0] = 1.0;
            }
            mask[2][1..].fill(0.0);
            // A row with every key padded: uniform weights on both paths (the fast
            // path used to attend with the real scores).
            mask[3].fill(0.0);
            // Masks other than 0/1 mean the same on both paths (≥ 0.5 is real).
            mask[4][1] = 0.7;
            mask[4][2] = 0.3;
            let mask = Tensor::new(mask, &device).unwrap();
            let run = |layer: &AttentionLayer| {
                let full = layer
                    .forward(&x, cross.then_some(&context), Some(&mask), false)
                    .unwrap();
                let first = if cross {
                    full.narrow(1, 0, 1).unwrap()
                } else {
                    layer.forward_first(&x, Some(&mask), false).unwrap()
                };
                (full, first)
            };
            let before = crate::cpu::fast_kernel_calls();
            let fused = run(&layer);
            assert!(
                crate::cpu::fast_kernel_calls() > before,
                "the fast attention core did not run"
            );
            let reference = crate::cpu::with_reference_path(|| run(&layer));
            for (name, a, b) in [
                ("all queries", &fused.0, &reference.0),
                ("first token", &fused.1, &reference.1),
            ] {
                let diff = crate::compare::max_abs_diff(a, b).unwrap();
                assert!(diff < 1e-4, "cross = {cross}, {name}: max |Δ| = {diff}");
            }
            // `forward_first` (keys and values folded onto the one query) is the full
            // layer at token 0, on both paths, padded and all-padded rows included.
            if !cross {
                for (path, (full, first)) in [("fast", &fused), ("reference", &reference)] {
                    let token0 = full.narrow(1, 0, 1).unwrap();
                    let diff = crate::compare::max_abs_diff(first, &token0).unwrap();
                    assert!(
                        diff < 1e-4,
                        "{path}: forward_first vs forward at token 0: {diff}"
                    );
                }
            }
        }
    }
}
