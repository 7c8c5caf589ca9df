//! Seeded parameter initialisation that each layer applies to itself in its
//! `new(cfg, vb)`: the layer says how a fresh parameter starts ([`ParamInit`]), and
//! the values come from a generator seeded by the model's `init_seed` and the
//! parameter's full path (candle's CPU generator cannot be seeded), so one seed
//! gives one model on every run and platform. A parameter the var builder already
//! holds (a checkpoint, a var map that has it) is returned untouched.
//!
//! The seed is set for the scope of a model's construction with [`with_init_seed`]
//! (what `ProphNet::new` does), like `cpu::with_kernels`.

use std::cell::Cell;

use candle_core::{Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

thread_local! {
    static INIT_SEED: Cell<u64> = const { Cell::new(0) };
}

/// Runs `build` with `seed` as the initialisation seed of the layers it creates.
pub fn with_init_seed<R>(seed: u64, build: impl FnOnce() -> R) -> R {
    struct Restore(u64);
    impl Drop for Restore {
        fn drop(&mut self) {
            INIT_SEED.with(|s| s.set(self.0));
        }
    }
    let _restore = Restore(INIT_SEED.with(|s| s.replace(seed)));
    build()
}

/// How a fresh parameter starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamInit {
    Const(f64),
    /// N(0, std²).
    Normal {
        std: f64,
    },
    /// U(−bound, bound).
    Uniform {
        bound: f64,
    },
    /// Orthonormal rows (as many as fit; blocks of `cols` rows beyond that), seeded
    /// by the init seed alone.
    OrthogonalRows,
}

/// The parameter `name` of `shape` under `vb`, initialised by `init` when fresh.
pub fn param(
    vb: &VarBuilder,
    shape: impl Into<Shape>,
    name: &str,
    init: ParamInit,
) -> Result<Tensor> {
    let shape: Shape = shape.into();
    let fresh = !vb.contains_tensor(name);
    if let ParamInit::Const(value) = init {
        return vb.get_with_hints(shape, name, Init::Const(value));
    }
    let tensor = vb.get_with_hints(shape.clone(), name, Init::Const(0.0))?;
    if fresh {
        let path = match vb.prefix() {
            prefix if prefix.is_empty() => name.to_string(),
            prefix => format!("{prefix}.{name}"),
        };
        let seed = INIT_SEED.with(Cell::get);
        let values = values(&shape, init, seed, &path);
        let values = Tensor::from_vec(values, shape, tensor.device())?.to_dtype(tensor.dtype())?;
        // Writes into the new variable itself (its storage), before any use.
        tensor.slice_set(&values, 0, 0)?;
    }
    Ok(tensor)
}

fn values(shape: &Shape, init: ParamInit, seed: u64, path: &str) -> Vec<f32> {
    let count = shape.elem_count();
    let mut rng = StdRng::seed_from_u64(seed ^ prophnet_data::config::fnv1a(path.as_bytes()));
    match init {
        ParamInit::Const(value) => vec![value as f32; count],
        ParamInit::Normal { std } => (0..count)
            .map(|_| (rng.sample::<f64, _>(StandardNormal) * std) as f32)
            .collect(),
        ParamInit::Uniform { bound } => (0..count)
            .map(|_| rng.random_range(-bound..=bound) as f32)
            .collect(),
        ParamInit::OrthogonalRows => {
            let dims = shape.dims();
            let (rows, cols) = (dims[0], count / dims[0].max(1));
            orthogonal_rows(rows, cols, seed)
        }
    }
}

/// A linear layer's weight (out, in) ~ N(0, 1/in) and bias (out) ~ U(±1/√in).
pub fn linear(
    in_dim: usize,
    out_dim: usize,
    bias: bool,
    vb: VarBuilder,
) -> Result<candle_nn::Linear> {
    let scale = 1.0 / (in_dim.max(1) as f64).sqrt();
    let weight = param(
        &vb,
        (out_dim, in_dim),
        "weight",
        ParamInit::Normal { std: scale },
    )?;
    let bias = if bias {
        Some(param(
            &vb,
            out_dim,
            "bias",
            ParamInit::Uniform { bound: scale },
        )?)
    } else {
        None
    };
    Ok(candle_nn::Linear::new(weight, bias))
}

/// An embedding table (n, d) ~ N(0, 1) (key `weight`, as `candle_nn::embedding`).
pub fn embedding(n: usize, d: usize, vb: VarBuilder) -> Result<candle_nn::Embedding> {
    let table = param(&vb, (n, d), "weight", ParamInit::Normal { std: 1.0 })?;
    Ok(candle_nn::Embedding::new(table, d))
}

/// K × D matrix with orthonormal rows (Gram–Schmidt on Gaussian rows); for K > D
/// the rows are orthonormal in blocks of D.
pub fn orthogonal_rows(rows: usize, cols: usize, seed: u64) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut basis: Vec<Vec<f64>> = Vec::with_capacity(rows);
    let mut out = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        let block_start = (r / cols) * cols;
        let mut v: Vec<f64> = (0..cols)
            .map(|_| rng.sample::<f64, _>(StandardNormal))
            .collect();
        for _pass in 0..2 {
            for b in &basis[block_start.min(basis.len())..] {
                let dot: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
                v.iter_mut().zip(b).for_each(|(x, y)| *x -= dot * y);
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= norm);
        out.extend(v.iter().map(|x| *x as f32));
        basis.push(v);
    }
    out
}
