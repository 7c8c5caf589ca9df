//! Scoring a whole submission against the ground truth, scenario by scenario: the
//! loop behind `prophnet-cli evaluate`, the forecasting library's
//! `score_submission` and Python's `prophnet_metrics.score_submission`.
//!
//! The ground truth of a scenario is a [`ScenarioTruth`]: its focal track and its
//! scored tracks with their futures (`None` where the file lacks a step: a
//! test-split scene). Scenarios are added one at a time ([`SubmissionScorer::add`]),
//! so memory holds the submission and the sums, however many scenarios there are.
//!
//! # Examples
//! ```
//! use prophnet_metrics::score::{ScenarioTruth, ScoreOptions, SubmissionScorer};
//! use prophnet_metrics::{Submission, TrackPrediction};
//! let truth: Vec<[f64; 2]> = (1..=3).map(|i| [i as f64, 0.0]).collect();
//! let mut submission = Submission::default();
//! submission.insert("s1", "focal", TrackPrediction {
//!     trajectories: vec![truth.iter().map(|p| [p[0], 1.0]).collect()],
//!     probabilities: vec![1.0],
//! });
//! let mut scorer = SubmissionScorer::new(&submission, ScoreOptions::default());
//! scorer.add(&ScenarioTruth {
//!     scenario_id: "s1".into(),
//!     focal_track_id: "focal".into(),
//!     tracks: vec![("focal".into(), Some(truth))],
//! }).unwrap();
//! let score = scorer.finish().unwrap();
//! assert_eq!(score.single.as_ref().unwrap().by_k[&6].min_fde, 1.0);
//! ```

use std::collections::BTreeSet;

use crate::accumulate::{DatasetMetrics, MetricsAccumulator};
use crate::error::MetricsError;
use crate::joint::{joint_metrics, JointAccumulator, JointMetrics};
use crate::submission::Submission;

/// The ground truth of one scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioTruth {
    pub scenario_id: String,
    pub focal_track_id: String,
    /// The focal and scored tracks (the multi-agent benchmark scores them all; the
    /// single-agent one the focal track), each with its future over the horizon, or
    /// `None` when the file does not hold every step of it.
    pub tracks: Vec<(String, Option<Vec<[f64; 2]>>)>,
}

/// What is scored, and how strictly.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ScoreOptions {
    /// The multi-agent benchmark (focal + scored tracks, joint worlds); otherwise the
    /// single-agent one (the focal track of every scenario).
    pub multi_agent: bool,
    /// Skip scenarios without a prediction and predictions without a scenario
    /// instead of failing.
    pub allow_missing: bool,
}

/// The outcome of scoring a submission.
#[derive(Debug, Clone, PartialEq)]
pub struct Score {
    /// Single-agent metrics at k = 1 and 6 (`None` in multi-agent mode).
    pub single: Option<DatasetMetrics>,
    /// Multi-agent metrics at k = 1 and 6 and the number of scenarios (multi-agent mode).
    pub joint: Option<JointScore>,
    /// Scenarios seen (added to the scorer).
    pub scenarios: usize,
    /// Scenarios that were scored.
    pub scored: usize,
    /// Scenarios without ground truth over the horizon (test split), e.g. the first.
    pub without_truth: Vec<String>,
    /// Scenarios without a prediction (allowed with `allow_missing`).
    pub missing: Vec<String>,
    /// Predicted scenarios that were never added (allowed with `allow_missing`).
    pub extra: Vec<String>,
}

/// The multi-agent benchmark's figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointScore {
    pub at_1: JointMetrics,
    pub at_6: JointMetrics,
    pub count: usize,
}

/// Scores scenarios of a submission one at a time.
pub struct SubmissionScorer<'a> {
    submission: &'a Submission,
    options: ScoreOptions,
    seen: BTreeSet<String>,
    missing: Vec<String>,
    without_truth: Vec<String>,
    single: MetricsAccumulator,
    joint_6: JointAccumulator,
    joint_1: JointAccumulator,
}

impl<'a> SubmissionScorer<'a> {
    pub fn new(submission: &'a Submission, options: ScoreOptions) -> Self {
        Self {
            submission,
            options,
            seen: BTreeSet::new(),
            missing: Vec::new(),
            without_truth: Vec::new(),
            single: MetricsAccumulator::new(&[1, 6]),
            joint_6: JointAccumulator::default(),
            joint_1: JointAccumulator::default(),
        }
    }

    /// Scores one scenario. A track the benchmark scores without a prediction is an
    /// error naming the scenario and the track.
    pub fn add(&mut self, truth: &ScenarioTruth) -> Result<(), MetricsError> {
        let id = &truth.scenario_id;
        self.seen.insert(id.clone());
        let Some(prediction) = self.submission.scenarios.get(id) else {
            self.missing.push(id.clone());
            return Ok(());
        };
        let predicted = |track_id: &str| {
            prediction.tracks.get(track_id).ok_or_else(|| {
                MetricsError::invalid(
                    format!("scenario {id}"),
                    format!("track {track_id} has no prediction"),
                )
            })
        };
        if self.options.multi_agent {
            let mut agents = Vec::with_capacity(truth.tracks.len());
            let mut futures = Vec::with_capacity(truth.tracks.len());
            let mut probabilities = None;
            let mut complete = true;
            for (track_id, future) in &truth.tracks {
                let track = predicted(track_id)?;
                match future {
                    Some(future) => futures.push(future.clone()),
                    None => complete = false,
                }
                agents.push(track.trajectories.clone());
                probabilities = Some(track.probabilities.clone());
            }
            if !complete {
                self.without_truth.push(id.clone());
                return Ok(());
            }
            let probabilities = probabilities.unwrap_or_default();
            self.joint_6
                .update(joint_metrics(&agents, &probabilities, &futures, 6, id)?);
            self.joint_1
                .update(joint_metrics(&agents, &probabilities, &futures, 1, id)?);
        } else {
            let focal = &truth.focal_track_id;
            let track = prediction.tracks.get(focal).ok_or_else(|| {
                MetricsError::invalid(
                    format!("scenario {id}"),
                    format!("no prediction for its focal track {focal}"),
                )
            })?;
            let future = truth
                .tracks
                .iter()
                .find(|(track_id, _)| track_id == focal)
                .and_then(|(_, future)| future.as_ref());
            let Some(future) = future else {
                self.without_truth.push(id.clone());
                return Ok(());
            };
            self.single
                .update(&track.trajectories, &track.probabilities, future, id)?;
        }
        Ok(())
    }

    /// The figures over the scenarios added. Fails when scenarios lack a prediction
    /// or predictions lack a scenario (unless allowed), and when nothing could be
    /// scored.
    pub fn finish(self) -> Result<Score, MetricsError> {
        let extra: Vec<String> = self
            .submission
            .scenarios
            .keys()
            .filter(|id| !self.seen.contains(id.as_str()))
            .cloned()
            .collect();
        if !self.options.allow_missing && (!extra.is_empty() || !self.missing.is_empty()) {
            return Err(MetricsError::Incomplete {
                message: format!(
                    "{} scenario(s) have no prediction{}; {} predicted scenario(s) are not in the data{}",
                    self.missing.len(),
                    self.missing
                        .first()
                        .map(|m| format!(" (e.g. {m})"))
                        .unwrap_or_default(),
                    extra.len(),
                    extra.first().map(|m| format!(" (e.g. {m})")).unwrap_or_default()
                ),
            });
        }
        let scenarios = self.seen.len();
        let scored = scenarios - self.missing.len() - self.without_truth.len();
        if scored == 0 {
            return Err(MetricsError::NothingScored {
                message: format!(
                    "no scenario can be scored: {} of {scenarios} have no ground truth over the horizon (test split){}",
                    self.without_truth.len(),
                    self.without_truth
                        .first()
                        .map(|m| format!(", e.g. {m}"))
                        .unwrap_or_default()
                ),
            });
        }
        let (single, joint) = if self.options.multi_agent {
            let (at_6, count) = self.joint_6.compute();
            let (at_1, _) = self.joint_1.compute();
            (None, Some(JointScore { at_1, at_6, count }))
        } else {
            (Some(self.single.compute()), None)
        };
        Ok(Score {
            single,
            joint,
            scenarios,
            scored,
            without_truth: self.without_truth,
            missing: self.missing,
            extra,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TrackPrediction;

    fn line(offset: f64) -> Vec<[f64; 2]> {
        (1..=4).map(|i| [i as f64, offset]).collect()
    }

    fn truth(id: &str, tracks: &[(&str, Option<f64>)]) -> ScenarioTruth {
        ScenarioTruth {
            scenario_id: id.into(),
            focal_track_id: tracks[0].0.into(),
            tracks: tracks
                .iter()
                .map(|(t, offset)| (t.to_string(), offset.map(line)))
                .collect(),
        }
    }

    fn submission() -> Submission {
        let mut submission = Submission::default();
        for (scenario, track, offset) in [("a", "f", 1.0), ("a", "s", 3.0), ("b", "f", 0.5)] {
            submission.insert(
                scenario,
                track,
                TrackPrediction {
                    trajectories: vec![line(offset)],
                    probabilities: vec![1.0],
                },
            );
        }
        submission
    }

    #[test]
    fn single_agent_scores_focal_tracks_and_skips_scenes_without_truth() {
        let submission = submission();
        let mut scorer = SubmissionScorer::new(&submission, ScoreOptions::default());
        scorer
            .add(&truth("a", &[("f", Some(0.0)), ("s", Some(0.0))]))
            .unwrap();
        scorer.add(&truth("b", &[("f", None)])).unwrap();
        let score = scorer.finish().unwrap();
        assert_eq!((score.scenarios, score.scored), (2, 1));
        assert_eq!(score.without_truth, ["b"]);
        assert_eq!(score.single.unwrap().by_k[&6].min_fde, 1.0);
    }

    #[test]
    fn multi_agent_scores_every_track_of_a_world() {
        let submission = submission();
        let options = ScoreOptions {
            multi_agent: true,
            allow_missing: true,
        };
        let mut scorer = SubmissionScorer::new(&submission, options);
        scorer
            .add(&truth("a", &[("f", Some(0.0)), ("s", Some(0.0))]))
            .unwrap();
        let score = scorer.finish().unwrap();
        let joint = score.joint.unwrap();
        assert_eq!(joint.count, 1);
        assert_eq!(joint.at_6.avg_min_fde, 2.0);
        assert_eq!(joint.at_6.actor_miss_rate, 0.5);
        assert_eq!(score.extra, ["b"]);
    }

    #[test]
    fn missing_predictions_and_tracks_are_errors_unless_allowed() {
        let submission = submission();
        let mut scorer = SubmissionScorer::new(&submission, ScoreOptions::default());
        scorer.add(&truth("a", &[("f", Some(0.0))])).unwrap();
        let error = scorer.finish().unwrap_err().to_string();
        assert!(
            error.contains("1 predicted scenario(s) are not in the data (e.g. b)"),
            "{error}"
        );
        let multi = ScoreOptions {
            multi_agent: true,
            allow_missing: false,
        };
        let mut scorer = SubmissionScorer::new(&submission, multi);
        let error = scorer
            .add(&truth("b", &[("f", Some(0.0)), ("x", Some(0.0))]))
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("scenario b: track x has no prediction"),
            "{error}"
        );
    }
}
