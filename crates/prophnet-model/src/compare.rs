//! Numerical comparison of tensors, for checking a faster code path against the
//! reference one (tests, benchmarks).

use candle_core::{DType, Result, Tensor};

/// The largest absolute element-wise difference of two tensors of one shape (f32).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    let a = a.to_dtype(DType::F32)?;
    let b = b.to_dtype(DType::F32)?;
    (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
}

/// The largest |element| of a tensor (f32): the scale a difference is measured against.
pub fn max_abs(t: &Tensor) -> Result<f32> {
    t.to_dtype(DType::F32)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()
}
