//! `prophnet-cli coverage`: summarises a model's training targets (object types, speed
//! at t0) into `training_coverage.json` beside its `config.json`; `predict` reads it to
//! say what the model was trained on and to warn about targets outside it.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use prophnet_data::atomic::write_atomic;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::training_coverage::{TrainingCoverage, COVERAGE_FILE};
use prophnet_data::TargetSelection;
use prophnet_model::checkpoint::load_config;

use crate::progress::progress_bar;
use prophnet_forecast::layout::{ensemble_members, is_ensemble_folder};

#[derive(clap::Args)]
pub struct CoverageArgs {
    /// The training split the model was trained on (a folder of scenes or sequences).
    #[arg(long)]
    data: PathBuf,
    /// The model folder (its config.json gives the featurization; for an ensemble
    /// folder, its first member's); the coverage file is written there.
    #[arg(long)]
    model: PathBuf,
    /// What the training data was, in words (e.g. "synthetic AV2-format scenes").
    #[arg(long)]
    source: String,
}

pub fn coverage(args: CoverageArgs) -> Result<()> {
    // An ensemble folder's members share their featurization: the first one's config.
    let config_dir = if is_ensemble_folder(&args.model) {
        ensemble_members(&args.model)
            .map_err(anyhow::Error::msg)?
            .remove(0)
    } else {
        args.model.clone()
    };
    let config = load_config(&config_dir)
        .with_context(|| format!("cannot read the model config in {}", config_dir.display()))?;
    let features = config.features;
    let selection = TargetSelection::for_training(&features);
    let dataset = SplitDataset::open(&args.data, features, selection, None)
        .with_context(|| format!("cannot index {}", args.data.display()))?;
    if dataset.is_empty() {
        bail!("{} holds no scenes", args.data.display());
    }
    let bar = progress_bar(dataset.len(), "coverage");
    let mut coverage = TrainingCoverage::new(args.source);
    dataset.for_each_chunk::<anyhow::Error>(64, &mut |part, loaded| {
        for sample in loaded.iter().flatten() {
            coverage.add(sample);
        }
        bar.inc(part.len() as u64);
        Ok(())
    })?;
    bar.finish_and_clear();
    let path = args.model.join(COVERAGE_FILE);
    let json = serde_json::to_vec_pretty(&coverage)?;
    write_atomic(&path, &json).with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!(
        "wrote {}: {} targets of {} scenes ({}), up to {:.1} m/s at t0 (99 % below {:.1} m/s)",
        path.display(),
        coverage.samples,
        dataset.len(),
        coverage
            .target_types
            .iter()
            .map(|(kind, count)| format!("{count} {kind}"))
            .collect::<Vec<_>>()
            .join(", "),
        coverage.max_speed,
        coverage.speed_quantile(0.99)
    );
    Ok(())
}
