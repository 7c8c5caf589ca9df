//! `cargo xtask`: the project's pipelines.
//! - `cargo xtask train`: synthetic data (if absent) → train the small preset for a
//!   bounded time → evaluate ProphNet and the constant-velocity baseline on val →
//!   `metrics.json`, a table, and `curves.svg` (loss and validation curves).
//! - `cargo xtask ci`: fmt check, clippy with warnings as errors, tests.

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
    /// Train and evaluate (defaults: synthetic data, small preset, ~13 min on 2 cores).
    Train {
        /// Dataset root with train/ and val/: AV2 scenes or AV1 CSVs (default: AV2
        /// scenes generated under data/synthetic-v2). On AV1 the baselines are constant
        /// velocity and nearest neighbour, and --update-default-model writes
        /// fixtures/model-av1.
        #[arg(long)]
        data: Option<PathBuf>,
        /// Training config JSON (passed to `prophnet-cli train --train-config`).
        #[arg(long)]
        train_config: Option<PathBuf>,
        #[arg(long, default_value = "small")]
        preset: String,
        /// Model config JSON.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 3)]
        epochs: usize,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long, default_value = "runs/default")]
        out: PathBuf,
        #[arg(long)]
        resume: bool,
        /// Training time budget in seconds (0 = no limit).
        #[arg(long, default_value_t = 840.0)]
        max_seconds: f64,
        #[arg(long, default_value_t = 32)]
        batch_size: usize,
        /// Synthetic scenes (train, val) when generating.
        #[arg(long, default_value_t = 8000)]
        train_scenes: usize,
        #[arg(long, default_value_t = 200)]
        val_scenes: usize,
        /// Copy the best checkpoint into fixtures/model (the default model of `predict`).
        #[arg(long)]
        update_default_model: bool,
    },
    /// fmt --check, clippy -D warnings, tests.
    Ci,
}

fn root() -> PathBuf {
    // `cargo xtask` (cargo run) sets CARGO_MANIFEST_DIR when the task runs; the
    // compile-time value may name another clone that shared the target folder.
    let manifest_dir = std::env::var("CARGO_MANIFEST_DIR")
        .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
    Path::new(&manifest_dir)
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn run(mut command: Command) -> Result<()> {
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

fn cli() -> Command {
    let mut c = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    c.args(["run", "--quiet", "-p", "prophnet-cli", "--"]);
    c
}

fn cli_json(args: &[&str]) -> Result<Value> {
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

fn read_jsonl(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Loss (per step, smoothed) and validation minFDE_6 / brier-minFDE_6 per epoch.
fn curves_svg(train_log: &[Value], val_log: &[Value]) -> String {
    let (w, h, pad) = (900.0, 420.0, 50.0);
    let mut svg = format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{}" font-family="sans-serif"><rect width="100%" height="100%" fill="#fff"/>"##,
        2.0 * h
    );
    let panel = |svg: &mut String, top: f64, title: &str, series: &[(&str, Vec<(f64, f64)>)]| {
        let xs: Vec<f64> = series
            .iter()
            .flat_map(|(_, s)| s.iter().map(|p| p.0))
            .collect();
        let ys: Vec<f64> = series
            .iter()
            .flat_map(|(_, s)| s.iter().map(|p| p.1))
            .filter(|v| v.is_finite())
            .collect();
        if xs.is_empty() || ys.is_empty() {
            return;
        }
        let (x0, x1) = (
            xs.iter().cloned().fold(f64::INFINITY, f64::min),
            xs.iter()
                .cloned()
                .fold(f64::NEG_INFINITY, f64::max)
                .max(1.0),
        );
        let (y0, y1) = (
            ys.iter().cloned().fold(f64::INFINITY, f64::min),
            ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        );
        let (y0, y1) = if (y1 - y0).abs() < 1e-9 {
            (y0 - 1.0, y1 + 1.0)
        } else {
            (y0, y1)
        };
        let px = |x: f64| pad + (x - x0) / (x1 - x0).max(1e-9) * (w - 2.0 * pad);
        let py = |y: f64| top + h - pad - (y - y0) / (y1 - y0) * (h - 2.0 * pad);
        svg.push_str(&format!(r##"<text x="{pad}" y="{}" font-size="15">{title}</text><rect x="{pad}" y="{}" width="{}" height="{}" fill="none" stroke="#999"/>"##, top + 25.0, top + pad, w - 2.0 * pad, h - 2.0 * pad));
        svg.push_str(&format!(r##"<text x="5" y="{:.0}" font-size="11">{y1:.2}</text><text x="5" y="{:.0}" font-size="11">{y0:.2}</text><text x="{:.0}" y="{:.0}" font-size="11">{x1:.0}</text>"##, py(y1) + 4.0, py(y0), px(x1) - 20.0, top + h - pad + 15.0));
        let colors = ["#2e86de", "#e74c3c", "#27ae60", "#8e44ad"];
        for (i, (name, points)) in series.iter().enumerate() {
            let d: String = points
                .iter()
                .enumerate()
                .map(|(j, p)| {
                    format!(
                        "{}{:.1},{:.1} ",
                        if j == 0 { "M" } else { "L" },
                        px(p.0),
                        py(p.1)
                    )
                })
                .collect();
            svg.push_str(&format!(r#"<path d="{d}" fill="none" stroke="{}" stroke-width="1.6"/><text x="{}" y="{}" font-size="12" fill="{}">{name}</text>"#, colors[i % 4], w - 260.0, top + 25.0 + 15.0 * i as f64, colors[i % 4]));
        }
    };
    let smooth = |key: &str| -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        let mut ema: Option<f64> = None;
        for v in train_log {
            if let (Some(s), Some(l)) = (v["step"].as_f64(), v[key].as_f64()) {
                ema = Some(ema.map_or(l, |e| 0.95 * e + 0.05 * l));
                out.push((s, ema.unwrap_or(l)));
            }
        }
        out
    };
    panel(
        &mut svg,
        0.0,
        "training loss (EMA 0.95) vs step",
        &[
            ("total", smooth("loss")),
            ("regression (NLL)", smooth("regression")),
            ("classification", smooth("classification")),
            ("endpoint", smooth("endpoint")),
        ],
    );
    let val = |key: &str| -> Vec<(f64, f64)> {
        val_log
            .iter()
            .filter_map(|v| Some((v["step"].as_f64()?, v[key].as_f64()?)))
            .collect()
    };
    panel(
        &mut svg,
        h,
        "validation vs step",
        &[
            ("minFDE_6", val("minFDE_6")),
            ("brier_minFDE_6", val("brier_minFDE_6")),
            ("minADE_6", val("minADE_6")),
            ("MR_6", val("MR_6")),
        ],
    );
    svg.push_str("</svg>");
    svg
}

fn train_task(args: Task) -> Result<()> {
    let Task::Train {
        data,
        train_config,
        preset,
        config,
        epochs,
        lr,
        device,
        out,
        resume,
        max_seconds,
        batch_size,
        train_scenes,
        val_scenes,
        update_default_model,
    } = args
    else {
        unreachable!()
    };
    let started = std::time::Instant::now();
    // Build first, with cargo's own progress on screen: a first build compiles
    // candle, polars and arrow (about 15 minutes on 2 cores) and must not look hung.
    println!("[1/4] building prophnet-cli (a first build takes about 15 minutes on 2 cores; later ones seconds) ...");
    let mut build = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    build.args(["build", "-p", "prophnet-cli"]);
    run(build)?;
    let data = match data {
        Some(d) => d,
        None => {
            // The generator's world version is in the folder name: a folder written
            // by an older generator (data/synthetic) is left as it is, not reused.
            let d = root().join("data/synthetic-v2");
            if !d.join("train").is_dir() || !d.join("val").is_dir() {
                println!(
                    "[2/4] generating the synthetic dataset ({train_scenes} train + {val_scenes} val scenes) under {} ...",
                    d.display()
                );
                let mut c = cli();
                c.args(["synth", "--out"]).arg(&d).args([
                    "--scenes",
                    &train_scenes.to_string(),
                    "--seed",
                    "0",
                    "--split-val",
                    &val_scenes.to_string(),
                ]);
                run(c)?;
            }
            println!("[2/4] data: {}", d.display());
            d
        }
    };
    let out = if out.is_absolute() {
        out
    } else {
        root().join(out)
    };
    let mut c = cli();
    c.args(["train", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .args([
            "--epochs",
            &epochs.to_string(),
            "--device",
            &device,
            "--batch-size",
            &batch_size.to_string(),
            "--lr",
            &lr.to_string(),
            "--schedule",
            "cosine",
        ]);
    match &config {
        Some(cfg) => c.arg("--config").arg(cfg),
        None => c.args(["--preset", &preset]),
    };
    if let Some(train_config) = &train_config {
        c.arg("--train-config").arg(train_config);
    }
    let av1 = is_av1_root(&data);
    if max_seconds > 0.0 {
        c.args(["--max-seconds", &max_seconds.to_string()]);
    }
    if resume || out.join("trainer_state.json").is_file() {
        c.arg("--resume");
    }
    println!(
        "[3/4] training the {} preset for up to {max_seconds:.0} s into {} (featurizes into the sample cache first; progress bar with ETA; stop with Ctrl-C and resume with --resume) ...",
        config.as_ref().map_or(preset.clone(), |c| c.display().to_string()),
        out.display()
    );
    run(c)?;
    let baselines: [(&str, &str); 2] = if av1 {
        [
            ("constant_velocity", "constant-velocity"),
            ("nearest_neighbor", "nearest-neighbor"),
        ]
    } else {
        [
            ("constant_velocity", "constant-velocity"),
            ("lane_following", "lane-following"),
        ]
    };
    println!(
        "[4/4] evaluating ProphNet, {} and {} on {} ...",
        baselines[0].1,
        baselines[1].1,
        data.join("val").display()
    );
    let checkpoint = if out.join("best/model.safetensors").is_file() {
        out.join("best")
    } else {
        out.clone()
    };
    let val = data.join("val");
    let mut metrics = serde_json::Map::new();
    for (name, model) in std::iter::once(("prophnet", "prophnet")).chain(baselines) {
        let submission = out.join(format!("val_{name}.parquet"));
        let mut c = cli();
        c.args(["predict"])
            .arg(&val)
            .args(["--model", model, "--quiet", "--device", &device])
            .arg("--out")
            .arg(&submission)
            .arg("--checkpoint")
            .arg(&checkpoint)
            .arg("--train-data")
            .arg(data.join("train"));
        run(c)?;
        let value = cli_json(&[
            "evaluate",
            "--data",
            &val.to_string_lossy(),
            "--submission",
            &submission.to_string_lossy(),
            "--json",
        ])?;
        metrics.insert(name.to_string(), value);
    }
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&Value::Object(metrics.clone()))?,
    )?;
    let svg = curves_svg(
        &read_jsonl(&out.join("train_log.jsonl")),
        &read_jsonl(&out.join("val_log.jsonl")),
    );
    std::fs::write(out.join("curves.svg"), svg)?;
    println!(
        "\nvalidation ({} focal tracks of {})",
        metrics["prophnet"]["count"],
        val.display()
    );
    println!(
        "{:<18} {:>9} {:>9} {:>7} {:>13} {:>9} {:>9} {:>7} {:>13}",
        "model",
        "minADE_1",
        "minFDE_1",
        "MR_1",
        "brier-minFDE_1",
        "minADE_6",
        "minFDE_6",
        "MR_6",
        "brier-minFDE_6"
    );
    for name in std::iter::once("prophnet").chain(baselines.iter().map(|b| b.0)) {
        let m = &metrics[name];
        let f = |k: &str| m[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{name:<18} {:>9.3} {:>9.3} {:>7.3} {:>13.3} {:>9.3} {:>9.3} {:>7.3} {:>13.3}",
            f("minADE_1"),
            f("minFDE_1"),
            f("MR_1"),
            f("brier_minFDE_1"),
            f("minADE_6"),
            f("minFDE_6"),
            f("MR_6"),
            f("brier_minFDE_6")
        );
    }
    println!(
        "report: {}/metrics.json, {}/curves.svg ({:.0}s wall)",
        out.display(),
        out.display(),
        started.elapsed().as_secs_f64()
    );
    if update_default_model {
        let target = root().join(if av1 {
            "fixtures/model-av1"
        } else {
            "fixtures/model"
        });
        if target.join("ensemble.json").is_file() {
            bail!(
                "{} is an ensemble (ensemble.json + members/): add this run as a member by hand (copy {}/config.json and model.safetensors into {}/members/NAME/, then rerun `prophnet-cli coverage`), or remove the folder to ship this single model",
                target.display(),
                checkpoint.display(),
                target.display()
            );
        }
        std::fs::create_dir_all(&target)?;
        for file in ["config.json", "model.safetensors"] {
            std::fs::copy(checkpoint.join(file), target.join(file))
                .with_context(|| format!("cannot copy {file}"))?;
        }
        for file in ["metrics.json", "curves.svg"] {
            std::fs::copy(out.join(file), target.join(file))
                .with_context(|| format!("cannot copy {file}"))?;
        }
        let mut c = cli();
        c.arg("coverage")
            .arg("--data")
            .arg(data.join("train"))
            .arg("--model")
            .arg(&target)
            .args([
                "--source",
                if av1 {
                    "real Argoverse 1 training sequences"
                } else {
                    "synthetic AV2-format scenes"
                },
            ]);
        run(c)?;
        println!("updated the default model in {}", target.display());
    }
    Ok(())
}

/// Whether a dataset root holds AV1 sequences (`train/<n>.csv`).
fn is_av1_root(data: &Path) -> bool {
    std::fs::read_dir(data.join("train")).is_ok_and(|entries| {
        entries
            .filter_map(|e| e.ok())
            .any(|e| e.path().extension().is_some_and(|x| x == "csv"))
    })
}

fn main() -> Result<()> {
    match Cli::parse().command {
        task @ Task::Train { .. } => train_task(task),
        Task::Ci => {
            let cargo = || Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
            let mut fmt = cargo();
            fmt.args(["fmt", "--all", "--check"]);
            run(fmt)?;
            let mut clippy = cargo();
            clippy.args([
                "clippy",
                "--workspace",
                "--all-targets",
                "--",
                "-D",
                "warnings",
            ]);
            run(clippy)?;
            let mut test = cargo();
            test.args(["test", "--workspace"]);
            run(test)
        }
    }
}
