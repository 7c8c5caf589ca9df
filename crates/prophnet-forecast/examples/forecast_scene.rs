//! Forecasts the focal agent of one scene (an AV2 scenario folder or parquet, or an
//! AV1 CSV) with the shipped default model of its dataset and prints the modes.
//!
//! ```sh
//! cargo run --release -p prophnet-forecast --example forecast_scene -- SCENE
//! ```

use prophnet_forecast::Forecaster;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let scene = std::env::args()
        .nth(1)
        .ok_or("usage: forecast_scene SCENE")?;
    let scene = std::path::Path::new(&scene);
    let dataset = prophnet_data::detect_dataset(scene)?;
    let forecaster = Forecaster::default_model(dataset, &candle_core::Device::Cpu)?;
    let forecast = forecaster.forecast_scene(scene)?;
    println!("scenario {}", forecast.scenario_id);
    for track in &forecast.tracks {
        println!("track {} ({})", track.track_id, track.object_type.as_str());
        let modes = track
            .map_frame
            .trajectories
            .iter()
            .zip(&track.map_frame.probabilities);
        for (mode, (trajectory, probability)) in modes.enumerate() {
            let [x, y] = trajectory.last().copied().unwrap_or_default();
            println!(
                "  mode {}: p = {probability:.3}, ends at ({x:.2}, {y:.2}) m",
                mode + 1
            );
        }
    }
    Ok(())
}
