//! Fuzz target: arbitrary bytes as an AV2 scenario parquet file, read by each
//! scenario reader (polars and arrow-rs). A reader must return an error or a
//! scenario, and a scenario must featurize or fail cleanly.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prophnet_data::av2_parquet::{load_scenario_parquet_with, ScenarioReader};
use prophnet_data::{featurize_scenario, ArgoverseMap, FeatureConfig, TargetSelection};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("a temp folder");
    let path = dir.path().join("scenario_fuzz.parquet");
    std::fs::write(&path, data).expect("writable");
    for reader in ScenarioReader::all() {
        if let Ok(scenario) = load_scenario_parquet_with(&path, reader) {
            let _ = featurize_scenario(
                &scenario,
                &ArgoverseMap::default(),
                &TargetSelection::FocalAndScored,
                &FeatureConfig::default(),
            );
        }
    }
});
