//! `cargo xtask`: the project's pipelines.
//! - `cargo xtask train`: synthetic data (if absent) → train the small preset for a
//!   bounded time → evaluate ProphNet and the baselines on val → `metrics.json`, a
//!   table, and `curves.svg` (loss and validation curves) ([`train`]).
//! - `cargo xtask vendor --check`: rebuilds `vendor/candle-core` from the registry's
//!   candle-core 0.11.1 (downloaded, checksum-verified) plus `vendor/patches/*.patch`
//!   and fails on any difference ([`vendor`]); `--grad-tests` runs candle's own
//!   gradient tests against the patched copy.
//! - `cargo xtask ci`: what `.ci/run` runs before the Python step ([`ci`]).

mod ci;
mod curves;
mod train;
mod vendor;

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use serde_json::Value;

#[derive(Parser)]
#[command(name = "xtask")]
struct Cli {
    #[command(subcommand)]
    command: Task,
}

#[derive(Subcommand)]
enum Task {
    /// Train and evaluate (defaults: synthetic data, small preset, ~15 min on 2 cores).
    Train(train::TrainArgs),
    /// Check (or rebuild) vendor/candle-core against the registry's candle-core plus
    /// vendor/patches.
    Vendor(vendor::VendorArgs),
    /// fmt --check, clippy -D warnings, the vendor check, candle's grad tests on the
    /// patched copy, the workspace tests.
    Ci,
}

/// The workspace root.
pub fn root() -> PathBuf {
    // `cargo xtask` (cargo run) sets CARGO_MANIFEST_DIR when the task runs; the
    // compile-time value may name another clone that shared the target folder.
    let manifest_dir = std::env::var("CARGO_MANIFEST_DIR")
        .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
    Path::new(&manifest_dir)
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// Runs a command in the workspace root; fails when it fails.
pub fn run(mut command: Command) -> Result<()> {
    let shown = format!("{command:?}");
    let status = command
        .current_dir(root())
        .status()
        .with_context(|| format!("cannot start {shown}"))?;
    if !status.success() {
        bail!("{shown} failed with {status}");
    }
    Ok(())
}

/// `cargo …` (the cargo that runs this task).
pub fn cargo() -> Command {
    Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
}

/// `cargo run -p prophnet-cli -- …`.
pub fn cli() -> Command {
    let mut c = cargo();
    c.args(["run", "--quiet", "-p", "prophnet-cli", "--"]);
    c
}

/// Runs `prophnet-cli ARGS` and parses the last JSON line it prints.
pub fn cli_json(args: &[&str]) -> Result<Value> {
    let mut c = cli();
    c.args(args).current_dir(root());
    let out = c.output().context("cannot run prophnet-cli")?;
    if !out.status.success() {
        bail!(
            "prophnet-cli {} failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .context("no JSON in the output")?;
    Ok(serde_json::from_str(line)?)
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Task::Train(args) => train::train(args),
        Task::Vendor(args) => vendor::vendor(args),
        Task::Ci => ci::ci(),
    }
}
