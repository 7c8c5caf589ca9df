//! `prophnet-cli`: synthetic data, scene inspection, prediction, evaluation,
//! pictures, training and benchmarks for ProphNet-rs.

mod behaviour;
mod bench;
mod compare;
mod coverage;
mod evaluate;
mod export;
mod input;
mod inspect;
mod memory;
mod picture;
mod plot;
mod predict;
mod progress;
mod reverse;
mod svg;
mod synth;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// mimalloc keeps freed pages for reuse: a training step allocates and frees hundreds
/// of tensors of 100 kB–10 MB, which glibc's malloc hands back to the OS and
/// page-faults in again (≈ 7 % of a small-preset step; docs/dependencies.md). It still
/// purges what has been free for 1 s; `MIMALLOC_PURGE_DELAY=10000` in the environment
/// (read before `main`) makes paper-preset training steps ≈ 4 % faster for ≈ 9 MB more
/// peak memory (docs/benchmarks.md, round 5 of #30), so it is left to the user.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "prophnet-cli",
    version,
    about = "ProphNet motion forecasting on Argoverse 2 data"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write synthetic scenarios in the AV2 on-disk format.
    Synth(synth::SynthArgs),
    /// Summarise a scenario (or show its featurized sample with --features).
    Inspect(inspect::InspectArgs),
    /// Forecast the focal (or every scored) agent of scenes; write submissions and pictures.
    Predict(predict::PredictArgs),
    /// Score a submission file against the ground truth in a folder of scenarios.
    Evaluate(evaluate::EvaluateArgs),
    /// Draw a submission file over its scenes, one SVG per scenario.
    Plot(plot::PlotArgs),
    /// Train ProphNet on an AV2 root with train/ and val/ splits.
    Train(train::TrainArgs),
    /// Measure latency, featurization or training throughput.
    Bench(bench::BenchArgs),
    /// Summarise a model's training targets into training_coverage.json (read by predict).
    Coverage(coverage::CoverageArgs),
    /// Write time-reversed copies of AV1 training sequences (map-free augmentation).
    ReverseAv1(reverse::ReverseArgs),
    /// Measure how the road users of a folder of scenes move (real or synthetic).
    Behaviour(behaviour::BehaviourArgs),
    /// Models and baselines side by side on real scenes: every scored track with a
    /// full future, bootstrap intervals.
    Compare(compare::CompareArgs),
    /// Export a trained model to ONNX (standard operators; NMS is post-processing).
    Export(export::ExportArgs),
}

/// A reader that stopped listening (`prophnet-cli inspect … | head -1`) is not an
/// error: `println!` panics on the closed pipe, and this hook ends the program
/// quietly with success instead (as other command-line tools do), before any panic
/// message; every other panic goes to the default hook.
fn exit_quietly_on_broken_pipe() {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let message = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or_default();
        if message.starts_with("failed printing to stdout") && message.contains("Broken pipe") {
            std::process::exit(0);
        }
        default_hook(info);
    }));
}

fn main() -> ExitCode {
    exit_quietly_on_broken_pipe();
    let cli = Cli::parse();
    // Deep stacks for the parquet reader/writer on rayon workers; thread count from
    // `bench --threads` (candle's CPU kernels read RAYON_NUM_THREADS too).
    let threads = match &cli.command {
        Command::Bench(args) => args.threads,
        _ => None,
    };
    if let Some(n) = threads {
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    if std::env::var_os("POLARS_MAX_THREADS").is_none() {
        std::env::set_var("POLARS_MAX_THREADS", "1");
    }
    // candle runs its own element-wise ops (broadcast binary ops, strided copies) on a
    // barrier pool of CANDLE_NUM_THREADS − 1 workers that spin for a while after each
    // op, beside rayon's pool that runs our kernels and gemm: they compete for the
    // same cores. With those ops on the calling thread alone, training and inference
    // were faster at every measured shape (docs/benchmarks.md, round 5 of #30).
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    let mut pool = rayon::ThreadPoolBuilder::new().stack_size(64 << 20);
    if let Some(n) = threads {
        pool = pool.num_threads(n);
    }
    let _ = pool.build_global();
    let result = match cli.command {
        Command::Synth(args) => synth::synth(args),
        Command::Inspect(args) => inspect::inspect(args),
        Command::Predict(args) => predict::predict(args),
        Command::Evaluate(args) => evaluate::evaluate(args),
        Command::Plot(args) => plot::plot(args),
        Command::Train(args) => train::train(args),
        Command::Bench(args) => bench::bench(args),
        Command::Coverage(args) => coverage::coverage(args),
        Command::ReverseAv1(args) => reverse::reverse_av1(args),
        Command::Behaviour(args) => behaviour::behaviour(args),
        Command::Compare(args) => compare::compare(args),
        Command::Export(args) => export::export(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

/// Fails early when an output file's folder does not exist.
pub fn check_output_path(path: &std::path::Path) -> anyhow::Result<()> {
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("."));
    if !parent.is_dir() {
        anyhow::bail!(
            "{}: the output folder {} does not exist",
            path.display(),
            parent.display()
        );
    }
    Ok(())
}

/// Writes a text file atomically (temp file + rename).
pub fn write_text_atomic(path: &std::path::Path, text: &str) -> anyhow::Result<()> {
    use anyhow::Context;
    prophnet_data::atomic::write_atomic(path, text.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}
