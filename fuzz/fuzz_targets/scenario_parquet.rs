//! Fuzz target: arbitrary bytes as an AV2 scenario parquet file. The reader must
//! return an error or a scenario, and a scenario must featurize or fail cleanly.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prophnet_data::{featurize_scenario, ArgoverseMap, FeatureConfig, TargetSelection};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("a temp folder");
    let path = dir.path().join("scenario_fuzz.parquet");
    std::fs::write(&path, data).expect("writable");
    if let Ok(scenario) = prophnet_data::load_scenario_parquet(&path) {
        let _ = featurize_scenario(
            &scenario,
            &ArgoverseMap::default(),
            &TargetSelection::FocalAndScored,
            &FeatureConfig::default(),
        );
    }
});
