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

fn score_scenes(
    args: &CompareArgs,
    forecasters: &[(String, Forecaster)],
) -> Result<(SceneFigures, usize)> {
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
        let mut by_track: std::collections::BTreeMap<String, Vec<Option<TrackFigures>>> =
            Default::default();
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
                    .or_insert_with(|| vec![None; forecasters.len()])[index] = Some(figures);
            }
        }
        let tracks: Vec<Vec<TrackFigures>> = by_track
            .into_values()
            .filter_map(|models| models.into_iter().collect::<Option<Vec<_>>>())
            .collect();
        if !tracks.is_empty() {
            per_scene.push(tracks);
        }
    }
    if !skips.is_empty() {
        eprintln!("{}", skips.summary());
    }
    let total = per_scene.iter().map(Vec::len).sum();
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
    let (per_scene, tracks) = score_scenes(&args, &forecasters)?;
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
    Ok(())
}
