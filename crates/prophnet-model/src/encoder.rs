//! The sequence encoders G_hist, G_rela and G_road: an input projection followed by
//! gMLP blocks (or the MLP / 1-D CNN ablations), over a fixed-length sequence.

use candle_core::{Module, Result, Tensor};
use candle_nn::{conv1d, Conv1d, Conv1dConfig, VarBuilder};

use crate::config::{EncoderKind, ModelConfig};
use crate::cpu::encoder::FusedEncoder;
use crate::cpu::{EncoderOutput, FoldedEncoderWeights, Prepared};
use crate::dense::{dense, Dense};
use crate::gmlp::GmlpBlock;
use crate::norm::{layer_norm, LayerNorm};

/// A residual block of one of the ablation encoders.
#[derive(Debug, Clone)]
enum AblationBlock {
    Mlp {
        norm: LayerNorm,
        fc1: Dense,
        fc2: Dense,
    },
    Cnn {
        norm: LayerNorm,
        conv: Conv1d,
        fc: Dense,
    },
}

impl AblationBlock {
    fn forward(&self, x: &Tensor, mask: &Tensor, train: bool) -> Result<Tensor> {
        let (n, s, _d) = x.dims3()?;
        match self {
            AblationBlock::Mlp { norm, fc1, fc2 } => {
                let hidden = crate::cpu::gelu(&fc1.forward_t(&norm.forward_t(x, train)?, train)?)?;
                x + fc2.forward_t(&hidden, train)?
            }
            AblationBlock::Cnn { norm, conv, fc } => {
                // Padded steps are zeroed before the convolution so they don't leak.
                let h = norm
                    .forward_t(x, train)?
                    .broadcast_mul(&mask.reshape((n, s, 1))?)?;
                let h = conv
                    .forward(&h.transpose(1, 2)?.contiguous()?)?
                    .transpose(1, 2)?;
                x + fc.forward_t(&crate::cpu::gelu(&h)?, train)?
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
    input: Dense,
    blocks: Blocks,
    norm: LayerNorm,
    /// The folded one-block kernel, kept once the weights are fixed.
    folded: Prepared<FusedEncoder>,
}

/// Max over positions of `h` (N, S, D) where `mask` (N, S) ≥ 0.5; 0 for a sequence
/// without a valid position (the composed reference of [`crate::cpu::masked_max_pool`]).
pub fn masked_max_pool(h: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (n, s, d) = h.dims3()?;
    let valid = mask.ge(0.5)?;
    let spread = valid.reshape((n, s, 1))?.broadcast_as((n, s, d))?;
    let lowest = Tensor::full(f32::MIN, (n, s, d), h.device())?.to_dtype(h.dtype())?;
    let pooled = spread.where_cond(h, &lowest)?.max(1)?;
    let any = valid.max(1)?.reshape((n, 1))?.broadcast_as((n, d))?;
    any.where_cond(&pooled, &pooled.zeros_like()?)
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
                            fc1: dense(d, 2 * cfg.gmlp_ffn, vb.pp("fc1"))?,
                            fc2: dense(2 * cfg.gmlp_ffn, d, vb.pp("fc2"))?,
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
                            fc: dense(cfg.gmlp_ffn, d, vb.pp("fc"))?,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
        };
        Ok(Self {
            input: dense(input_features, d, vb.pp("input"))?,
            blocks,
            norm: layer_norm(d, 1e-5, vb.pp("norm"))?,
            folded: Prepared::default(),
        })
    }

    /// The parameters of a one-block gMLP encoder as the folded kernel takes them
    /// (`None` for any other encoder).
    fn folded_weights(&self) -> Option<FoldedEncoderWeights<'_>> {
        match &self.blocks {
            Blocks::Gmlp(blocks) if blocks.len() == 1 => Some(FoldedEncoderWeights {
                input: self.input.weights(),
                block: blocks[0].weights(),
                norm: self.norm.weights(),
            }),
            _ => None,
        }
    }

    /// The encoding at `output` ([`crate::cpu::folded_encoder`], with the layers
    /// below as its reference).
    fn encode(
        &self,
        x: &Tensor,
        mask: &Tensor,
        output: EncoderOutput,
        train: bool,
    ) -> Result<Tensor> {
        let (_n, _s, _f) = x.dims3()?;
        crate::cpu::folded_encoder(
            self.folded_weights(),
            &self.folded,
            x,
            mask,
            output,
            train,
            || self.encode_layers(x, mask, output, train),
        )
    }

    /// Input projection, blocks, final norm; at one position the last gMLP block
    /// computes its output (channel projection, mixing, norm) for that position only.
    fn encode_layers(
        &self,
        x: &Tensor,
        mask: &Tensor,
        output: EncoderOutput,
        train: bool,
    ) -> Result<Tensor> {
        let mut h = self.input.forward_t(x, train)?;
        if let (Blocks::Gmlp(blocks), EncoderOutput::At(at)) = (&self.blocks, output) {
            if let Some((last, rest)) = blocks.split_last() {
                for block in rest {
                    h = block.forward(&h, mask, train)?;
                }
                return self
                    .norm
                    .forward_t(&last.forward_at(&h, mask, at, train)?, train);
            }
        }
        match &self.blocks {
            Blocks::Gmlp(blocks) => {
                for block in blocks {
                    h = block.forward(&h, mask, train)?;
                }
            }
            Blocks::Ablation(blocks) => {
                for block in blocks {
                    h = block.forward(&h, mask, train)?;
                }
            }
        }
        let h = self.norm.forward_t(&h, train)?;
        match output {
            EncoderOutput::All => Ok(h),
            EncoderOutput::At(at) => h.narrow(1, at, 1)?.squeeze(1),
            EncoderOutput::MaxPool => {
                crate::cpu::masked_max_pool(&h, mask, || masked_max_pool(&h, mask))
            }
        }
    }

    /// The max over the valid positions (mask ≥ 0.5) of [`SequenceEncoder::forward`]:
    /// `x`: (N, S, F_in), `mask`: (N, S) → (N, D) (the compact polyline encoding); 0
    /// for a sequence with no valid position.
    pub fn forward_max_pool(&self, x: &Tensor, mask: &Tensor, train: bool) -> Result<Tensor> {
        self.encode(x, mask, EncoderOutput::MaxPool, train)
    }

    /// `x`: (N, S, F_in), `mask`: (N, S) → (N, S, D).
    pub fn forward(&self, x: &Tensor, mask: &Tensor, train: bool) -> Result<Tensor> {
        self.encode(x, mask, EncoderOutput::All, train)
    }

    /// The encoding at position `at` only (the compact encoding at t0): `x`:
    /// (N, S, F_in) → (N, D). Equal to `forward(..)` at `at`, with less work.
    pub fn forward_at(&self, x: &Tensor, mask: &Tensor, at: usize, train: bool) -> Result<Tensor> {
        self.encode(x, mask, EncoderOutput::At(at), train)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};

    use super::SequenceEncoder;
    use crate::config::ModelConfig;

    #[test]
    fn forward_at_equals_full_forward_at_that_position() {
        let mut cfg = ModelConfig::tiny();
        cfg.gmlp_depth = 2;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let encoder = SequenceEncoder::new(&cfg, 6, 10, vb).unwrap();
        let x = Tensor::randn(0f32, 1.0, (5, 10, 6), &Device::Cpu).unwrap();
        let mask = Tensor::ones((5, 10), DType::F32, &Device::Cpu).unwrap();
        for train in [false, true] {
            let full = encoder
                .forward(&x, &mask, train)
                .unwrap()
                .narrow(1, 9, 1)
                .unwrap()
                .squeeze(1)
                .unwrap();
            let at = encoder.forward_at(&x, &mask, 9, train).unwrap();
            let diff = crate::compare::max_abs_diff(&full, &at).unwrap();
            assert!(diff < 1e-5, "{diff}");
        }
    }

    /// Max-pooling reads only valid positions (padding may hold anything), gives 0
    /// for a sequence without one, and the fast path lets NaN through (it used
    /// `f32::max`, which hides NaN).
    #[test]
    fn max_pool_reads_only_valid_positions_and_keeps_nan() {
        use crate::cpu::with_reference_path;
        let device = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let encoder = SequenceEncoder::new(&cfg, 9, 10, vb).unwrap();
        for var in varmap.all_vars() {
            var.set(&Tensor::randn(0f32, 0.5, var.dims(), &device).unwrap())
                .unwrap();
        }
        let n = 4;
        let x = Tensor::randn(0f32, 1.0, (n, 10, 9), &device).unwrap();
        let mut mask = vec![vec![1f32; 10]; n];
        mask[1][5..].fill(0.0);
        mask[2].fill(0.0);
        mask[3][0] = 0.0;
        let mask_t = Tensor::new(mask.clone(), &device).unwrap();
        // The same input with garbage at every padded position.
        let mut noisy = x.to_vec3::<f32>().unwrap();
        for (row, m) in noisy.iter_mut().zip(&mask) {
            for (step, valid) in row.iter_mut().zip(m) {
                if *valid == 0.0 {
                    step.iter_mut().for_each(|v| *v = 1e3);
                }
            }
        }
        let noisy = Tensor::new(noisy, &device).unwrap();
        for fast in [true, false] {
            let pool = |input: &Tensor| {
                let run = || encoder.forward_max_pool(input, &mask_t, false).unwrap();
                if fast {
                    run()
                } else {
                    with_reference_path(run)
                }
            };
            let clean = pool(&x);
            let diff = crate::compare::max_abs_diff(&clean, &pool(&noisy)).unwrap();
            assert!(
                diff < 1e-4,
                "fast = {fast}: padding changed the pool by {diff}"
            );
            let empty = clean.get(2).unwrap().abs().unwrap().sum_all().unwrap();
            assert_eq!(empty.to_scalar::<f32>().unwrap(), 0.0, "fast = {fast}");
        }
        let mut poisoned = x.to_vec3::<f32>().unwrap();
        poisoned[0][3][2] = f32::NAN;
        let poisoned = Tensor::new(poisoned, &device).unwrap();
        let out = encoder
            .forward_max_pool(&poisoned, &mask_t, false)
            .unwrap()
            .get(0)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(out.iter().any(|v| v.is_nan()), "NaN was hidden: {out:?}");
    }

    /// The fused CPU kernels (folded one-block encoders, and block-by-block fused
    /// gating for one and two blocks) against the composed reference path, with
    /// random (not near-identity) weights and masks that drop steps.
    #[test]
    fn fused_kernels_equal_the_reference_path() {
        use crate::cpu::{fast_kernel_calls, with_kernels, with_reference_path, Kernels};
        if !crate::cpu::fast_kernels_available() {
            eprintln!("SKIPPED fused_kernels_equal_the_reference_path: this CPU has no FMA, so the fast kernels never run and there is nothing to compare");
            return;
        }
        let device = Device::Cpu;
        for (features, sequence, ffn, depth) in [(6, 50, 16, 1), (9, 10, 24, 1), (6, 12, 16, 2)] {
            let mut cfg = ModelConfig::tiny();
            cfg.gmlp_ffn = ffn;
            cfg.gmlp_depth = depth;
            let varmap = VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
            let encoder = SequenceEncoder::new(&cfg, features, sequence, vb).unwrap();
            for var in varmap.all_vars() {
                let random = Tensor::randn(0f32, 0.5, var.dims(), &device).unwrap();
                var.set(&random).unwrap();
            }
            let n = 37;
            let x = (Tensor::randn(0f32, 1.0, (n, sequence, features), &device).unwrap() * 5.0)
                .unwrap();
            let keep = Tensor::rand(0f32, 1.0, (n, sequence), &device).unwrap();
            let mask = keep.ge(0.3).unwrap().to_dtype(DType::F32).unwrap();
            let run = || {
                (
                    encoder.forward(&x, &mask, false).unwrap(),
                    encoder.forward_at(&x, &mask, sequence - 1, false).unwrap(),
                    encoder.forward_max_pool(&x, &mask, false).unwrap(),
                )
            };
            let reference = with_reference_path(run);
            let unfolded = Kernels {
                fold_input: false,
                ..Kernels::ALL
            };
            for (path, kernels) in [("folded", Kernels::ALL), ("op for op", unfolded)] {
                let before = fast_kernel_calls();
                let fused = with_kernels(kernels, run);
                assert!(fast_kernel_calls() > before, "{path}: no fast kernel ran");
                for (name, a, b) in [
                    ("all positions", &fused.0, &reference.0),
                    ("one position", &fused.1, &reference.1),
                    ("max pool", &fused.2, &reference.2),
                ] {
                    assert_eq!(a.dims(), b.dims(), "{name}");
                    let diff = crate::compare::max_abs_diff(a, b).unwrap();
                    assert!(
                        diff < 1e-4,
                        "{path}, depth {depth}, {name}: S = {sequence}: max |fused - reference| = {diff}"
                    );
                }
            }
        }
    }
}
