//! `compare`: models and baselines side by side on the same real scenes — every
//! focal and scored track with a full future, not only the focal one — with
//! bootstrap 95 % intervals. The scorecard of the held-out evaluations
//! (docs/benchmarks.md, "Real roads"): minFDE_1, minFDE_6, MR_6, brier-minFDE_6, the
//! share of the most probable forecast's points inside the drivable area, and each
//! model's minFDE_1 as a ratio to constant velocity's. The intervals resample whole
//! scenes (tracks of one scene are not independent), the same resample for every
//! model, so that the ratios are paired.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::Args;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::{ArgoverseMap, Dataset, TargetSelection};
use prophnet_forecast::{Baseline, Forecaster};
use prophnet_metrics::MetricsAccumulator;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::input::discover;

#[derive(Args)]
pub struct CompareArgs {
    /// A folder of AV2 scenes with their futures (or one scene).
    data: PathBuf,
    /// A model to compare, as NAME=FOLDER (a model or ensemble folder) or `shipped`
    /// (the embedded default model); repeat it. Constant velocity and lane following
    /// are always compared.
    #[arg(long = "model")]
    models: Vec<String>,
    /// Focal tracks only (default: every focal and scored track with a full future).
    #[arg(long)]
    focal_only: bool,
    /// Bootstrap resamples of the scenes.
    #[arg(long, default_value_t = 2000)]
    bootstrap: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// Also list every scored track: its speed at t0 and each model's minFDE_1 and
    /// minFDE_6, the tracks that cost the last --model most against constant
    /// velocity first, and each model's minFDE_1 without its costliest track (how
    /// much of a figure on a few dozen tracks is one track).
    #[arg(long)]
    per_track: bool,
}

/// One scored track's figures for one model.
#[derive(Debug, Clone, Copy, Default)]
struct TrackFigures {
    min_fde_1: f64,
    min_fde_6: f64,
    miss_6: f64,
    brier_min_fde_6: f64,
    /// Share of the most probable trajectory's points inside a drivable area.
    drivable_top1: f64,
}

impl TrackFigures {
    const NAMES: [&'static str; 5] = [
        "minFDE_1",
        "minFDE_6",
        "MR_6",
        "brier-minFDE_6",
        "top-1 points in the drivable area",
    ];
    fn values(&self) -> [f64; 5] {
        [
            self.min_fde_1,
            self.min_fde_6,
            self.miss_6,
            self.brier_min_fde_6,
            self.drivable_top1,
        ]
    }
}

/// Which track a row of figures is: the scene, the track and how it moved at t0.
#[derive(Debug, Clone, Serialize)]
struct TrackLabel {
    scenario_id: String,
    city: Option<String>,
    track_id: String,
    object_type: &'static str,
    /// `focal` or `scored`.
    role: &'static str,
    /// Speed at t0 (m/s).
    speed_t0: f64,
}

/// One scene's scored tracks: who they are and, per track and model (in the
/// forecasters' order), their figures.
struct SceneScores {
    labels: Vec<TrackLabel>,
    figures: Vec<Vec<TrackFigures>>,
}

/// A mean with its bootstrap interval.
#[derive(Debug, Clone, Copy, Serialize)]
struct Estimate {
    mean: f64,
    low: f64,
    high: f64,
}

#[derive(Debug, Serialize)]
struct ModelReport {
    name: String,
    source: String,
    /// By figure name.
    figures: Vec<(String, Estimate)>,
    /// minFDE_1 ÷ constant velocity's minFDE_1 (paired).
    min_fde_1_vs_constant_velocity: Estimate,
}

#[derive(Debug, Serialize)]
struct Report {
    data: String,
    scenes: usize,
    tracks: usize,
    bootstrap: usize,
    models: Vec<ModelReport>,
    /// Per scene, per track, per model (in `models` order): the figures in
    /// [`TrackFigures::NAMES`] order — for pooling several comparisons (e.g. the
    /// leave-one-city-out folds, `scripts/loco-pool.py`) with a bootstrap of their own.
    figure_names: [&'static str; 5],
    per_track: Vec<Vec<Vec<[f64; 5]>>>,
    /// Per scene, per track: which track `per_track`'s row is (same nesting).
    tracks_of_scenes: Vec<Vec<TrackLabel>>,
}

/// Whether `point` lies in one of the map's drivable areas.
fn drivable(map: &ArgoverseMap, point: [f64; 2]) -> bool {
    map.drivable_areas.values().any(|area| {
        let boundary: Vec<[f64; 2]> = area.area_boundary.iter().map(|p| p.xy()).collect();
        prophnet_data::geometry::point_in_polygon(point, &boundary)
    })
}

/// The forecasters to compare: the baselines, then the --model ones.
fn forecasters(args: &CompareArgs, device: &Device) -> Result<Vec<(String, Forecaster)>> {
    let mut list = vec![
        (
            "constant-velocity".to_string(),
            Forecaster::baseline(Baseline::ConstantVelocity, Dataset::Av2, None, device)?,
        ),
        (
            "lane-following".to_string(),
            Forecaster::baseline(Baseline::LaneFollowing, Dataset::Av2, None, device)?,
        ),
    ];
    for entry in &args.models {
        let (name, forecaster) = if entry == "shipped" {
            (
                "shipped".to_string(),
                Forecaster::default_model(Dataset::Av2, device)?,
            )
        } else {
            let Some((name, folder)) = entry.split_once('=') else {
                bail!("--model {entry}: expected NAME=FOLDER or `shipped`");
            };
            let forecaster = Forecaster::load(std::path::Path::new(folder), device)
                .with_context(|| format!("--model {entry}"))?;
            (name.to_string(), forecaster)
        };
        forecaster.check_dataset(Dataset::Av2)?;
        list.push((name, forecaster));
    }
    Ok(list)
}

/// Per scene, per track (those every model forecast with a full future), per
/// model: the figures.
type SceneFigures = Vec<Vec<Vec<TrackFigures>>>;

/// The label of a forecast `track` of `scenario` (with its speed at `t0`).
fn label(
    scenario: &prophnet_data::Scenario,
    track: &prophnet_forecast::TrackForecast,
    t0: Option<usize>,
) -> TrackLabel {
    let speed_t0 = t0
        .and_then(|t| scenario.track(&track.track_id)?.state_at(t).copied())
        .map_or(f64::NAN, |state| state.velocity[0].hypot(state.velocity[1]));
    TrackLabel {
        scenario_id: scenario.scenario_id.clone(),
        city: scenario.city.clone(),
        track_id: track.track_id.clone(),
        object_type: track.object_type.as_str(),
        role: if track.category == prophnet_data::ObjectCategory::Focal {
            "focal"
        } else {
            "scored"
        },
        speed_t0,
    }
}

fn score_scenes(
    args: &CompareArgs,
    forecasters: &[(String, Forecaster)],
) -> Result<(Vec<SceneScores>, usize)> {
    let mut skips = SkipLog::default();
    let (scenes, _) = discover(&args.data, OnBadScene::Skip, &mut skips)?;
    let selection = if args.focal_only {
        TargetSelection::Focal
    } else {
        TargetSelection::FocalAndScored
    };
    let mut per_scene = Vec::new();
    for files in &scenes {
        let scenario = files.load_scenario()?;
        let map = files.load_map()?;
        let t0 = scenario.current_step();
        let mut by_track: std::collections::BTreeMap<
            String,
            (TrackLabel, Vec<Option<TrackFigures>>),
        > = Default::default();
        for (index, (name, forecaster)) in forecasters.iter().enumerate() {
            let forecast = forecaster
                .forecast_scenario(&scenario, &map, &selection)
                .with_context(|| format!("{name} on {}", files.scenario.display()))?;
            let mut accumulator = MetricsAccumulator::new(&[1, 6]);
            let metrics = forecast.score(&mut accumulator)?;
            for (track, metrics) in forecast.tracks.iter().zip(metrics) {
                let Some(metrics) = metrics else { continue };
                let top1 = &track.map_frame.trajectories[0];
                let inside = top1.iter().filter(|p| drivable(&map, **p)).count();
                let figures = TrackFigures {
                    min_fde_1: metrics[0].min_fde,
                    min_fde_6: metrics[1].min_fde,
                    miss_6: f64::from(u8::from(metrics[1].miss)),
                    brier_min_fde_6: metrics[1].brier_min_fde,
                    drivable_top1: inside as f64 / top1.len().max(1) as f64,
                };
                by_track
                    .entry(track.track_id.clone())
                    .or_insert_with(|| (label(&scenario, track, t0), vec![None; forecasters.len()]))
                    .1[index] = Some(figures);
            }
        }
        let (labels, figures): (Vec<TrackLabel>, Vec<Vec<TrackFigures>>) = by_track
            .into_values()
            .filter_map(|(label, models)| {
                Some((label, models.into_iter().collect::<Option<Vec<_>>>()?))
            })
            .unzip();
        if !figures.is_empty() {
            per_scene.push(SceneScores { labels, figures });
        }
    }
    if !skips.is_empty() {
        eprintln!("{}", skips.summary());
    }
    let total = per_scene.iter().map(|scene| scene.figures.len()).sum();
    if total == 0 {
        bail!(
            "{}: no focal or scored track with a full future to score",
            args.data.display()
        );
    }
    Ok((per_scene, total))
}

/// Means per model and figure over the tracks of the scenes `picked` (indices).
fn means(per_scene: &SceneFigures, picked: &[usize], models: usize) -> Vec<[f64; 5]> {
    let mut sums = vec![[0.0; 5]; models];
    let mut count = 0usize;
    for &scene in picked {
        for track in &per_scene[scene] {
            count += 1;
            for (model, figures) in track.iter().enumerate() {
                for (sum, value) in sums[model].iter_mut().zip(figures.values()) {
                    *sum += value;
                }
            }
        }
    }
    for model in &mut sums {
        model.iter_mut().for_each(|v| *v /= count.max(1) as f64);
    }
    sums
}

fn interval(mut samples: Vec<f64>, mean: f64) -> Estimate {
    samples.sort_by(f64::total_cmp);
    let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
    Estimate {
        mean,
        low: at(0.025),
        high: at(0.975),
    }
}

pub fn compare(args: CompareArgs) -> Result<()> {
    let device = Device::Cpu;
    let forecasters = forecasters(&args, &device)?;
    let (scored, tracks) = score_scenes(&args, &forecasters)?;
    let (tracks_of_scenes, per_scene): (Vec<Vec<TrackLabel>>, SceneFigures) =
        scored.into_iter().map(|s| (s.labels, s.figures)).unzip();
    let models = forecasters.len();
    let all: Vec<usize> = (0..per_scene.len()).collect();
    let point = means(&per_scene, &all, models);
    let mut rng = StdRng::seed_from_u64(29);
    let replicates: Vec<Vec<[f64; 5]>> = (0..args.bootstrap.max(1))
        .map(|_| {
            let picked: Vec<usize> = (0..per_scene.len())
                .map(|_| rng.random_range(0..per_scene.len()))
                .collect();
            means(&per_scene, &picked, models)
        })
        .collect();
    let report = Report {
        data: args.data.display().to_string(),
        scenes: per_scene.len(),
        tracks,
        bootstrap: args.bootstrap,
        models: forecasters
            .iter()
            .enumerate()
            .map(|(model, (name, forecaster))| ModelReport {
                name: name.clone(),
                source: forecaster.describe(),
                figures: TrackFigures::NAMES
                    .iter()
                    .enumerate()
                    .map(|(figure, figure_name)| {
                        let samples = replicates.iter().map(|r| r[model][figure]).collect();
                        (
                            figure_name.to_string(),
                            interval(samples, point[model][figure]),
                        )
                    })
                    .collect(),
                min_fde_1_vs_constant_velocity: interval(
                    replicates
                        .iter()
                        .map(|r| r[model][0] / r[0][0].max(1e-9))
                        .collect(),
                    point[model][0] / point[0][0].max(1e-9),
                ),
            })
            .collect(),
        figure_names: TrackFigures::NAMES,
        per_track: per_scene
            .iter()
            .map(|tracks| {
                tracks
                    .iter()
                    .map(|models| models.iter().map(TrackFigures::values).collect())
                    .collect()
            })
            .collect(),
        tracks_of_scenes,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!(
        "{}: {} tracks with a full future in {} scenes; 95 % intervals from {} bootstrap resamples of the scenes",
        report.data, report.tracks, report.scenes, report.bootstrap
    );
    print!("  {:<20}", "model");
    for name in TrackFigures::NAMES {
        print!("  {name:>22}");
    }
    println!("  {:>22}", "minFDE_1 / CV");
    for model in &report.models {
        print!("  {:<20}", model.name);
        let cell = |e: &Estimate| format!("{:.2} [{:.2}, {:.2}]", e.mean, e.low, e.high);
        for (_, estimate) in &model.figures {
            print!("  {:>22}", cell(estimate));
        }
        println!("  {:>22}", cell(&model.min_fde_1_vs_constant_velocity));
    }
    if args.per_track {
        print_per_track(&report);
    }
    Ok(())
}

/// One scored track of the report: its label and per model its figures.
struct TrackRow<'a> {
    label: &'a TrackLabel,
    figures: &'a [[f64; 5]],
}

/// What `row` costs `model` against constant velocity (model 0) in minFDE_1 (m).
fn cost(row: &TrackRow, model: usize) -> f64 {
    row.figures[model][0] - row.figures[0][0]
}

/// The rows, the tracks that cost `model` most against constant velocity first.
fn rows_by_cost(report: &Report, model: usize) -> Vec<TrackRow<'_>> {
    let mut rows: Vec<TrackRow> = report
        .tracks_of_scenes
        .iter()
        .zip(&report.per_track)
        .flat_map(|(labels, tracks)| {
            labels.iter().zip(tracks).map(|(label, figures)| TrackRow {
                label,
                figures: figures.as_slice(),
            })
        })
        .collect();
    rows.sort_by(|a, b| cost(b, model).total_cmp(&cost(a, model)));
    rows
}

/// minFDE_1 of `model` and of constant velocity over `rows` without the one track
/// that costs `model` most against constant velocity: (model, constant velocity,
/// that track).
fn without_costliest<'a>(
    rows: &[TrackRow<'a>],
    model: usize,
) -> Option<(f64, f64, &'a TrackLabel)> {
    let worst =
        (0..rows.len()).max_by(|&a, &b| cost(&rows[a], model).total_cmp(&cost(&rows[b], model)))?;
    let count = rows.len() - 1;
    let sum_without = |m: usize| -> f64 {
        let all: f64 = rows.iter().map(|row| row.figures[m][0]).sum();
        all - rows[worst].figures[m][0]
    };
    (count > 0).then(|| {
        (
            sum_without(model) / count as f64,
            sum_without(0) / count as f64,
            rows[worst].label,
        )
    })
}

fn print_per_track(report: &Report) {
    let last_model = report.models.len() - 1;
    println!(
        "\nper track (minFDE_1 / minFDE_6 in m), the tracks that cost {} most against constant velocity first:",
        report.models[last_model].name
    );
    print!(
        "  {:<10} {:<10} {:<13} {:<6} {:>6}",
        "scene", "track", "type", "role", "v0"
    );
    for model in &report.models {
        print!("  {:>18}", model.name);
    }
    println!();
    let rows = rows_by_cost(report, last_model);
    for row in &rows {
        let label = row.label;
        let scene: String = label.scenario_id.chars().take(8).collect();
        print!(
            "  {:<10} {:<10} {:<13} {:<6} {:>6.1}",
            scene, label.track_id, label.object_type, label.role, label.speed_t0
        );
        for figures in row.figures {
            print!("  {:>18}", format!("{:.2} / {:.2}", figures[0], figures[1]));
        }
        println!();
    }
    for (model, entry) in report.models.iter().enumerate().skip(1) {
        if let Some((without, cv, worst)) = without_costliest(&rows, model) {
            println!(
                "  {}: minFDE_1 {:.2} vs constant velocity's {:.2}; without its costliest track ({} {}) {:.2} vs {:.2} ({:.2}×)",
                entry.name,
                entry.figures[0].1.mean,
                report.models[0].figures[0].1.mean,
                worst.scenario_id.chars().take(8).collect::<String>(),
                worst.track_id,
                without,
                cv,
                without / cv.max(1e-9)
            );
        }
    }
}
