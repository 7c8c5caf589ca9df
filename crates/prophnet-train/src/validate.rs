//! Validation: predictions for featurized samples and the AV2 metrics on them
//! (computed in each agent's frame, which leaves every metric unchanged), over
//! samples in memory or streamed over a split.

use candle_core::Device;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::{AgentSample, Batch};
use prophnet_metrics::{DatasetMetrics, MetricsAccumulator};
use prophnet_model::{AgentPrediction, ProphNet};

use crate::error::TrainError;

/// Runs the model over samples in batches of `batch_size`.
pub fn predictions_for_samples(
    model: &ProphNet,
    samples: &[AgentSample],
    batch_size: usize,
    device: &Device,
) -> Result<Vec<AgentPrediction>, TrainError> {
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(batch_size.max(1)) {
        let batch = Batch::collate(chunk, &model.config.features, device)?;
        out.extend(model.predict(&batch)?);
    }
    Ok(out)
}

/// minADE / minFDE / MR / brier-minFDE at k = 1 and 6 over the samples that have a
/// complete future.
pub fn evaluate_samples(
    model: &ProphNet,
    samples: &[AgentSample],
    batch_size: usize,
    device: &Device,
) -> Result<DatasetMetrics, TrainError> {
    let mut accumulator = MetricsAccumulator::new(&[1, 6]);
    accumulate(model, samples, batch_size, device, &mut accumulator)?;
    Ok(accumulator.compute())
}

/// The same metrics over a whole split, streamed: scenes are read (from the cache)
/// a few batches at a time, so memory does not grow with the split.
pub fn evaluate_dataset(
    model: &ProphNet,
    dataset: &SplitDataset,
    batch_size: usize,
    device: &Device,
) -> Result<DatasetMetrics, TrainError> {
    let mut accumulator = MetricsAccumulator::new(&[1, 6]);
    let chunk = batch_size.max(1) * 4;
    dataset.for_each_chunk::<TrainError>(chunk, &mut |_, loaded| {
        let samples: Vec<AgentSample> = loaded.into_iter().flatten().collect();
        accumulate(model, &samples, batch_size, device, &mut accumulator)
    })?;
    Ok(accumulator.compute())
}

fn accumulate(
    model: &ProphNet,
    samples: &[AgentSample],
    batch_size: usize,
    device: &Device,
    accumulator: &mut MetricsAccumulator,
) -> Result<(), TrainError> {
    let complete: Vec<AgentSample> = samples
        .iter()
        .filter(|s| s.future_mask.iter().all(|m| *m == 1))
        .cloned()
        .collect();
    if complete.is_empty() {
        return Ok(());
    }
    let predictions = predictions_for_samples(model, &complete, batch_size, device)?;
    for (sample, prediction) in complete.iter().zip(&predictions) {
        let truth: Vec<[f64; 2]> = sample
            .future
            .chunks(2)
            .map(|p| [f64::from(p[0]), f64::from(p[1])])
            .collect();
        let trajectories: Vec<Vec<[f64; 2]>> = prediction
            .trajectories
            .iter()
            .map(|t| {
                t.iter()
                    .map(|p| [f64::from(p[0]), f64::from(p[1])])
                    .collect()
            })
            .collect();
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
