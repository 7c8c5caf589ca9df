//! An evaluation script to copy: scores an AV2 submission parquet against a folder of
//! scenarios with the metrics crate's public API (the data crate only reads the
//! ground truth), single-agent benchmark: the focal track of every scenario.
//!
//! ```sh
//! cargo run -p prophnet-metrics --example evaluate_submission -- sub.parquet /data/av2/val
//! ```

use std::error::Error;
use std::path::PathBuf;

use prophnet_metrics::columnar::read_parquet;
use prophnet_metrics::submission::AV2_HORIZON;
use prophnet_metrics::MetricsAccumulator;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, submission_path, scenes_dir] = args.as_slice() else {
        return Err("usage: evaluate_submission SUBMISSION.parquet SCENES_DIR".into());
    };
    // Reading validates the file: probabilities in [0, 1] summing to 1 per scenario,
    // 60 steps per trajectory, no NaN.
    let submission = read_parquet(&PathBuf::from(submission_path), AV2_HORIZON)?;
    let scenes = prophnet_data::scenario_files(&PathBuf::from(scenes_dir))?;

    let mut metrics = MetricsAccumulator::new(&[1, 6]);
    let (mut without_prediction, mut without_truth) = (0, 0);
    for files in &scenes {
        let scenario = prophnet_data::load_scenario_parquet(&files.scenario)?;
        let Some(prediction) = submission.scenarios.get(&scenario.scenario_id) else {
            without_prediction += 1;
            continue;
        };
        let focal = scenario
            .focal_track()
            .ok_or_else(|| format!("{}: no focal track", files.scenario.display()))?;
        let track = prediction.tracks.get(&focal.track_id).ok_or_else(|| {
            format!(
                "scenario {}: no prediction for the focal track",
                scenario.scenario_id
            )
        })?;
        // Ground truth: the 60 steps after the scenario's current step t0 (49 in AV2).
        let t0 = scenario.current_step().unwrap_or(49);
        let truth: Option<Vec<[f64; 2]>> = (t0 + 1..=t0 + AV2_HORIZON)
            .map(|t| focal.state_at(t).map(|s| s.position))
            .collect();
        let Some(truth) = truth else {
            without_truth += 1; // a test-split scene
            continue;
        };
        metrics.update(
            &track.trajectories,
            &track.probabilities,
            &truth,
            &scenario.scenario_id,
        )?;
    }

    let result = metrics.compute();
    println!(
        "{} focal tracks scored ({without_prediction} scenes without a prediction, {without_truth} without ground truth)",
        result.count
    );
    println!("  k  minADE    minFDE    MR       brier-minFDE");
    for (k, m) in &result.by_k {
        println!(
            "  {k}  {:>8.4}  {:>8.4}  {:>7.4}  {:>12.4}",
            m.min_ade, m.min_fde, m.miss_rate, m.brier_min_fde
        );
    }
    Ok(())
}
