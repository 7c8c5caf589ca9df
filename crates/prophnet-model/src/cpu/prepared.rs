//! Weights prepared once for a CPU kernel (packed for the tiled GEMM, folded into the
//! next layer) and kept beside the layer while those weights cannot change.

use std::sync::OnceLock;

use candle_core::{Result, Tensor};

/// What a kernel derives from a layer's weights (e.g. [`super::matmul::PackedB`], a
/// [`super::encoder::FusedEncoder`]), kept for the next call only where the weights
/// are fixed: tensors that candle does not track — loaded weights, not training
/// variables (whose values an optimizer step changes in place) nor results of tracked
/// ops. A model loaded for inference prepares each layer once, on its first forward;
/// a trainable model (and validation during training) prepares per call, as before.
/// Costs the prepared copy's memory (about one more copy of the dense weights).
#[derive(Debug)]
pub struct Prepared<T>(OnceLock<T>);

impl<T> Default for Prepared<T> {
    fn default() -> Self {
        Self(OnceLock::new())
    }
}

/// A clone starts empty: it prepares again from its own (possibly different) weights.
impl<T> Clone for Prepared<T> {
    fn clone(&self) -> Self {
        Self::default()
    }
}

/// Whether none of `weights` can change (see [`Prepared`]).
pub fn fixed(weights: &[&Tensor]) -> bool {
    weights.iter().all(|w| !w.track_op())
}

impl<T> Prepared<T> {
    /// Runs `run` on the value prepared from `weights`: the kept one, else `prepare`'s,
    /// which is kept when the weights are [`fixed`].
    pub fn with<R>(
        &self,
        weights: &[&Tensor],
        prepare: impl FnOnce() -> Result<T>,
        run: impl FnOnce(&T) -> Result<R>,
    ) -> Result<R> {
        if let Some(kept) = self.0.get() {
            return run(kept);
        }
        let value = prepare()?;
        if !fixed(weights) {
            return run(&value);
        }
        // Two threads may prepare at once; both values are the same, one is kept.
        let kept = self.0.get_or_init(|| value);
        run(kept)
    }

    /// Whether a value is kept (tests).
    pub fn is_kept(&self) -> bool {
        self.0.get().is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn only_fixed_weights_are_prepared_once() {
        let fixed_weight = Tensor::ones(3, candle_core::DType::F32, &Device::Cpu).unwrap();
        let prepared = Prepared::<u32>::default();
        let calls = std::cell::Cell::new(0);
        for _ in 0..3 {
            let value = prepared
                .with(
                    &[&fixed_weight],
                    || {
                        calls.set(calls.get() + 1);
                        Ok(7)
                    },
                    |v| Ok(*v),
                )
                .unwrap();
            assert_eq!(value, 7);
        }
        assert_eq!(calls.get(), 1);
        assert!(prepared.is_kept());
        assert!(!prepared.clone().is_kept(), "a clone prepares its own");

        // A training variable changes under the layer: never kept.
        let var = Var::ones(3, candle_core::DType::F32, &Device::Cpu).unwrap();
        let prepared = Prepared::<f32>::default();
        for step in 0..3 {
            let sum = prepared
                .with(
                    &[var.as_tensor(), &fixed_weight],
                    || var.as_tensor().sum_all()?.to_scalar::<f32>(),
                    |v| Ok(*v),
                )
                .unwrap();
            assert_eq!(sum, 3.0 * (step + 1) as f32);
            var.set(&(var.as_tensor() * ((step + 2) as f64 / (step + 1) as f64)).unwrap())
                .unwrap();
        }
        assert!(!prepared.is_kept());
        // Nor a tensor computed from one (tracked).
        assert!(!fixed(&[&(var.as_tensor() * 2.0).unwrap()]));
    }
}
