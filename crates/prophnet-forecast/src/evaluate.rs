//! The metrics of a forecaster on featurized samples, in memory or streamed over a
//! (cached) split: what training's validation runs. Metrics are computed in each
//! agent's frame, which leaves every one of them unchanged.

use prophnet_data::dataset::SplitDataset;
use prophnet_data::AgentSample;
use prophnet_metrics::{DatasetMetrics, MetricsAccumulator};

use crate::error::{ForecastError, Result};
use crate::forecaster::Forecaster;
use crate::scene::{ground_truth, to_f64};

impl Forecaster {
    /// minADE / minFDE / MR / brier-minFDE at k = 1 and 6 over the samples that have
    /// a complete future.
    pub fn evaluate_samples(
        &self,
        samples: &[AgentSample],
        batch_size: usize,
    ) -> Result<DatasetMetrics> {
        let mut accumulator = MetricsAccumulator::new(&[1, 6]);
        self.accumulate(samples, batch_size, &mut accumulator)?;
        Ok(accumulator.compute())
    }

    /// The same metrics over a whole split, streamed: scenes are read (from the
    /// cache) a few batches at a time, so memory does not grow with the split.
    pub fn evaluate_split(
        &self,
        split: &SplitDataset,
        batch_size: usize,
    ) -> Result<DatasetMetrics> {
        let mut accumulator = MetricsAccumulator::new(&[1, 6]);
        let chunk = batch_size.max(1) * 4;
        split.for_each_chunk::<ForecastError>(chunk, &mut |_, loaded| {
            let samples: Vec<AgentSample> = loaded.into_iter().flatten().collect();
            self.accumulate(&samples, batch_size, &mut accumulator)
        })?;
        Ok(accumulator.compute())
    }

    fn accumulate(
        &self,
        samples: &[AgentSample],
        batch_size: usize,
        accumulator: &mut MetricsAccumulator,
    ) -> Result<()> {
        let complete: Vec<AgentSample> = samples
            .iter()
            .filter(|s| s.future_mask.iter().all(|m| *m == 1))
            .cloned()
            .collect();
        if complete.is_empty() {
            return Ok(());
        }
        let predictions = self.forecast_samples(&complete, batch_size)?;
        for (sample, prediction) in complete.iter().zip(&predictions) {
            let truth = ground_truth(sample).expect("a complete future");
            let trajectories: Vec<Vec<[f64; 2]>> =
                prediction.trajectories.iter().map(|t| to_f64(t)).collect();
            let probabilities: Vec<f64> = prediction
                .probabilities
                .iter()
                .map(|p| f64::from(*p))
                .collect();
            let context = format!(
                "scenario {}, track {}",
                sample.meta.scenario_id, sample.meta.track_id
            );
            accumulator.update(&trajectories, &probabilities, &truth, &context)?;
        }
        Ok(())
    }
}
