//! Hot-layer micro-benchmarks (run: `cargo bench -p prophnet-model --bench layers`):
//! the pieces of a gMLP block and an attention layer at the SPEC latency shapes
//! (64 agents × 32 neighbours × 50 steps for G_rela; 161 AcSR tokens), median of
//! repeated runs, so that a change can be compared before and after.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use prophnet_model::attention::AttentionLayer;
use prophnet_model::cpu::with_reference_path;
use prophnet_model::dense::dense;
use prophnet_model::encoder::SequenceEncoder;
use prophnet_model::gmlp::GmlpBlock;
use prophnet_model::norm::layer_norm;
use prophnet_model::ModelConfig;

fn time(name: &str, runs: usize, mut f: impl FnMut() -> candle_core::Result<Tensor>) {
    f().expect("warm-up");
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            f().expect("run");
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    println!("{name:<44} {:>9.2} ms", times[times.len() / 2]);
}

fn main() -> candle_core::Result<()> {
    let device = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let (n, s, d, f) = (64 * 32, 50, 256, 256);
    let x = Tensor::randn(0f32, 1.0, (n, s, d), &device)?;
    let z = Tensor::randn(0f32, 1.0, (n, s, 2 * f), &device)?;
    let mask = Tensor::ones((n, s), DType::F32, &device)?;
    let block = GmlpBlock::new(d, f, s, vb.pp("block"))?;
    let proj = dense(d, 2 * f, vb.pp("proj"))?;
    let norm = layer_norm(d, 1e-5, vb.pp("norm"))?;
    let runs = 5;
    println!("G_rela shapes: ({n}, {s}, {d})");
    time("gMLP block forward (eval, fused gating)", runs, || {
        block.forward(&x, &mask, false)
    });
    time(
        "gMLP block forward_at t0 (eval, fused gating)",
        runs,
        || block.forward_at(&x, &mask, s - 1, false),
    );
    time("gMLP block forward (eval, reference path)", runs, || {
        with_reference_path(|| block.forward(&x, &mask, false))
    });
    time(
        "gMLP block forward_at t0 (eval, reference path)",
        runs,
        || with_reference_path(|| block.forward_at(&x, &mask, s - 1, false)),
    );
    time("channel projection D → 2·D_ffn", runs, || {
        proj.forward_t(&x, false)
    });
    time("GELU on (N, S, 2·D_ffn), candle", runs, || z.gelu());
    time("GELU on (N, S, 2·D_ffn), parallel", runs, || {
        prophnet_model::cpu::gelu::parallel_gelu(&z)
    });
    time("LayerNorm fused (eval)", runs, || norm.forward_t(&x, false));
    time("LayerNorm fused (train)", runs, || norm.forward_t(&x, true));
    time("transpose(1, 2).contiguous()", runs, || {
        x.transpose(1, 2)?.contiguous()
    });
    time("narrow half of z + contiguous", runs, || {
        z.narrow(2, f, f)?.contiguous()
    });
    let tokens = 1 + 32 + 128;
    let scene = Tensor::randn(0f32, 1.0, (64, tokens, d), &device)?;
    let scene_mask = Tensor::ones((64, tokens), DType::F32, &device)?;
    let layer = AttentionLayer::new(d, 4, 512, 0.0, false, vb.pp("attention"))?;
    println!("AcSR shapes: (64, {tokens}, {d})");
    time("self-attention layer (eval, fast kernels)", runs, || {
        layer.forward(&scene, None, Some(&scene_mask), false)
    });
    with_reference_path(|| {
        time("self-attention layer (eval, reference)", runs, || {
            layer.forward(&scene, None, Some(&scene_mask), false)
        })
    });
    time("self-attention layer (train path)", runs, || {
        layer.forward(&scene, None, Some(&scene_mask), true)
    });

    // Whole encoders at the SPEC shapes, fused kernels against the reference path.
    let cfg = ModelConfig::paper();
    let neighbours = Tensor::randn(0f32, 10.0, (64 * 32, 50, 6), &device)?;
    let neighbour_mask = Tensor::ones((64 * 32, 50), DType::F32, &device)?;
    let polylines = Tensor::randn(0f32, 10.0, (64 * 128, 10, 9), &device)?;
    let segment_mask = Tensor::ones((64 * 128, 10), DType::F32, &device)?;
    let relation = SequenceEncoder::new(&cfg, 6, 50, vb.pp("relation"))?;
    let road = SequenceEncoder::new(&cfg, 9, 10, vb.pp("road"))?;
    let encoders = |path: &str| {
        time(
            &format!("G_rela forward_at t0 (2048 × 50, {path})"),
            runs,
            || relation.forward_at(&neighbours, &neighbour_mask, 49, false),
        );
        time(
            &format!("G_road max-pooled (8192 × 10, {path})"),
            runs,
            || road.forward_max_pool(&polylines, &segment_mask, false),
        );
    };
    encoders("fast kernels");
    with_reference_path(|| encoders("reference"));
    Ok(())
}
