//! `evaluate`: a submission scored against the ground truth of a folder of scenes
//! (single- or multi-agent benchmark) with `prophnet_forecast::score_submission`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_forecast::score::horizon_of;
use prophnet_forecast::{read_submission, score_submission, ForecastError};
use prophnet_metrics::score::ScoreOptions;
use prophnet_metrics::MetricsError;
use serde_json::json;

use crate::input::discover;

#[derive(Args)]
pub struct EvaluateArgs {
    /// A folder of scenarios (or one scenario) with their futures.
    #[arg(long)]
    data: PathBuf,
    /// The submission (.parquet or .json).
    #[arg(long)]
    submission: PathBuf,
    #[arg(long)]
    json: bool,
    /// Multi-agent benchmark: scored + focal tracks, joint worlds.
    #[arg(long)]
    multi_agent: bool,
    /// Skip scenarios without predictions (and predictions without scenarios).
    #[arg(long)]
    allow_missing: bool,
    /// Fail on the first unreadable scene (default: skip it with a warning; its
    /// prediction then counts as one without a scenario).
    #[arg(long)]
    strict: bool,
}

pub fn evaluate(args: EvaluateArgs) -> Result<()> {
    let on_bad = OnBadScene::strict(args.strict);
    let mut skips = SkipLog::default();
    let (scenes, _) = discover(&args.data, on_bad, &mut skips)?;
    let horizon = horizon_of(&scenes);
    let submission = read_submission(&args.submission, horizon)?;
    let unpaired = skips.len();
    let options = ScoreOptions {
        multi_agent: args.multi_agent,
        allow_missing: args.allow_missing,
    };
    let scored = score_submission(&scenes, &submission, options, on_bad, &mut skips);
    if !skips.is_empty() {
        eprintln!(
            "{} of {} scenes unreadable: {}",
            skips.len(),
            scenes.len() + unpaired,
            skips.summary()
        );
    }
    let score = scored.map_err(|error| match error {
        ForecastError::Metrics(MetricsError::Incomplete { message }) => anyhow::anyhow!(
            "{}: {message} (data: {}); pass --allow-missing to skip them",
            args.submission.display(),
            args.data.display()
        ),
        ForecastError::Metrics(MetricsError::NothingScored { message }) => {
            anyhow::anyhow!("{}: {message}", args.data.display())
        }
        other => anyhow::Error::from(other)
            .context(format!("cannot score {}", args.submission.display())),
    })?;
    if let Some(first) = score.without_truth.first() {
        eprintln!(
            "{} of {} scene(s) have no ground truth (test split, e.g. {first}): not scored; scoring the other {}",
            score.without_truth.len(),
            score.scenarios,
            score.scored
        );
    }
    if let Some(joint) = &score.joint {
        let (m6, m1, count) = (joint.at_6, joint.at_1, joint.count);
        let value = json!({"avgMinADE_6": m6.avg_min_ade, "avgMinFDE_6": m6.avg_min_fde, "actorMR_6": m6.actor_miss_rate, "avgBrierMinFDE_6": m6.avg_brier_min_fde,
            "avgMinADE_1": m1.avg_min_ade, "avgMinFDE_1": m1.avg_min_fde, "actorMR_1": m1.actor_miss_rate, "avgBrierMinFDE_1": m1.avg_brier_min_fde, "count": count,
            "scenes_without_ground_truth": score.without_truth.len(), "scenes_skipped": skips.len()});
        if args.json {
            println!("{value}");
        } else {
            println!("multi-agent ({count} scenarios)\n  k  avgMinADE  avgMinFDE  actorMR  avgBrierMinFDE");
            for (k, m) in [(1, m1), (6, m6)] {
                println!(
                    "  {k}  {:>9.4}  {:>9.4}  {:>7.4}  {:>14.4}",
                    m.avg_min_ade, m.avg_min_fde, m.actor_miss_rate, m.avg_brier_min_fde
                );
            }
        }
        return Ok(());
    }
    let metrics = score.single.context("single-agent metrics")?;
    if args.json {
        let flat = metrics.to_flat();
        let mut value = serde_json::Map::new();
        for (k, v) in &flat {
            if k == "count" {
                value.insert(k.clone(), json!(metrics.count));
            } else {
                value.insert(k.clone(), json!(v));
            }
        }
        value.insert(
            "scenes_without_ground_truth".into(),
            json!(score.without_truth.len()),
        );
        value.insert("scenes_skipped".into(), json!(skips.len()));
        println!("{}", serde_json::Value::Object(value));
    } else {
        println!("single-agent ({} focal tracks)\n  k  minADE    minFDE    MR       brier-minFDE  p-minFDE  minADE(best-ADE)", metrics.count);
        for (k, m) in &metrics.by_k {
            println!(
                "  {k}  {:>8.4}  {:>8.4}  {:>7.4}  {:>12.4}  {:>8.4}  {:>16.4}",
                m.min_ade, m.min_fde, m.miss_rate, m.brier_min_fde, m.p_min_fde, m.min_ade_best
            );
        }
        println!(
            "smoothness (mean second difference of the most probable trajectory): {:.4} m/step² vs {:.4} for the ground truth ({:.2}×)",
            metrics.top1_second_difference,
            metrics.truth_second_difference,
            metrics.top1_second_difference / metrics.truth_second_difference.max(1e-12)
        );
    }
    Ok(())
}
