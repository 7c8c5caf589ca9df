//! Where tests and benchmarks find the licensed real data that is never committed to
//! the project: the folder named by `PROPHNET_REAL_DATA` (`.ci/run` sets it to
//! `../shared/fixtures`, which holds `av2/` with 7 real AV2 scenes and `av1/`).
//!
//! Unset, the real-data tests print one line saying they were skipped; set to a
//! folder that does not exist, they fail.

use std::path::PathBuf;

/// The environment variable naming the real-data folder.
pub const REAL_DATA_ENV: &str = "PROPHNET_REAL_DATA";

/// The real-data folder: `Ok(None)` when the variable is unset or empty, an error
/// when it names a folder that does not exist.
pub fn real_data_root() -> Result<Option<PathBuf>, String> {
    match std::env::var_os(REAL_DATA_ENV) {
        None => Ok(None),
        Some(value) if value.is_empty() => Ok(None),
        Some(value) => {
            let root = PathBuf::from(value);
            if root.is_dir() {
                Ok(Some(root))
            } else {
                Err(format!(
                    "{REAL_DATA_ENV}={} does not name a folder",
                    root.display()
                ))
            }
        }
    }
}

/// The entries of `<root>/<folder>` that `keep` accepts, sorted: `None` (one line
/// printed) when the variable is unset; fails the test when they are missing.
fn real_entries_or_skip(
    test: &str,
    folder: &str,
    what: &str,
    keep: impl Fn(&std::path::Path) -> bool,
) -> Option<Vec<PathBuf>> {
    let root = match real_data_root() {
        Ok(Some(root)) => root,
        Ok(None) => {
            eprintln!("SKIPPED {test}: {REAL_DATA_ENV} is not set (the real {what} are not committed; .ci/run sets it)");
            return None;
        }
        Err(message) => panic!("{test}: {message}"),
    };
    let dir = root.join(folder);
    let mut entries: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{test}: {}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| keep(p))
        .collect();
    entries.sort();
    assert!(
        !entries.is_empty(),
        "{test}: no {what} in {}",
        dir.display()
    );
    Some(entries)
}

/// For tests: the scenario folders of the real AV2 scenes (`<root>/av2/<id>/`),
/// sorted. Prints one line and returns `None` when the variable is unset; panics
/// (fails the test) when it is set but the folder or its `av2/` scenes are missing.
pub fn real_av2_scenes_or_skip(test: &str) -> Option<Vec<PathBuf>> {
    real_entries_or_skip(test, "av2", "AV2 scenes", |p| p.is_dir())
}

/// For tests: the real AV1 sample CSVs (`<root>/av1/<n>.csv`), sorted; `None` (one
/// line printed) when the variable is unset; fails when they are missing.
pub fn real_av1_sequences_or_skip(test: &str) -> Option<Vec<PathBuf>> {
    real_entries_or_skip(test, "av1", "AV1 samples", |p| {
        p.extension().is_some_and(|x| x == "csv")
    })
}

/// For tests: the real AV2 sensor-log maps without scenarios
/// (`<root>/av2-maps/log_map_archive_*.json`), sorted; `None` (one line printed)
/// when the variable is unset; fails when they are missing.
pub fn real_av2_maps_or_skip(test: &str) -> Option<Vec<PathBuf>> {
    real_entries_or_skip(test, "av2-maps", "AV2 maps", |p| {
        p.extension().is_some_and(|x| x == "json")
    })
}
