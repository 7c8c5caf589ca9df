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

/// For tests: the scenario folders of the real AV2 scenes (`<root>/av2/<id>/`),
/// sorted. Prints one line and returns `None` when the variable is unset; panics
/// (fails the test) when it is set but the folder or its `av2/` scenes are missing.
pub fn real_av2_scenes_or_skip(test: &str) -> Option<Vec<PathBuf>> {
    let root = match real_data_root() {
        Ok(Some(root)) => root,
        Ok(None) => {
            eprintln!("SKIPPED {test}: {REAL_DATA_ENV} is not set (the real AV2 scenes are not committed; .ci/run sets it)");
            return None;
        }
        Err(message) => panic!("{test}: {message}"),
    };
    let av2 = root.join("av2");
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(&av2)
        .unwrap_or_else(|e| panic!("{test}: {}: {e}", av2.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    scenes.sort();
    assert!(
        !scenes.is_empty(),
        "{test}: no scene folders in {}",
        av2.display()
    );
    Some(scenes)
}

/// For tests: the real AV1 sample CSVs (`<root>/av1/<n>.csv`), sorted; `None` (one
/// line printed) when the variable is unset; fails when they are missing.
pub fn real_av1_sequences_or_skip(test: &str) -> Option<Vec<PathBuf>> {
    let root = match real_data_root() {
        Ok(Some(root)) => root,
        Ok(None) => {
            eprintln!("SKIPPED {test}: {REAL_DATA_ENV} is not set (the real AV1 samples are not committed; .ci/run sets it)");
            return None;
        }
        Err(message) => panic!("{test}: {message}"),
    };
    let av1 = root.join("av1");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&av1)
        .unwrap_or_else(|e| panic!("{test}: {}: {e}", av1.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    files.sort();
    assert!(
        !files.is_empty(),
        "{test}: no AV1 CSVs in {}",
        av1.display()
    );
    Some(files)
}
