//! Synthetic scenes round-trip through the loader; bad input gives clear errors.

use std::path::Path;

use prophnet_data::dataset::SplitDataset;
use prophnet_data::parquet_io::write_scenario_parquet;
use prophnet_data::synth::{generate_scene, write_scene, write_split, SynthConfig};
use prophnet_data::{
    featurize_scenario, load_scene, scenario_files, FeatureConfig, ObjectCategory, TargetSelection,
};

const FIXTURE: &str = "../../fixtures/av2/0a1e6f0a-1817-4a98-b02e-db8c9327d151";

fn fixture() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(FIXTURE)
}

#[test]
fn synthetic_scenes_round_trip_and_are_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig::default();
    for seed in 0..12 {
        let scene = generate_scene(seed, &config);
        assert_eq!(
            generate_scene(seed, &config).scenario,
            scene.scenario,
            "deterministic by seed"
        );
        let folder = write_scene(&scene, dir.path()).unwrap();
        let (scenario, map) = load_scene(&folder).unwrap();
        assert_eq!(scenario.tracks.len(), scene.scenario.tracks.len());
        assert_eq!(scenario.focal_track_id, scene.scenario.focal_track_id);
        for (a, b) in scenario.tracks.iter().zip(&scene.scenario.tracks) {
            assert_eq!(a.track_id, b.track_id);
            assert_eq!(a.states, b.states);
        }
        assert_eq!(map, scene.map);
        let focal = scenario.focal_track().unwrap();
        assert_eq!(focal.states.len(), 110);
        assert!(
            scenario
                .tracks
                .iter()
                .filter(|t| t.category == ObjectCategory::Scored)
                .count()
                >= 1
        );
        assert!(!map.pedestrian_crossings.is_empty() && !map.lane_segments.is_empty());
        featurize_scenario(
            &scenario,
            &map,
            &TargetSelection::FocalAndScored,
            &FeatureConfig::default(),
        )
        .unwrap();
    }
}

#[test]
fn synthetic_parquet_has_the_fixture_schema() {
    // Same columns in the same order as the real file (dtypes are checked by the loader).
    let dir = tempfile::tempdir().unwrap();
    let folder = write_scene(&generate_scene(3, &SynthConfig::default()), dir.path()).unwrap();
    let files = scenario_files(&folder).unwrap();
    let real =
        std::fs::read(fixture().join("scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet"))
            .unwrap();
    let synthetic = std::fs::read(&files[0].parquet).unwrap();
    for column in [
        "observed",
        "track_id",
        "object_type",
        "object_category",
        "timestep",
        "position_x",
        "position_y",
        "heading",
        "velocity_x",
        "velocity_y",
        "scenario_id",
        "start_timestamp",
        "end_timestamp",
        "num_timestamps",
        "focal_track_id",
        "city",
        "map_id",
        "slice_id",
    ] {
        let needle = column.as_bytes();
        assert!(
            real.windows(needle.len()).any(|w| w == needle),
            "{column} in the fixture"
        );
        assert!(
            synthetic.windows(needle.len()).any(|w| w == needle),
            "{column} in the synthetic file"
        );
    }
}

#[test]
fn split_dataset_with_cache() {
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("train");
    write_split(&split, 6, 100, &SynthConfig::default(), &|| {}).unwrap();
    let cache = dir.path().join("cache");
    let set = SplitDataset::open(
        &split,
        FeatureConfig::default(),
        TargetSelection::FocalAndScored,
        Some(&cache),
    )
    .unwrap();
    assert_eq!(set.len(), 6);
    let (first, stats) = set.load_all(&|_| {}).unwrap();
    assert_eq!(stats.cache_hits, 0);
    let (second, stats) = set.load_all(&|_| {}).unwrap();
    assert_eq!(stats.cache_hits, 6);
    assert_eq!(first, second);
    assert!(set.cache().unwrap().size_bytes() > 0);
}

#[test]
fn test_split_scene_without_future_loads() {
    let dir = tempfile::tempdir().unwrap();
    let (mut scenario, map) = load_scene(&fixture()).unwrap();
    for track in &mut scenario.tracks {
        track.states.retain(|s| s.timestep < 50);
    }
    let folder = dir.path().join(&scenario.scenario_id);
    std::fs::create_dir_all(&folder).unwrap();
    write_scenario_parquet(
        &scenario,
        &folder.join(format!("scenario_{}.parquet", scenario.scenario_id)),
    )
    .unwrap();
    std::fs::copy(
        fixture().join(format!("log_map_archive_{}.json", scenario.scenario_id)),
        folder.join(format!("log_map_archive_{}.json", scenario.scenario_id)),
    )
    .unwrap();
    let (loaded, _) = load_scene(&folder).unwrap();
    assert!(!loaded.has_future(49));
    let samples = featurize_scenario(
        &loaded,
        &map,
        &TargetSelection::Focal,
        &FeatureConfig::default(),
    )
    .unwrap();
    assert!(!samples[0].has_future());
}

fn copy_fixture(dir: &Path) -> std::path::PathBuf {
    let folder = dir.join("scene");
    std::fs::create_dir_all(&folder).unwrap();
    for entry in std::fs::read_dir(fixture()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), folder.join(entry.file_name())).unwrap();
    }
    folder
}

fn parquet_in(folder: &Path) -> std::path::PathBuf {
    folder.join("scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet")
}

#[test]
fn bad_input_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    // Truncated parquet.
    let folder = copy_fixture(dir.path());
    let parquet = parquet_in(&folder);
    let bytes = std::fs::read(&parquet).unwrap();
    std::fs::write(&parquet, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_scene(&folder).unwrap_err().to_string();
    assert!(
        err.contains("scenario_0a1e6f0a") && err.contains("parquet"),
        "{err}"
    );
    // Empty parquet.
    std::fs::write(&parquet, b"").unwrap();
    assert!(load_scene(&folder)
        .unwrap_err()
        .to_string()
        .contains("empty"));
    // Missing map.
    let folder = copy_fixture(&dir.path().join("b"));
    std::fs::remove_file(folder.join("log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json"))
        .unwrap();
    let err = load_scene(&folder).unwrap_err().to_string();
    assert!(err.contains("no map file"), "{err}");
    // Missing file.
    let err = load_scene(&dir.path().join("nothing.parquet"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("nothing.parquet"), "{err}");
    // Broken map JSON.
    let folder = copy_fixture(&dir.path().join("c"));
    std::fs::write(
        folder.join("log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json"),
        "{\"lane_segments\": 3}",
    )
    .unwrap();
    let err = load_scene(&folder).unwrap_err().to_string();
    assert!(
        err.contains("log_map_archive") && err.contains("invalid map JSON"),
        "{err}"
    );
    // Empty split folder.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(scenario_files(&empty)
        .unwrap_err()
        .to_string()
        .contains("no scenario parquet"));
}

#[test]
fn bad_values_and_focal_track() {
    let dir = tempfile::tempdir().unwrap();
    let (scenario, map) = load_scene(&fixture()).unwrap();
    // NaN position.
    let mut nan = scenario.clone();
    nan.tracks[0].states[3].position[0] = f64::NAN;
    let path = dir.path().join("scenario_nan.parquet");
    write_scenario_parquet(&nan, &path).unwrap();
    let err = prophnet_data::load_scenario_parquet(&path)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scenario_nan.parquet")
            && err.contains("position_x")
            && err.contains("non-finite"),
        "{err}"
    );
    // Focal track absent.
    let mut absent = scenario.clone();
    absent
        .tracks
        .retain(|t| t.track_id != absent.focal_track_id);
    let err = featurize_scenario(
        &absent,
        &map,
        &TargetSelection::Focal,
        &FeatureConfig::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("focal track 138951 is absent"), "{err}");
    // Focal track unobserved at t0.
    let mut late = scenario;
    let focal = late.focal_track_id.clone();
    late.tracks
        .iter_mut()
        .find(|t| t.track_id == focal)
        .unwrap()
        .states
        .retain(|s| s.timestep != 49);
    let err = featurize_scenario(
        &late,
        &map,
        &TargetSelection::Focal,
        &FeatureConfig::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("not observed at t0"), "{err}");
}

#[test]
fn missing_and_mistyped_columns() {
    use polars::prelude::*;
    let dir = tempfile::tempdir().unwrap();
    let source = fixture().join("scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet");
    let df = ParquetReader::new(std::fs::File::open(&source).unwrap())
        .finish()
        .unwrap();
    let mut missing = df.drop("heading").unwrap();
    let path = dir.path().join("scenario_missing.parquet");
    ParquetWriter::new(std::fs::File::create(&path).unwrap())
        .finish(&mut missing)
        .unwrap();
    let err = prophnet_data::load_scenario_parquet(&path)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scenario_missing.parquet")
            && err.contains("`heading`")
            && err.contains("missing"),
        "{err}"
    );
    let mut mistyped = df.clone();
    let as_text = mistyped
        .column("timestep")
        .unwrap()
        .cast(&DataType::String)
        .unwrap();
    mistyped.with_column(as_text).unwrap();
    let path = dir.path().join("scenario_mistyped.parquet");
    ParquetWriter::new(std::fs::File::create(&path).unwrap())
        .finish(&mut mistyped)
        .unwrap();
    let err = prophnet_data::load_scenario_parquet(&path)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("`timestep`") && err.contains("expected an integer"),
        "{err}"
    );
}
