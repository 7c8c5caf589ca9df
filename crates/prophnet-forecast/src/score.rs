//! Scoring a submission against the ground truth of a folder of scenes: the scenes
//! are read a chunk at a time (in parallel) and handed to
//! [`prophnet_metrics::score::SubmissionScorer`], the one scoring loop of the project
//! (also behind Python's `prophnet_metrics.score_submission`). What
//! `prophnet-cli evaluate` runs.

use std::path::Path;

use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::{dataset_of, ObjectCategory, Scenario, SceneFiles};
use prophnet_metrics::score::{ScenarioTruth, Score, ScoreOptions, SubmissionScorer};
use prophnet_metrics::Submission;
use rayon::prelude::*;

use crate::error::{invalid, Result};

/// The ground truth of a track: its positions at the `horizon` steps after the
/// scenario's t0; `None` when the file lacks any of them (a test-split scene).
pub fn future_of(
    scenario: &Scenario,
    track_id: &str,
    horizon: usize,
    path: &Path,
) -> Result<Option<Vec<[f64; 2]>>> {
    let track = scenario
        .track(track_id)
        .ok_or_else(|| invalid(path, format!("track {track_id} is not in the scenario")))?;
    let t0 = scenario
        .current_step()
        .ok_or_else(|| invalid(path, "no row is observed"))?;
    let capacity = scenario.future_capacity(t0);
    if capacity < horizon {
        return Err(invalid(
            path,
            format!(
                "the submission predicts {horizon} steps but the scenario spans {capacity} after t0 = {t0}"
            ),
        ));
    }
    Ok(track.positions_after(t0, horizon))
}

/// The ground truth a benchmark scores in `scenario`: the focal track (single-agent)
/// or every focal and scored track (multi-agent), in the scenario's track order.
pub fn scenario_truth(
    scenario: &Scenario,
    multi_agent: bool,
    horizon: usize,
    path: &Path,
) -> Result<ScenarioTruth> {
    let ids: Vec<&str> = if multi_agent {
        scenario
            .tracks
            .iter()
            .filter(|t| matches!(t.category, ObjectCategory::Scored | ObjectCategory::Focal))
            .map(|t| t.track_id.as_str())
            .collect()
    } else {
        vec![scenario.focal_track_id.as_str()]
    };
    let mut tracks = Vec::with_capacity(ids.len());
    for id in ids {
        tracks.push((id.to_string(), future_of(scenario, id, horizon, path)?));
    }
    Ok(ScenarioTruth {
        scenario_id: scenario.scenario_id.clone(),
        focal_track_id: scenario.focal_track_id.clone(),
        tracks,
    })
}

/// The benchmark horizon of the scenes' dataset (AV2 60, AV1 30).
pub fn horizon_of(scenes: &[SceneFiles]) -> usize {
    dataset_of(scenes).history_and_horizon().1
}

/// Scores `submission` on `scenes` (the dataset's benchmark horizon). With more
/// than one scene an unreadable one is skipped (recorded in `skipped`; its
/// prediction then counts as one without a scenario) unless `on_bad_scene` says
/// fail.
pub fn score_submission(
    scenes: &[SceneFiles],
    submission: &Submission,
    options: ScoreOptions,
    on_bad_scene: OnBadScene,
    skipped: &mut SkipLog,
) -> Result<Score> {
    let horizon = horizon_of(scenes);
    let mut scorer = SubmissionScorer::new(submission, options);
    // Scenes are read a chunk at a time (in parallel): memory does not grow with the split.
    for part in scenes.chunks(256) {
        let loaded: Vec<_> = part.par_iter().map(SceneFiles::load_scenario).collect();
        for (files, result) in part.iter().zip(loaded) {
            let scenario = match result {
                Ok(scenario) => scenario,
                Err(error) if scenes.len() == 1 => return Err(error.into()),
                Err(error) => {
                    skipped.record(&files.scenario, error, on_bad_scene)?;
                    continue;
                }
            };
            let truth = if submission.scenarios.contains_key(&scenario.scenario_id) {
                scenario_truth(&scenario, options.multi_agent, horizon, &files.scenario)?
            } else {
                // Recorded as missing; no ground truth needed.
                ScenarioTruth {
                    scenario_id: scenario.scenario_id.clone(),
                    focal_track_id: scenario.focal_track_id.clone(),
                    tracks: Vec::new(),
                }
            };
            scorer.add(&truth)?;
        }
    }
    Ok(scorer.finish()?)
}
