//! Fuzz target: arbitrary bytes as one sample-cache entry (a scene's samples).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = prophnet_data::cache::decode_entry(data);
});
