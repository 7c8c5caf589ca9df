//! `predict`: forecasts of the focal (or every scored) agent of scenes with
//! `prophnet_forecast`, written as a submission, drawn, and scored where the scenes
//! hold a future.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use prophnet_data::skip::{skip_list_beside, OnBadScene, SkipLog};
use prophnet_data::{dataset_of, Dataset, ObjectCategory, TargetSelection};
use prophnet_forecast::submission_file::SubmissionFormat;
use prophnet_forecast::{
    Forecaster, SceneResult, SplitOptions, SplitReport, SubmissionSink, TrackForecast,
};
use prophnet_metrics::AgentMetrics;
use prophnet_model::device::device_from_name;

use crate::check_output_path;
use crate::input::discover;
use crate::picture::Format;
use crate::plot::draw;

#[derive(Args)]
pub struct PredictArgs {
    /// A scenario parquet, a scenario folder, or a split folder of scenarios.
    input: PathBuf,
    /// A model folder (config.json + model.safetensors), e.g. a training run folder, or
    /// an ensemble folder (ensemble.json + members/*/). Repeat it for an ensemble of
    /// several models: their forecasts are pooled and clustered into 6 modes.
    #[arg(long)]
    checkpoint: Vec<PathBuf>,
    /// Also forecast every input mirrored left-right and pool the mirrored-back
    /// forecasts with the others (test-time augmentation).
    #[arg(long)]
    test_time_mirror: bool,
    /// prophnet | constant-velocity | lane-following | nearest-neighbor
    #[arg(long, default_value = "prophnet")]
    model: String,
    /// The training split the nearest-neighbour baseline looks up (e.g. AV1 train/).
    #[arg(long)]
    train_data: Option<PathBuf>,
    /// Every scored track, not only the focal one.
    #[arg(long)]
    multi_agent: bool,
    /// Write the AV2 submission (.parquet) or the same as JSON (.json).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Draw the scene: an .svg or .png file (one scene) or a folder (one picture per
    /// scenario, in --plot-format).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Picture format in a --plot folder.
    #[arg(long, value_enum, default_value = "svg")]
    plot_format: Format,
    #[arg(long, default_value_t = 64)]
    batch_size: usize,
    /// cpu | cuda | auto
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Print only the summary (batch mode).
    #[arg(long)]
    quiet: bool,
    /// Fail on the first bad scene (default: skip it with a warning and list it in
    /// OUT.skipped.jsonl).
    #[arg(long)]
    strict: bool,
}

pub fn predict(args: PredictArgs) -> Result<()> {
    if let Some(out) = &args.out {
        check_output_path(out)?;
        if SubmissionFormat::of_path(out).is_err() {
            bail!("{}: --out must end in .parquet or .json", out.display());
        }
    }
    let on_bad = OnBadScene::strict(args.strict);
    let mut skips = SkipLog::default();
    let (scenes, many) = discover(&args.input, on_bad, &mut skips)?;
    if let Some(plot) = &args.plot {
        if many {
            std::fs::create_dir_all(plot)
                .with_context(|| format!("cannot create the plot folder {}", plot.display()))?;
        } else {
            check_output_path(plot)?;
            Format::of_path(plot)?;
        }
    }
    let dataset = dataset_of(&scenes);
    let forecaster = open_forecaster(&args, dataset)?;
    let features = forecaster.features().clone();
    let description = forecaster.describe();
    eprintln!("model: {description}");
    eprintln!(
        "data: {} ({} scene(s)); the model was made for {}",
        dataset.name().to_uppercase(),
        scenes.len(),
        features.dataset.name().to_uppercase()
    );
    let options = SplitOptions {
        selection: if args.multi_agent {
            TargetSelection::FocalAndScored
        } else {
            TargetSelection::Focal
        },
        batch_size: args.batch_size,
        on_bad_scene: on_bad,
    };
    let mut output = SceneOutput {
        args: &args,
        many,
        print_details: !args.quiet && scenes.len() <= 5,
        title: description
            .split(" (")
            .next()
            .unwrap_or(&description)
            .to_string(),
        sink: args
            .out
            .as_deref()
            .map(|out| SubmissionSink::create(out, features.future_steps))
            .transpose()?,
        tracks: 0,
        plot_seconds: 0.0,
    };
    let start = std::time::Instant::now();
    let unpaired = skips.len();
    let report =
        forecaster.forecast_split(&scenes, &options, skips, &mut |scene| output.scene(scene))?;
    let elapsed = start.elapsed().as_secs_f64() - output.plot_seconds;
    if let Some(sink) = output.sink.take() {
        sink.finish()?;
    }
    if let Some(out) = &args.out {
        eprintln!("wrote {} ({} tracks)", out.display(), output.tracks);
    }
    report_skips(&args, &report.skipped, scenes.len() + unpaired)?;
    if let Some(plot) = &args.plot {
        eprintln!("wrote {}", plot.display());
    }
    print_summary(&args, &report, many, scenes.len(), elapsed);
    Ok(())
}

/// The forecaster `--model`/`--checkpoint`/`--test-time-mirror` ask for, checked
/// against the submission's horizon.
fn open_forecaster(args: &PredictArgs, dataset: Dataset) -> Result<Forecaster> {
    let device = device_from_name(&args.device)?;
    let forecaster = Forecaster::open(
        &args.model,
        &args.checkpoint,
        dataset,
        args.train_data.as_deref(),
        &device,
    )?
    .with_test_time_mirror(args.test_time_mirror)?;
    let future_steps = forecaster.features().future_steps;
    let (_, benchmark_horizon) = dataset.history_and_horizon();
    if args
        .out
        .as_ref()
        .is_some_and(|o| o.extension().is_some_and(|e| e == "parquet"))
        && future_steps != benchmark_horizon
    {
        bail!(
            "the model predicts {future_steps} steps but an {} submission needs {benchmark_horizon}; use a model trained with future_steps = {benchmark_horizon}",
            dataset.name().to_uppercase()
        );
    }
    Ok(forecaster)
}

/// Where each forecast scene goes: the terminal (few scenes), a picture, the
/// submission.
struct SceneOutput<'a> {
    args: &'a PredictArgs,
    many: bool,
    print_details: bool,
    /// The model's short description, in picture titles.
    title: String,
    sink: Option<SubmissionSink>,
    tracks: usize,
    plot_seconds: f64,
}

impl SceneOutput<'_> {
    fn scene(&mut self, scene: SceneResult<'_>) -> Result<()> {
        if self.print_details {
            for (track, metrics) in scene.forecast.tracks.iter().zip(&scene.metrics) {
                print_track(&scene.forecast.scenario_id, track, metrics.as_deref());
            }
        }
        let prediction = scene.forecast.to_prediction(self.args.multi_agent);
        if let Some(plot) = &self.args.plot {
            let drawing = std::time::Instant::now();
            let scenario = scene.files.load_scenario()?;
            let map = scene.files.load_map()?;
            let (path, format) = if self.many {
                let format = self.args.plot_format;
                let name = format!("{}.{}", scenario.scenario_id, format.extension());
                (plot.join(name), format)
            } else {
                (plot.clone(), Format::of_path(plot)?)
            };
            let title = format!("{} — {}", scenario.scenario_id, self.title);
            draw(&scenario, &map, Some(&prediction), &path, &title, format)?;
            self.plot_seconds += drawing.elapsed().as_secs_f64();
        }
        self.tracks += prediction.tracks.len();
        if let Some(sink) = &mut self.sink {
            sink.add(&scene.forecast.scenario_id, prediction)?;
        }
        Ok(())
    }
}

/// The skipped scenes' summary, and their list beside the submission (or in the
/// plot folder).
fn report_skips(args: &PredictArgs, skips: &SkipLog, total: usize) -> Result<()> {
    if skips.is_empty() {
        return Ok(());
    }
    let list = args
        .out
        .as_deref()
        .map(skip_list_beside)
        .or_else(|| args.plot.as_ref().map(|p| p.join("skipped.jsonl")));
    match list {
        Some(list) => {
            skips
                .write(&list)
                .with_context(|| format!("cannot write {}", list.display()))?;
            eprintln!(
                "{} of {total} scenes: {}; the list is in {}",
                skips.len(),
                skips.summary(),
                list.display()
            );
        }
        None => eprintln!("{} of {total} scenes: {}", skips.len(), skips.summary()),
    }
    Ok(())
}

/// Coverage warnings, the metrics over the targets with a future, and the speed.
fn print_summary(
    args: &PredictArgs,
    report: &SplitReport,
    many: bool,
    scenes: usize,
    elapsed: f64,
) {
    let agents = report.agents;
    if report.outside_count > 0 {
        eprintln!(
            "warning: {} of {agents} targets are outside what the model was trained on; expect worse forecasts for them:",
            report.outside_count
        );
        for outside in &report.outside {
            eprintln!(
                "  scenario {}, track {}: {}",
                outside.scenario_id, outside.track_id, outside.why
            );
        }
        if report.outside_count > report.outside.len() {
            eprintln!(
                "  … and {} more",
                report.outside_count - report.outside.len()
            );
        }
    }
    let metrics = &report.metrics;
    if metrics.count > 0 && (many || args.quiet) {
        let m6 = metrics.by_k[&6];
        let m1 = metrics.by_k[&1];
        println!("{} agents with a future: minADE_6 {:.3}, minFDE_6 {:.3}, MR_6 {:.3}, brier-minFDE_6 {:.3}, minADE_1 {:.3}, minFDE_1 {:.3}", metrics.count, m6.min_ade, m6.min_fde, m6.miss_rate, m6.brier_min_fde, m1.min_ade, m1.min_fde);
    }
    if report.agents_without_future > 0 {
        println!(
            "{} of {agents} agents have no complete future in the data (test split): forecast, not scored",
            report.agents_without_future
        );
    }
    println!(
        "{} scenes, {agents} agents in {:.2}s: {:.1} scenes/s (featurize + model{})",
        report.scenes,
        elapsed,
        scenes as f64 / elapsed.max(1e-9),
        if args.plot.is_some() {
            ", pictures not included"
        } else {
            ""
        }
    );
}

/// The per-track table of a prediction (few scenes only).
fn print_track(scenario_id: &str, track: &TrackForecast, metrics: Option<&[AgentMetrics]>) {
    let role = if track.category == ObjectCategory::Focal {
        "focal"
    } else {
        "scored"
    };
    println!(
        "scenario {scenario_id}  track {} ({role}, {})",
        track.track_id,
        track.object_type.as_str()
    );
    println!("  mode  probability  endpoint x (m)  endpoint y (m)");
    let prediction = &track.map_frame;
    for (m, (t, p)) in prediction
        .trajectories
        .iter()
        .zip(&prediction.probabilities)
        .enumerate()
    {
        let end = t.last().copied().unwrap_or([f64::NAN; 2]);
        println!(
            "  {:>4}  {:>11.4}  {:>14.2}  {:>14.2}",
            m + 1,
            p,
            end[0],
            end[1]
        );
    }
    println!(
        "  probabilities sum to {:.6}",
        prediction.probabilities.iter().sum::<f64>()
    );
    match metrics {
        Some(m) => println!("  vs. the future in the file: minADE_6 {:.3} m, minFDE_6 {:.3} m, minADE_1 {:.3} m, minFDE_1 {:.3} m", m[1].min_ade, m[1].min_fde, m[0].min_ade, m[0].min_fde),
        None => println!("  no complete future in the file (test split): not scored"),
    }
}
