//! CPU kernels. [`training`]: fused ops with fused backward passes for training.
//! (The inference kernels live in [`crate::fused`], [`crate::fused_attention`] and
//! [`crate::matmul`].)

pub mod training;
