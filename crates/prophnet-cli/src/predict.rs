//! `predict`, `evaluate` and `plot`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use prophnet_data::dataset::featurize_files;
use prophnet_data::skip::{skip_list_beside, OnBadScene, SkipLog};
use prophnet_data::{
    dataset_of, discover_scenes, AgentSample, ArgoverseMap, ObjectCategory, Scenario, SceneFiles,
    TargetSelection,
};
use prophnet_metrics::columnar::{read_parquet, write_parquet, SubmissionWriter};
use prophnet_metrics::{
    joint_metrics, JointAccumulator, MetricsAccumulator, ScenarioPrediction, Submission,
    TrackPrediction,
};
use prophnet_model::device::device_from_name;
use prophnet_model::AgentPrediction;
use rayon::prelude::*;
use serde_json::json;

use crate::models::Forecaster;
use crate::picture::Format;
use crate::scene::progress_bar;
use crate::svg::{render_scene, PlotTarget};
use crate::{check_output_path, write_text_atomic};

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

/// One featurized scene.
struct SceneSamples {
    files: SceneFiles,
    samples: Vec<AgentSample>,
}

fn to_f64(trajectory: &[[f32; 2]]) -> Vec<[f64; 2]> {
    trajectory
        .iter()
        .map(|p| [f64::from(p[0]), f64::from(p[1])])
        .collect()
}

/// Map-frame trajectories and probabilities of a prediction.
fn to_map_frame(sample: &AgentSample, prediction: &AgentPrediction) -> TrackPrediction {
    let frame = sample.meta.frame();
    TrackPrediction {
        trajectories: prediction
            .trajectories
            .iter()
            .map(|t| to_f64(t).into_iter().map(|p| frame.to_map(p)).collect())
            .collect(),
        probabilities: prediction
            .probabilities
            .iter()
            .map(|p| f64::from(*p))
            .collect(),
    }
}

/// Joint worlds for multi-agent submissions: world w = the w-th most probable mode
/// of every agent; its probability is the mean of the agents' w-th probabilities,
/// renormalised. Agents with fewer modes repeat their last one.
fn joint_worlds(tracks: &mut BTreeMap<String, TrackPrediction>) {
    let worlds = tracks
        .values()
        .map(|t| t.trajectories.len())
        .max()
        .unwrap_or(0);
    let mut probabilities = vec![0.0; worlds];
    for track in tracks.values_mut() {
        while track.trajectories.len() < worlds {
            let last = track.trajectories.last().cloned().unwrap_or_default();
            track.trajectories.push(last);
            track.probabilities.push(0.0);
        }
        for (w, p) in track.probabilities.iter().enumerate() {
            probabilities[w] += p;
        }
    }
    let total: f64 = probabilities.iter().sum();
    probabilities
        .iter_mut()
        .for_each(|p| *p /= total.max(1e-12));
    for track in tracks.values_mut() {
        track.probabilities = probabilities.clone();
    }
}

fn ground_truth(sample: &AgentSample) -> Option<Vec<[f64; 2]>> {
    sample.future_mask.iter().all(|m| *m == 1).then(|| {
        sample
            .future
            .chunks(2)
            .map(|p| [f64::from(p[0]), f64::from(p[1])])
            .collect()
    })
}

/// The scenes of a folder command's input (and whether it is more than one): a
/// scene without its map is skipped and reported, or fatal in strict mode or when
/// it is the only one.
fn discover(
    input: &Path,
    on_bad: OnBadScene,
    skips: &mut SkipLog,
) -> Result<(Vec<SceneFiles>, bool)> {
    let found = discover_scenes(input)
        .with_context(|| format!("cannot read scenes from {}", input.display()))?;
    let many = found.scenes.len() + found.unpaired.len() > 1;
    for (parquet, error) in found.unpaired {
        if !many {
            return Err(error.into());
        }
        skips.record(&parquet, error, on_bad)?;
    }
    Ok((found.scenes, many))
}

/// Where a submission goes: parquet is written scenario by scenario (bounded
/// memory on a whole split); JSON is one document, assembled in memory.
enum SubmissionSink {
    None,
    Parquet(Box<SubmissionWriter>),
    Json(PathBuf, Submission),
}

impl SubmissionSink {
    fn add(&mut self, scenario_id: &str, prediction: ScenarioPrediction) -> Result<()> {
        match self {
            SubmissionSink::None => {}
            SubmissionSink::Parquet(writer) => writer.write_scenario(scenario_id, &prediction)?,
            SubmissionSink::Json(_, submission) => {
                submission
                    .scenarios
                    .insert(scenario_id.to_string(), prediction);
            }
        }
        Ok(())
    }
}

pub fn predict(args: PredictArgs) -> Result<()> {
    if let Some(out) = &args.out {
        check_output_path(out)?;
        let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
        if ext != "parquet" && ext != "json" {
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
    let device = device_from_name(&args.device)?;
    let dataset = dataset_of(&scenes);
    let forecaster = Forecaster::open(
        &args.model,
        &args.checkpoint,
        args.test_time_mirror,
        dataset,
        args.train_data.as_deref(),
        &device,
    )?;
    let features = forecaster.features();
    let (_, benchmark_horizon) = dataset.history_and_horizon();
    if args
        .out
        .as_ref()
        .is_some_and(|o| o.extension().is_some_and(|e| e == "parquet"))
        && features.future_steps != benchmark_horizon
    {
        bail!(
            "the model predicts {} steps but an {} submission needs {benchmark_horizon}; use a model trained with future_steps = {benchmark_horizon}",
            features.future_steps,
            dataset.name().to_uppercase()
        );
    }
    eprintln!("model: {}", forecaster.describe());
    eprintln!(
        "data: {} ({} scene(s)); the model was made for {}",
        dataset.name().to_uppercase(),
        scenes.len(),
        features.dataset.name().to_uppercase()
    );
    let selection = if args.multi_agent {
        TargetSelection::FocalAndScored
    } else {
        TargetSelection::Focal
    };
    let mut sink = match &args.out {
        Some(out) if out.extension().is_some_and(|e| e == "json") => {
            SubmissionSink::Json(out.clone(), Submission::default())
        }
        Some(out) => SubmissionSink::Parquet(Box::new(SubmissionWriter::create(
            out,
            features.future_steps,
        )?)),
        None => SubmissionSink::None,
    };
    let start = std::time::Instant::now();
    let mut plot_seconds = 0.0;
    let bar = if many {
        progress_bar(scenes.len(), "predict")
    } else {
        indicatif::ProgressBar::hidden()
    };
    let print_details = !args.quiet && scenes.len() <= 5;
    let unpaired = skips.len();
    let mut accumulator = MetricsAccumulator::new(&[1, 6]);
    let (mut agents, mut agents_without_future, mut tracks) = (0usize, 0usize, 0usize);
    // Targets outside what the model was trained on: (scenario, track, why).
    let mut outside: Vec<(String, String, String)> = Vec::new();
    let mut outside_count = 0usize;
    // Scenes go through in chunks (featurized in parallel, then one model pass): memory
    // holds one chunk, however large the split.
    let chunk = args.batch_size.max(1) * 4;
    for part in scenes.chunks(chunk) {
        let results: Vec<_> = part
            .par_iter()
            .map(|files| {
                let samples = featurize_files(files, &selection, &features);
                bar.inc(1);
                samples
            })
            .collect();
        let mut featurized: Vec<SceneSamples> = Vec::with_capacity(part.len());
        for (files, result) in part.iter().zip(results) {
            match result {
                Ok(samples) => featurized.push(SceneSamples {
                    files: files.clone(),
                    samples,
                }),
                // A single scene fails on its file; a folder skips and reports.
                Err(error) if !many => return Err(error.into()),
                Err(error) => skips.record(&files.scenario, error, on_bad)?,
            }
        }
        let chunk_samples: Vec<AgentSample> = featurized
            .iter()
            .flat_map(|s| s.samples.iter().cloned())
            .collect();
        if let Some(coverage) = forecaster.coverage() {
            for sample in &chunk_samples {
                if let Some(why) = coverage.outside(sample) {
                    outside_count += 1;
                    if outside.len() < 5 {
                        outside.push((
                            sample.meta.scenario_id.clone(),
                            sample.meta.track_id.clone(),
                            why,
                        ));
                    }
                }
            }
        }
        let predictions = forecaster.predict(&chunk_samples, args.batch_size, &device)?;
        let mut next = predictions.iter();
        for scene in &featurized {
            let mut scenario_prediction = ScenarioPrediction::default();
            for sample in &scene.samples {
                let prediction = next
                    .next()
                    .context("the model returned too few predictions")?;
                agents += 1;
                let track = to_map_frame(sample, prediction);
                let metrics = match ground_truth(sample) {
                    Some(truth) => {
                        let trajectories: Vec<Vec<[f64; 2]>> =
                            prediction.trajectories.iter().map(|t| to_f64(t)).collect();
                        let probabilities: Vec<f64> = prediction
                            .probabilities
                            .iter()
                            .map(|p| f64::from(*p))
                            .collect();
                        Some(accumulator.update(
                            &trajectories,
                            &probabilities,
                            &truth,
                            &sample.meta.scenario_id,
                        )?)
                    }
                    None => {
                        agents_without_future += 1;
                        None
                    }
                };
                if print_details {
                    print_track(sample, &track, metrics.as_deref());
                }
                scenario_prediction
                    .tracks
                    .insert(sample.meta.track_id.clone(), track);
            }
            if args.multi_agent {
                joint_worlds(&mut scenario_prediction.tracks);
            }
            if let Some(plot) = &args.plot {
                let drawing = std::time::Instant::now();
                let scenario = scene.files.load_scenario()?;
                let map = scene.files.load_map()?;
                let (path, format) = if many {
                    let name = format!("{}.{}", scenario.scenario_id, args.plot_format.extension());
                    (plot.join(name), args.plot_format)
                } else {
                    (plot.clone(), Format::of_path(plot)?)
                };
                let description = forecaster.describe();
                let short = description.split(" (").next().unwrap_or(&description);
                let title = format!("{} — {short}", scenario.scenario_id);
                draw(
                    &scenario,
                    &map,
                    Some(&scenario_prediction),
                    &path,
                    &title,
                    format,
                )?;
                plot_seconds += drawing.elapsed().as_secs_f64();
            }
            tracks += scenario_prediction.tracks.len();
            let scenario_id = scene
                .samples
                .first()
                .map(|s| s.meta.scenario_id.clone())
                .unwrap_or_default();
            sink.add(&scenario_id, scenario_prediction)?;
        }
    }
    bar.finish_and_clear();
    let elapsed = start.elapsed().as_secs_f64() - plot_seconds;
    match sink {
        SubmissionSink::None => {}
        SubmissionSink::Parquet(writer) => {
            writer.finish()?;
        }
        SubmissionSink::Json(path, submission) => {
            write_submission(&submission, &path, features.future_steps)?;
        }
    }
    if let Some(out) = &args.out {
        eprintln!("wrote {} ({tracks} tracks)", out.display());
    }
    if !skips.is_empty() {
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
                    "{} of {} scenes: {}; the list is in {}",
                    skips.len(),
                    scenes.len() + unpaired,
                    skips.summary(),
                    list.display()
                );
            }
            None => eprintln!(
                "{} of {} scenes: {}",
                skips.len(),
                scenes.len() + unpaired,
                skips.summary()
            ),
        }
    }
    if let Some(plot) = &args.plot {
        eprintln!("wrote {}", plot.display());
    }
    if outside_count > 0 {
        eprintln!(
            "warning: {outside_count} of {agents} targets are outside what the model was trained on; expect worse forecasts for them:"
        );
        for (scenario, track, why) in &outside {
            eprintln!("  scenario {scenario}, track {track}: {why}");
        }
        if outside_count > outside.len() {
            eprintln!("  … and {} more", outside_count - outside.len());
        }
    }
    let metrics = accumulator.compute();
    if metrics.count > 0 && (many || args.quiet) {
        let m6 = metrics.by_k[&6];
        let m1 = metrics.by_k[&1];
        println!("{} agents with a future: minADE_6 {:.3}, minFDE_6 {:.3}, MR_6 {:.3}, brier-minFDE_6 {:.3}, minADE_1 {:.3}, minFDE_1 {:.3}", metrics.count, m6.min_ade, m6.min_fde, m6.miss_rate, m6.brier_min_fde, m1.min_ade, m1.min_fde);
    }
    if agents_without_future > 0 {
        println!(
            "{agents_without_future} of {agents} agents have no complete future in the data (test split): forecast, not scored"
        );
    }
    println!(
        "{} scenes, {agents} agents in {:.2}s: {:.1} scenes/s (featurize + model{})",
        scenes.len() - (skips.len() - unpaired),
        elapsed,
        scenes.len() as f64 / elapsed.max(1e-9),
        if args.plot.is_some() {
            ", pictures not included"
        } else {
            ""
        }
    );
    Ok(())
}

/// The per-track table of a prediction (few scenes only).
fn print_track(
    sample: &AgentSample,
    track: &TrackPrediction,
    metrics: Option<&[prophnet_metrics::AgentMetrics]>,
) {
    let role = if sample.meta.category == ObjectCategory::Focal {
        "focal"
    } else {
        "scored"
    };
    println!(
        "scenario {}  track {} ({role}, {})",
        sample.meta.scenario_id,
        sample.meta.track_id,
        sample.meta.object_type.as_str()
    );
    println!("  mode  probability  endpoint x (m)  endpoint y (m)");
    for (m, (t, p)) in track
        .trajectories
        .iter()
        .zip(&track.probabilities)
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
        track.probabilities.iter().sum::<f64>()
    );
    match metrics {
        Some(m) => println!("  vs. the future in the file: minADE_6 {:.3} m, minFDE_6 {:.3} m, minADE_1 {:.3} m, minFDE_1 {:.3} m", m[1].min_ade, m[1].min_fde, m[0].min_ade, m[0].min_fde),
        None => println!("  no complete future in the file (test split): not scored"),
    }
}

fn write_submission(submission: &Submission, out: &Path, horizon: usize) -> Result<()> {
    if out.extension().is_some_and(|e| e == "json") {
        submission
            .validate(horizon)
            .with_context(|| format!("invalid submission for {}", out.display()))?;
        let value: BTreeMap<&String, BTreeMap<&String, serde_json::Value>> = submission
            .scenarios
            .iter()
            .map(|(sid, s)| (sid, s.tracks.iter().map(|(tid, t)| (tid, json!({"probabilities": t.probabilities, "trajectories": t.trajectories}))).collect()))
            .collect();
        write_text_atomic(out, &serde_json::to_string(&value)?)
    } else {
        write_parquet(submission, out, horizon).map_err(anyhow::Error::from)
    }
}

/// Reads a submission (JSON or parquet) whose trajectories have `horizon` steps.
fn read_submission(path: &Path, horizon: usize) -> Result<Submission> {
    if path.extension().is_some_and(|e| e == "json") {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        type Raw = BTreeMap<String, BTreeMap<String, RawTrack>>;
        #[derive(serde::Deserialize)]
        struct RawTrack {
            probabilities: Vec<f64>,
            trajectories: Vec<Vec<[f64; 2]>>,
        }
        let raw: Raw = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a submission JSON", path.display()))?;
        let mut submission = Submission::default();
        for (sid, tracks) in raw {
            for (tid, t) in tracks {
                submission.insert(
                    &sid,
                    &tid,
                    TrackPrediction {
                        trajectories: t.trajectories,
                        probabilities: t.probabilities,
                    },
                );
            }
        }
        submission
            .validate(horizon)
            .with_context(|| format!("{}: invalid submission", path.display()))?;
        Ok(submission)
    } else {
        Ok(read_parquet(path, horizon)?)
    }
}

fn draw(
    scenario: &Scenario,
    map: &ArgoverseMap,
    prediction: Option<&prophnet_metrics::ScenarioPrediction>,
    path: &Path,
    title: &str,
    format: Format,
) -> Result<()> {
    let t0 = scenario.current_step().unwrap_or(49);
    let targets: Vec<PlotTarget<'_>> = prediction
        .map(|p| {
            p.tracks
                .iter()
                .map(|(id, t)| PlotTarget {
                    track_id: id,
                    trajectories: &t.trajectories,
                    probabilities: &t.probabilities,
                })
                .collect()
        })
        .unwrap_or_default();
    let svg = render_scene(scenario, map, &targets, t0, title);
    crate::picture::write(path, &svg, format)
}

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

/// The ground truth of a track: its positions at the `horizon` steps after the
/// scenario's t0; `None` when the file lacks any of them (a test-split scene).
fn future_of(
    scenario: &Scenario,
    track_id: &str,
    horizon: usize,
    path: &Path,
) -> Result<Option<Vec<[f64; 2]>>> {
    let track = scenario.track(track_id).with_context(|| {
        format!(
            "{}: track {track_id} is not in the scenario",
            path.display()
        )
    })?;
    let t0 = scenario
        .current_step()
        .with_context(|| format!("{}: no row is observed", path.display()))?;
    let capacity = scenario.future_capacity(t0);
    if capacity < horizon {
        bail!(
            "{}: the submission predicts {horizon} steps but the scenario spans {capacity} after t0 = {t0}",
            path.display()
        );
    }
    Ok((t0 + 1..=t0 + horizon)
        .map(|t| track.state_at(t).map(|s| s.position))
        .collect())
}

/// The benchmark horizon of the scenes' dataset (AV2 60, AV1 30).
fn horizon_of(scenes: &[SceneFiles]) -> usize {
    dataset_of(scenes).history_and_horizon().1
}

pub fn evaluate(args: EvaluateArgs) -> Result<()> {
    let on_bad = OnBadScene::strict(args.strict);
    let mut skips = SkipLog::default();
    let (scenes, _) = discover(&args.data, on_bad, &mut skips)?;
    let horizon = horizon_of(&scenes);
    let submission = read_submission(&args.submission, horizon)?;
    let unpaired = skips.len();
    let mut known: std::collections::BTreeSet<String> = std::collections::BTreeSet::new();
    let mut missing: Vec<String> = Vec::new();
    let mut without_truth: Vec<String> = Vec::new();
    let mut single = MetricsAccumulator::new(&[1, 6]);
    let mut joint6 = JointAccumulator::default();
    let mut joint1 = JointAccumulator::default();
    // Scenes are read a chunk at a time (in parallel): memory does not grow with the split.
    for part in scenes.chunks(256) {
        let loaded: Vec<_> = part.par_iter().map(SceneFiles::load_scenario).collect();
        let mut scenarios: Vec<(Scenario, PathBuf)> = Vec::with_capacity(part.len());
        for (files, result) in part.iter().zip(loaded) {
            match result {
                Ok(scenario) => scenarios.push((scenario, files.scenario.clone())),
                Err(error) if scenes.len() == 1 => return Err(error.into()),
                Err(error) => skips.record(&files.scenario, error, on_bad)?,
            }
        }
        for (scenario, path) in &scenarios {
            known.insert(scenario.scenario_id.clone());
            let Some(prediction) = submission.scenarios.get(&scenario.scenario_id) else {
                missing.push(scenario.scenario_id.clone());
                continue;
            };
            let path = path.as_path();
            if args.multi_agent {
                let ids: Vec<&str> = scenario
                    .tracks
                    .iter()
                    .filter(|t| {
                        matches!(t.category, ObjectCategory::Scored | ObjectCategory::Focal)
                    })
                    .map(|t| t.track_id.as_str())
                    .collect();
                let mut agents = Vec::new();
                let mut truths = Vec::new();
                let mut probabilities = None;
                let mut complete = true;
                for id in ids {
                    let track = prediction.tracks.get(id).with_context(|| {
                        format!(
                            "{}: scenario {} track {id} has no prediction",
                            args.submission.display(),
                            scenario.scenario_id
                        )
                    })?;
                    match future_of(scenario, id, horizon, path)? {
                        Some(truth) => truths.push(truth),
                        None => complete = false,
                    }
                    agents.push(track.trajectories.clone());
                    probabilities = Some(track.probabilities.clone());
                }
                if !complete {
                    without_truth.push(scenario.scenario_id.clone());
                    continue;
                }
                let probabilities = probabilities.unwrap_or_default();
                joint6.update(joint_metrics(
                    &agents,
                    &probabilities,
                    &truths,
                    6,
                    &scenario.scenario_id,
                )?);
                joint1.update(joint_metrics(
                    &agents,
                    &probabilities,
                    &truths,
                    1,
                    &scenario.scenario_id,
                )?);
            } else {
                let focal = &scenario.focal_track_id;
                let track = prediction.tracks.get(focal).with_context(|| {
                    format!(
                        "{}: scenario {} has no prediction for its focal track {focal}",
                        args.submission.display(),
                        scenario.scenario_id
                    )
                })?;
                let Some(truth) = future_of(scenario, focal, horizon, path)? else {
                    without_truth.push(scenario.scenario_id.clone());
                    continue;
                };
                single.update(
                    &track.trajectories,
                    &track.probabilities,
                    &truth,
                    &scenario.scenario_id,
                )?;
            }
        }
    }
    if !skips.is_empty() {
        eprintln!(
            "{} of {} scenes unreadable: {}",
            skips.len(),
            scenes.len() + unpaired,
            skips.summary()
        );
    }
    let extra: Vec<&String> = submission
        .scenarios
        .keys()
        .filter(|k| !known.contains(k.as_str()))
        .collect();
    if !args.allow_missing && (!extra.is_empty() || !missing.is_empty()) {
        bail!(
            "{}: {} scenario(s) in {} have no prediction{}; {} predicted scenario(s) are not in the data{}; pass --allow-missing to skip them",
            args.submission.display(),
            missing.len(),
            args.data.display(),
            missing.first().map(|m| format!(" (e.g. {m})")).unwrap_or_default(),
            extra.len(),
            extra.first().map(|m| format!(" (e.g. {m})")).unwrap_or_default()
        );
    }
    let scored = known.len() - missing.len() - without_truth.len();
    if scored == 0 {
        bail!(
            "no scenario of {} can be scored: {} of {} scene(s) have no ground truth for the {horizon} steps after t0 (test split){}",
            args.data.display(),
            without_truth.len(),
            known.len(),
            without_truth.first().map(|m| format!(", e.g. {m}")).unwrap_or_default()
        );
    }
    if !without_truth.is_empty() {
        eprintln!(
            "{} of {} scene(s) have no ground truth (test split, e.g. {}): not scored; scoring the other {scored}",
            without_truth.len(),
            known.len(),
            without_truth[0]
        );
    }
    if args.multi_agent {
        let (m6, count) = joint6.compute();
        let (m1, _) = joint1.compute();
        let value = json!({"avgMinADE_6": m6.avg_min_ade, "avgMinFDE_6": m6.avg_min_fde, "actorMR_6": m6.actor_miss_rate, "avgBrierMinFDE_6": m6.avg_brier_min_fde,
            "avgMinADE_1": m1.avg_min_ade, "avgMinFDE_1": m1.avg_min_fde, "actorMR_1": m1.actor_miss_rate, "avgBrierMinFDE_1": m1.avg_brier_min_fde, "count": count,
            "scenes_without_ground_truth": without_truth.len(), "scenes_skipped": skips.len()});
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
    let metrics = single.compute();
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
            json!(without_truth.len()),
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

#[derive(Args)]
pub struct PlotArgs {
    #[arg(long)]
    data: PathBuf,
    #[arg(long)]
    submission: PathBuf,
    /// Output folder (one picture per scenario of the submission).
    #[arg(long)]
    out: PathBuf,
    /// Picture format: svg or png.
    #[arg(long, value_enum, default_value = "svg")]
    format: Format,
    /// Fail on the first unreadable scene (default: skip it with a warning).
    #[arg(long)]
    strict: bool,
}

pub fn plot(args: PlotArgs) -> Result<()> {
    let on_bad = OnBadScene::strict(args.strict);
    let mut skips = SkipLog::default();
    let (scenes, _) = discover(&args.data, on_bad, &mut skips)?;
    let submission = read_submission(&args.submission, horizon_of(&scenes))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut drawn = 0;
    for files in &scenes {
        let loaded = files
            .load_scenario()
            .and_then(|s| files.load_map().map(|m| (s, m)));
        let (scenario, map) = match loaded {
            Ok(loaded) => loaded,
            Err(error) if scenes.len() == 1 => return Err(error.into()),
            Err(error) => {
                skips.record(&files.scenario, error, on_bad)?;
                continue;
            }
        };
        let Some(prediction) = submission.scenarios.get(&scenario.scenario_id) else {
            continue;
        };
        let path = args.out.join(format!(
            "{}.{}",
            scenario.scenario_id,
            args.format.extension()
        ));
        draw(
            &scenario,
            &map,
            Some(prediction),
            &path,
            &format!("{} — {}", scenario.scenario_id, args.submission.display()),
            args.format,
        )?;
        drawn += 1;
    }
    println!("drew {drawn} scenarios into {}", args.out.display());
    if !skips.is_empty() {
        let list = args.out.join("skipped.jsonl");
        skips
            .write(&list)
            .with_context(|| format!("cannot write {}", list.display()))?;
        eprintln!("{}; the list is in {}", skips.summary(), list.display());
    }
    Ok(())
}
