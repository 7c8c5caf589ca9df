//! What a model's training targets covered — their object types and their speed at t0 —
//! so that prediction can say when an input lies outside it (`training_coverage.json`
//! beside a model's `config.json`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::features::AgentSample;

/// The file beside a model's `config.json` that holds its [`TrainingCoverage`].
pub const COVERAGE_FILE: &str = "training_coverage.json";

/// Width of one speed bin, m/s.
const SPEED_BIN: f32 = 1.0;
/// Speed bins; the last one is open-ended.
const SPEED_BINS: usize = 60;

/// Summary of the training targets of a model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingCoverage {
    /// What the targets came from, in words (e.g. "synthetic AV2-format scenes").
    pub source: String,
    /// Number of training targets.
    pub samples: u64,
    /// Targets per object type (the dataset's names: `vehicle`, `pedestrian`, …).
    pub target_types: BTreeMap<String, u64>,
    /// The fastest target at t0, m/s.
    pub max_speed: f32,
    /// Targets per 1 m/s bin of speed at t0 (the last bin holds everything faster).
    pub speed_histogram: Vec<u64>,
}

/// The target's speed at t0 (its last observed history step), m/s; None when t0 is
/// not observed.
pub fn target_speed(sample: &AgentSample) -> Option<f32> {
    let steps = sample.history_mask.len();
    if steps == 0 || sample.history_mask[steps - 1] == 0 || sample.history.len() < steps * 6 {
        return None;
    }
    let row = &sample.history[(steps - 1) * 6..steps * 6];
    Some(row[2].hypot(row[3]))
}

impl TrainingCoverage {
    /// An empty summary for targets from `source`.
    pub fn new(source: impl Into<String>) -> Self {
        Self {
            source: source.into(),
            samples: 0,
            target_types: BTreeMap::new(),
            max_speed: 0.0,
            speed_histogram: vec![0; SPEED_BINS],
        }
    }

    /// Counts one training target.
    pub fn add(&mut self, sample: &AgentSample) {
        self.samples += 1;
        *self
            .target_types
            .entry(sample.meta.object_type.as_str().to_string())
            .or_default() += 1;
        if let Some(speed) = target_speed(sample).filter(|s| s.is_finite()) {
            self.max_speed = self.max_speed.max(speed);
            let bin = ((speed / SPEED_BIN) as usize).min(self.speed_histogram.len().max(1) - 1);
            if let Some(count) = self.speed_histogram.get_mut(bin) {
                *count += 1;
            }
        }
    }

    /// The speed below which a share `q` of the targets with a known speed lie (upper
    /// edge of the bin that reaches it; `max_speed` in the open-ended last bin).
    pub fn speed_quantile(&self, q: f64) -> f32 {
        let total: u64 = self.speed_histogram.iter().sum();
        let mut seen = 0u64;
        for (bin, &count) in self.speed_histogram.iter().enumerate() {
            seen += count;
            if total > 0 && seen as f64 >= q * total as f64 {
                // The open-ended last bin has no upper edge.
                return if bin + 1 == self.speed_histogram.len() {
                    self.max_speed
                } else {
                    ((bin + 1) as f32 * SPEED_BIN).min(self.max_speed)
                };
            }
        }
        self.max_speed
    }

    /// Why `sample` lies outside what the model was trained on, or None: a target
    /// type that never was a training target, or a speed at t0 above the fastest
    /// training target by more than 1 m/s.
    pub fn outside(&self, sample: &AgentSample) -> Option<String> {
        let kind = sample.meta.object_type.as_str();
        if self.target_types.get(kind).copied().unwrap_or(0) == 0 {
            let seen: Vec<&str> = self.target_types.keys().map(String::as_str).collect();
            return Some(format!(
                "a {kind} target; the model's training targets were {}",
                seen.join(", ")
            ));
        }
        match target_speed(sample) {
            Some(speed) if speed > self.max_speed + 1.0 => Some(format!(
                "{speed:.1} m/s at t0; the fastest training target was {:.1} m/s",
                self.max_speed
            )),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::SampleMeta;
    use crate::scenario::{ObjectCategory, ObjectType};

    fn sample(kind: ObjectType, speed: f32) -> AgentSample {
        let steps = 3;
        let mut history = vec![0f32; steps * 6];
        history[(steps - 1) * 6 + 2] = speed * 0.6;
        history[(steps - 1) * 6 + 3] = speed * 0.8;
        AgentSample {
            meta: SampleMeta {
                scenario_id: "s".into(),
                track_id: "t".into(),
                object_type: kind,
                category: ObjectCategory::Focal,
                origin: [0.0, 0.0],
                heading: 0.0,
            },
            history,
            history_mask: vec![1; steps],
            neighbors: vec![],
            neighbor_mask: vec![],
            neighbor_types: vec![],
            polylines: vec![],
            polyline_kinds: vec![],
            polyline_lane_types: vec![],
            polyline_marks: vec![],
            polyline_intersections: vec![],
            polyline_points: vec![],
            future: vec![],
            future_mask: vec![],
        }
    }

    #[test]
    fn counts_types_and_speeds_and_flags_what_it_never_saw() {
        let mut coverage = TrainingCoverage::new("test scenes");
        for speed in [0.0, 2.5, 8.0, 12.2, 12.9] {
            coverage.add(&sample(ObjectType::Vehicle, speed));
        }
        assert_eq!(coverage.samples, 5);
        assert_eq!(coverage.target_types["vehicle"], 5);
        assert!((coverage.max_speed - 12.9).abs() < 1e-4);
        assert_eq!(coverage.speed_histogram[12], 2);
        assert_eq!(coverage.speed_quantile(0.5), 9.0);
        assert!((coverage.speed_quantile(1.0) - 12.9).abs() < 1e-4);
        assert_eq!(coverage.outside(&sample(ObjectType::Vehicle, 13.5)), None);
        let fast = coverage
            .outside(&sample(ObjectType::Vehicle, 20.0))
            .unwrap();
        assert!(
            fast.contains("20.0 m/s") && fast.contains("12.9 m/s"),
            "{fast}"
        );
        let walker = coverage
            .outside(&sample(ObjectType::Pedestrian, 1.0))
            .unwrap();
        assert!(
            walker.contains("pedestrian") && walker.contains("vehicle"),
            "{walker}"
        );
        // The summary survives JSON.
        let json = serde_json::to_string(&coverage).unwrap();
        assert_eq!(
            serde_json::from_str::<TrainingCoverage>(&json).unwrap(),
            coverage
        );
    }
}
