//! Forecasting a whole split, streamed: scenes are featurized a chunk at a time in
//! parallel, forecast in batches, scored where they hold a future, and handed to the
//! caller scene by scene (to write a submission, draw, print), so memory holds one
//! chunk however large the split. What `prophnet-cli predict` runs.

use prophnet_data::dataset::featurize_files;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::{AgentSample, SceneFiles, TargetSelection};
use prophnet_metrics::{AgentMetrics, DatasetMetrics, MetricsAccumulator};
use rayon::prelude::*;

use crate::error::{ForecastError, Result};
use crate::forecaster::Forecaster;
use crate::scene::{track_forecast, ScenarioForecast};

/// How a split is forecast.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitOptions {
    /// Which targets: the focal track, or every scored one too.
    pub selection: TargetSelection,
    /// Samples per network pass; a chunk of 4 × this many scenes is featurized at once.
    pub batch_size: usize,
    /// A bad scene is skipped and reported (default) or fatal. A single scene's
    /// error is always returned.
    pub on_bad_scene: OnBadScene,
}

impl Default for SplitOptions {
    fn default() -> Self {
        Self {
            selection: TargetSelection::Focal,
            batch_size: 64,
            on_bad_scene: OnBadScene::Skip,
        }
    }
}

/// A target outside what the model was trained on.
#[derive(Debug, Clone, PartialEq)]
pub struct OutsideCoverage {
    pub scenario_id: String,
    pub track_id: String,
    /// Why (an object type never trained on, a speed above the fastest target).
    pub why: String,
}

/// What forecasting a split did.
#[derive(Debug, Clone, Default)]
pub struct SplitReport {
    /// Scenes forecast.
    pub scenes: usize,
    /// Targets forecast, and those without a complete future (not scored).
    pub agents: usize,
    pub agents_without_future: usize,
    /// The metrics at k = 1 and 6 over the targets with a complete future.
    pub metrics: DatasetMetrics,
    /// Scenes skipped, with their errors.
    pub skipped: SkipLog,
    /// Targets outside the model's training coverage: how many, and the first five.
    pub outside_count: usize,
    pub outside: Vec<OutsideCoverage>,
}

/// One forecast scene as the caller receives it.
pub struct SceneResult<'a> {
    pub files: &'a SceneFiles,
    pub forecast: ScenarioForecast,
    /// Each track's metrics at k = 1 and 6, `None` without a complete future.
    pub metrics: Vec<Option<Vec<AgentMetrics>>>,
}

impl Forecaster {
    /// Forecasts every scene of `scenes`; `on_scene` receives them in order. With
    /// more than one scene a bad one is skipped (and recorded in the report) unless
    /// `options.on_bad_scene` says fail; a single scene's error is returned.
    /// `skipped` starts the report's skip log (e.g. with the scenes discovery
    /// found unusable). `on_scene`'s errors stop the work and are returned as they are.
    pub fn forecast_split<E: From<ForecastError>>(
        &self,
        scenes: &[SceneFiles],
        options: &SplitOptions,
        skipped: SkipLog,
        on_scene: &mut dyn FnMut(SceneResult<'_>) -> Result<(), E>,
    ) -> Result<SplitReport, E> {
        let many = scenes.len() > 1 || !skipped.is_empty();
        let mut report = SplitReport {
            skipped,
            ..SplitReport::default()
        };
        let mut accumulator = MetricsAccumulator::new(&[1, 6]);
        let bar = if many {
            crate::progress::bar(scenes.len(), "predict")
        } else {
            indicatif::ProgressBar::hidden()
        };
        let features = self.features();
        let chunk = options.batch_size.max(1) * 4;
        for part in scenes.chunks(chunk) {
            let results: Vec<_> = part
                .par_iter()
                .map(|files| {
                    let samples = featurize_files(files, &options.selection, features);
                    bar.inc(1);
                    samples
                })
                .collect();
            let mut featurized: Vec<(&SceneFiles, Vec<AgentSample>)> =
                Vec::with_capacity(part.len());
            for (files, result) in part.iter().zip(results) {
                match result {
                    Ok(samples) => featurized.push((files, samples)),
                    Err(error) if !many => return Err(ForecastError::from(error).into()),
                    Err(error) => report
                        .skipped
                        .record(&files.scenario, error, options.on_bad_scene)
                        .map_err(ForecastError::from)?,
                }
            }
            let chunk_samples: Vec<AgentSample> = featurized
                .iter()
                .flat_map(|(_, samples)| samples.iter().cloned())
                .collect();
            if let Some(coverage) = self.coverage() {
                for sample in &chunk_samples {
                    if let Some(why) = coverage.outside(sample) {
                        report.outside_count += 1;
                        if report.outside.len() < 5 {
                            report.outside.push(OutsideCoverage {
                                scenario_id: sample.meta.scenario_id.clone(),
                                track_id: sample.meta.track_id.clone(),
                                why,
                            });
                        }
                    }
                }
            }
            let predictions = self.forecast_samples(&chunk_samples, options.batch_size)?;
            if predictions.len() != chunk_samples.len() {
                return Err(ForecastError::Request(
                    "the model returned too few predictions".into(),
                )
                .into());
            }
            let mut next = predictions.into_iter();
            for (files, samples) in featurized {
                let tracks: Vec<_> = samples
                    .iter()
                    .zip(next.by_ref())
                    .map(|(sample, prediction)| track_forecast(sample, prediction))
                    .collect();
                let forecast = ScenarioForecast {
                    scenario_id: samples
                        .first()
                        .map(|s| s.meta.scenario_id.clone())
                        .unwrap_or_default(),
                    tracks,
                };
                let metrics = forecast.score(&mut accumulator)?;
                report.agents += forecast.tracks.len();
                report.agents_without_future += metrics.iter().filter(|m| m.is_none()).count();
                report.scenes += 1;
                on_scene(SceneResult {
                    files,
                    forecast,
                    metrics,
                })?;
            }
        }
        bar.finish_and_clear();
        report.metrics = accumulator.compute();
        Ok(report)
    }
}
