//! Fuzz target: arbitrary text as a `log_map_archive_*.json` map.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let _ = prophnet_data::ArgoverseMap::from_json_str(
        &text,
        std::path::Path::new("log_map_archive_fuzz.json"),
    );
});
