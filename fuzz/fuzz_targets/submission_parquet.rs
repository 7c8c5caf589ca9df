//! Fuzz target: arbitrary bytes as an AV2 submission parquet file.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("a temp folder");
    let path = dir.path().join("submission.parquet");
    std::fs::write(&path, data).expect("writable");
    let _ = prophnet_metrics::columnar::read_parquet(&path, 60);
});
