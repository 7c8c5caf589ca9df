//! `cargo xtask train`, the main job: build, generate the synthetic dataset if absent,
//! train, evaluate ProphNet and two baselines on val, write `metrics.json` and
//! `curves.svg`, and optionally make the result the default model.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::Value;

use crate::{cargo, cli, cli_json, root, run};

/// Written beside a default model this job made; `--update-default-model` replaces
/// only a model that has it (a model trained otherwise — on real roads, an
/// ensemble — is never overwritten by the main job).
pub const PROVENANCE_FILE: &str = "provenance.json";
/// What the provenance file says of a model the main job made.
pub const MADE_BY_MAIN_JOB: &str = "cargo xtask train";

#[derive(clap::Args)]
pub struct TrainArgs {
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
    /// Copy the best checkpoint into fixtures/model (the default model of `predict`);
    /// refused when the model there was not made by this job.
    #[arg(long)]
    update_default_model: bool,
}

/// The baselines evaluated beside ProphNet: (metrics key, `--model` name).
type Baselines = [(&'static str, &'static str); 2];

pub fn train(args: TrainArgs) -> Result<()> {
    let started = std::time::Instant::now();
    // Build first, with cargo's own progress on screen: a first build compiles
    // candle, polars and arrow (about 15 minutes on 2 cores) and must not look hung.
    println!("[1/4] building prophnet-cli (a first build takes about 15 minutes on 2 cores; later ones seconds) ...");
    let mut build = cargo();
    build.args(["build", "-p", "prophnet-cli"]);
    run(build)?;
    let data = ensure_data(&args)?;
    let out = if args.out.is_absolute() {
        args.out.clone()
    } else {
        root().join(&args.out)
    };
    let av1 = is_av1_root(&data);
    if args.update_default_model {
        // Refused before hours of training, not after.
        check_default_model_replaceable(&default_model_folder(av1))?;
    }
    train_model(&args, &data, &out)?;
    let baselines: Baselines = if av1 {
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
    let checkpoint = if out.join("best/model.safetensors").is_file() {
        out.join("best")
    } else {
        out.clone()
    };
    let metrics = evaluate(&args, &data, &out, &checkpoint, &baselines)?;
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&Value::Object(metrics.clone()))?,
    )?;
    let svg = crate::curves::curves_svg(
        &read_jsonl(&out.join("train_log.jsonl")),
        &read_jsonl(&out.join("val_log.jsonl")),
    );
    std::fs::write(out.join("curves.svg"), svg)?;
    print_table(&metrics, &baselines, &data.join("val"));
    println!(
        "report: {}/metrics.json, {}/curves.svg ({:.0}s wall)",
        out.display(),
        out.display(),
        started.elapsed().as_secs_f64()
    );
    if args.update_default_model {
        update_default_model(&data, &out, &checkpoint, av1)?;
    }
    Ok(())
}

/// The dataset root: `--data`, or the synthetic dataset (generated when absent).
fn ensure_data(args: &TrainArgs) -> Result<PathBuf> {
    if let Some(data) = &args.data {
        return Ok(data.clone());
    }
    // The generator's world version is in the folder name: a folder written by an
    // older generator (data/synthetic) is left as it is, not reused.
    let data = root().join("data/synthetic-v2");
    if !data.join("train").is_dir() || !data.join("val").is_dir() {
        println!(
            "[2/4] generating the synthetic dataset ({} train + {} val scenes) under {} ...",
            args.train_scenes,
            args.val_scenes,
            data.display()
        );
        let mut c = cli();
        c.args(["synth", "--out"]).arg(&data).args([
            "--scenes",
            &args.train_scenes.to_string(),
            "--seed",
            "0",
            "--split-val",
            &args.val_scenes.to_string(),
        ]);
        run(c)?;
    }
    println!("[2/4] data: {}", data.display());
    Ok(data)
}

/// `prophnet-cli train` with the job's settings (resuming a run folder that holds one).
fn train_model(args: &TrainArgs, data: &Path, out: &Path) -> Result<()> {
    let TrainArgs {
        train_config,
        preset,
        config,
        epochs,
        lr,
        device,
        resume,
        max_seconds,
        batch_size,
        ..
    } = args;
    let (epochs, lr, max_seconds, batch_size, resume) =
        (*epochs, *lr, *max_seconds, *batch_size, *resume);
    let mut c = cli();
    c.args(["train", "--data"])
        .arg(data)
        .arg("--out")
        .arg(out)
        .args([
            "--epochs",
            &epochs.to_string(),
            "--device",
            device,
            "--batch-size",
            &batch_size.to_string(),
            "--lr",
            &lr.to_string(),
            "--schedule",
            "cosine",
        ]);
    match &config {
        Some(cfg) => c.arg("--config").arg(cfg),
        None => c.args(["--preset", preset.as_str()]),
    };
    if let Some(train_config) = &train_config {
        c.arg("--train-config").arg(train_config);
    }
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
    run(c)
}

/// Submissions of ProphNet (`checkpoint`) and the baselines on val, scored.
fn evaluate(
    args: &TrainArgs,
    data: &Path,
    out: &Path,
    checkpoint: &Path,
    baselines: &Baselines,
) -> Result<serde_json::Map<String, Value>> {
    println!(
        "[4/4] evaluating ProphNet, {} and {} on {} ...",
        baselines[0].1,
        baselines[1].1,
        data.join("val").display()
    );
    let val = data.join("val");
    let mut metrics = serde_json::Map::new();
    for (name, model) in std::iter::once(("prophnet", "prophnet")).chain(baselines.iter().copied())
    {
        let submission = out.join(format!("val_{name}.parquet"));
        let mut c = cli();
        c.args(["predict"])
            .arg(&val)
            .args(["--model", model, "--quiet", "--device", &args.device])
            .arg("--out")
            .arg(&submission)
            .arg("--checkpoint")
            .arg(checkpoint)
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
    Ok(metrics)
}

/// The validation table of ProphNet and the baselines.
fn print_table(metrics: &serde_json::Map<String, Value>, baselines: &Baselines, val: &Path) {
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
}

/// The default model folder of the dataset.
fn default_model_folder(av1: bool) -> PathBuf {
    root().join(if av1 {
        "fixtures/model-av1"
    } else {
        "fixtures/model"
    })
}

/// Refuses to replace a default model this job did not make: an ensemble, or a
/// model without a provenance file naming this job (e.g. trained on real roads by
/// a documented recipe of its own).
pub fn check_default_model_replaceable(target: &Path) -> Result<()> {
    if target.join("ensemble.json").is_file() {
        bail!(
            "{} is an ensemble (ensemble.json + members/): add this run as a member by hand (copy its config.json and model.safetensors into {}/members/NAME/, then rerun `prophnet-cli coverage`), or remove the folder to ship this single model",
            target.display(),
            target.display()
        );
    }
    if !target.join("model.safetensors").is_file() {
        return Ok(());
    }
    let provenance = target.join(PROVENANCE_FILE);
    let made_by = std::fs::read_to_string(&provenance)
        .ok()
        .and_then(|text| serde_json::from_str::<Value>(&text).ok())
        .and_then(|value| value["made_by"].as_str().map(str::to_string));
    if made_by.as_deref() != Some(MADE_BY_MAIN_JOB) {
        bail!(
            "{} holds a model this job did not make ({}: {}); the main job does not replace it. Its TRAINING.md says how it was made; remove the folder first to ship the main job's model instead",
            target.display(),
            provenance.display(),
            made_by.map_or("missing or unreadable".to_string(), |m| format!("made by `{m}`"))
        );
    }
    Ok(())
}

/// Copies the best checkpoint (with metrics, curves, coverage and provenance) into
/// the default model folder.
fn update_default_model(data: &Path, out: &Path, checkpoint: &Path, av1: bool) -> Result<()> {
    let target = default_model_folder(av1);
    check_default_model_replaceable(&target)?;
    std::fs::create_dir_all(&target)?;
    for file in ["config.json", "model.safetensors"] {
        std::fs::copy(checkpoint.join(file), target.join(file))
            .with_context(|| format!("cannot copy {file}"))?;
    }
    for file in ["metrics.json", "curves.svg"] {
        std::fs::copy(out.join(file), target.join(file))
            .with_context(|| format!("cannot copy {file}"))?;
    }
    let provenance = serde_json::json!({
        "made_by": MADE_BY_MAIN_JOB,
        "data": data.display().to_string(),
        "run": out.display().to_string(),
    });
    std::fs::write(
        target.join(PROVENANCE_FILE),
        serde_json::to_string_pretty(&provenance)? + "\n",
    )?;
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
    Ok(())
}

fn read_jsonl(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Whether a dataset root holds AV1 sequences (`train/<n>.csv`).
fn is_av1_root(data: &Path) -> bool {
    std::fs::read_dir(data.join("train")).is_ok_and(|entries| {
        entries
            .filter_map(|e| e.ok())
            .any(|e| e.path().extension().is_some_and(|x| x == "csv"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scratch folder under the system's temp folder, removed when dropped.
    struct Scratch(PathBuf);
    impl Drop for Scratch {
        fn drop(&mut self) {
            std::fs::remove_dir_all(&self.0).ok();
        }
    }

    #[test]
    fn the_main_job_replaces_only_a_model_it_made() {
        let scratch =
            Scratch(std::env::temp_dir().join(format!("xtask-replaceable-{}", std::process::id())));
        let model = scratch.0.join("model");
        std::fs::create_dir_all(&model).unwrap();
        // No weights yet: nothing to lose.
        check_default_model_replaceable(&model).unwrap();
        std::fs::write(model.join("model.safetensors"), b"weights").unwrap();
        let refused = check_default_model_replaceable(&model)
            .unwrap_err()
            .to_string();
        assert!(refused.contains("missing or unreadable"), "{refused}");
        let provenance = model.join(PROVENANCE_FILE);
        std::fs::write(&provenance, r#"{"made_by": "scripts/train-real-roads.sh"}"#).unwrap();
        let refused = check_default_model_replaceable(&model)
            .unwrap_err()
            .to_string();
        assert!(refused.contains("scripts/train-real-roads.sh"), "{refused}");
        std::fs::write(
            &provenance,
            format!(r#"{{"made_by": "{MADE_BY_MAIN_JOB}"}}"#),
        )
        .unwrap();
        check_default_model_replaceable(&model).unwrap();
        std::fs::write(model.join("ensemble.json"), "{}").unwrap();
        let refused = check_default_model_replaceable(&model)
            .unwrap_err()
            .to_string();
        assert!(refused.contains("ensemble"), "{refused}");
    }
}
