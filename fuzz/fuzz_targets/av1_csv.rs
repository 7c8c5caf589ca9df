//! Fuzz target: arbitrary bytes as an AV1 sequence CSV. The reader must return an
//! error or a scenario, and a scenario must featurize or fail cleanly.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prophnet_data::{featurize_scenario, ArgoverseMap, Dataset, FeatureConfig, TargetSelection};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("a temp folder");
    let path = dir.path().join("1.csv");
    std::fs::write(&path, data).expect("writable");
    if let Ok(scenario) = prophnet_data::av1::load_av1_csv(&path) {
        let _ = featurize_scenario(
            &scenario,
            &ArgoverseMap::default(),
            &TargetSelection::FocalAndScored,
            &FeatureConfig::for_dataset(Dataset::Av1),
        );
    }
});
