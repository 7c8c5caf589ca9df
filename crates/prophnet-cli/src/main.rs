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
/// page-faults in again (≈ 7 % of a small-preset step; docs/dependencies.md).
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

/// mimalloc's purge delay, in ms, unless the caller set `MIMALLOC_PURGE_DELAY`.
///
/// mimalloc hands the free pages of an arena back to the OS (`MADV_DONTNEED`) when
/// the delay expires, counted from the first free after the last purge, so with its
/// default of 1 s whatever a training step had just freed is purged every few steps
/// and page-faulted (and zeroed by the kernel) in again: 39,000 page faults in 20
/// paper-8 steps, clear_page 8 % of the profile. 10 s purges once per ~30 steps
/// (docs/benchmarks.md, "The allocator's purge delay").
const PURGE_DELAY_MS: &str = "10000";

/// mimalloc reads its options from the environment once, before `main`, and setting
/// one at run time needs its C API (`unsafe`, which the workspace forbids), so the
/// program runs itself again with the variable set: `exec` keeps the process id,
/// the arguments (argv[0] included) and the standard streams. Where that fails the
/// program carries on with mimalloc's default.
#[cfg(unix)]
fn run_with_purge_delay() {
    use std::os::unix::process::CommandExt;
    const VAR: &str = "MIMALLOC_PURGE_DELAY";
    if std::env::var_os(VAR).is_some() {
        return;
    }
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let mut args = std::env::args_os();
    let mut command = std::process::Command::new(exe);
    if let Some(arg0) = args.next() {
        command.arg0(arg0);
    }
    // `exec` returns only when it failed.
    let _failed = command.args(args).env(VAR, PURGE_DELAY_MS).exec();
}

#[cfg(not(unix))]
fn run_with_purge_delay() {}

fn main() -> ExitCode {
    run_with_purge_delay();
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
