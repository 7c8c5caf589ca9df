//! Synthetic scenes round-trip through the loader; bad input gives clear errors.
//! (The reader's parity with av2 on other encodings, discovery and the cache are in
//! `reader_and_cache.rs`; the real scenes in `real_av2.rs`.)

use std::path::{Path, PathBuf};

use prophnet_data::av2_parquet::write_scenario_parquet;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::synth::{generate_scene, write_scene, write_split, SynthConfig};
use prophnet_data::{
    featurize_scenario, load_scene, scenario_files, FeatureConfig, ObjectCategory, TargetSelection,
};

/// One synthetic scene folder (the project generates its own test scenes; the real
/// ones are licensed and read from `PROPHNET_REAL_DATA`).
fn scene_folder(dir: &Path) -> PathBuf {
    write_scene(&generate_scene(42, &SynthConfig::default()), dir).unwrap()
}

fn scene_id(folder: &Path) -> String {
    folder.file_name().unwrap().to_str().unwrap().to_string()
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
    let uncached = set.load_all().unwrap();
    let mut set = set;
    let stats = set
        .build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
        .unwrap();
    assert_eq!((stats.scenes, stats.cache_hits), (6, 0));
    assert_eq!(stats.samples, uncached.len());
    let mut again = SplitDataset::open(
        &split,
        FeatureConfig::default(),
        TargetSelection::FocalAndScored,
        Some(&cache),
    )
    .unwrap();
    let stats = again
        .build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
        .unwrap();
    assert_eq!(stats.cache_hits, 6);
    assert!(
        (0..6).all(|i| again.load_scene(i).unwrap().1),
        "read from the cache"
    );
    assert_eq!(again.load_all().unwrap(), uncached);
    assert!(again.cache().unwrap().size_bytes() > 0);
    assert_eq!(
        again.cache().unwrap().shard_paths().len(),
        1,
        "one shard, not a file per scene"
    );
}

#[test]
fn test_split_scene_without_future_loads() {
    // As the test split ships: timesteps 0..49 only, num_timestamps still 110.
    let dir = tempfile::tempdir().unwrap();
    let folder = scene_folder(dir.path());
    let (mut scenario, map) = load_scene(&folder).unwrap();
    for track in &mut scenario.tracks {
        track.states.retain(|s| s.timestep < 50);
    }
    scenario.tracks.retain(|t| !t.states.is_empty());
    write_scenario_parquet(
        &scenario,
        &folder.join(format!("scenario_{}.parquet", scenario.scenario_id)),
    )
    .unwrap();
    let (loaded, _) = load_scene(&folder).unwrap();
    assert_eq!(loaded.num_timestamps, Some(110));
    assert_eq!(loaded.current_step(), Some(49));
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

fn parquet_in(folder: &Path) -> PathBuf {
    folder.join(format!("scenario_{}.parquet", scene_id(folder)))
}

fn map_in(folder: &Path) -> PathBuf {
    folder.join(format!("log_map_archive_{}.json", scene_id(folder)))
}

#[test]
fn bad_input_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    // Truncated parquet.
    let folder = scene_folder(&dir.path().join("a"));
    let parquet = parquet_in(&folder);
    let bytes = std::fs::read(&parquet).unwrap();
    std::fs::write(&parquet, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_scene(&folder).unwrap_err().to_string();
    assert!(
        err.contains(&format!("scenario_{}", scene_id(&folder))) && err.contains("parquet"),
        "{err}"
    );
    // Empty parquet.
    std::fs::write(&parquet, b"").unwrap();
    assert!(load_scene(&folder)
        .unwrap_err()
        .to_string()
        .contains("empty"));
    // Missing map: the error names both files.
    let folder = scene_folder(&dir.path().join("b"));
    std::fs::remove_file(map_in(&folder)).unwrap();
    let err = load_scene(&folder).unwrap_err().to_string();
    assert!(
        err.contains(parquet_in(&folder).to_str().unwrap())
            && err.contains(map_in(&folder).to_str().unwrap())
            && err.contains("does not exist"),
        "{err}"
    );
    // Missing file.
    let err = load_scene(&dir.path().join("nothing.parquet"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("nothing.parquet"), "{err}");
    // Broken map JSON.
    let folder = scene_folder(&dir.path().join("c"));
    std::fs::write(map_in(&folder), "{\"lane_segments\": 3}").unwrap();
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
    let (scenario, map) = load_scene(&scene_folder(dir.path())).unwrap();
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
    assert!(
        err.contains(&format!(
            "focal track {} is absent",
            scenario.focal_track_id
        )),
        "{err}"
    );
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
    let source = parquet_in(&scene_folder(dir.path()));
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

#[test]
fn inconsistent_samples_are_errors_not_panics() {
    use prophnet_data::Batch;
    let scene = generate_scene(8, &SynthConfig::default());
    let config = FeatureConfig::default();
    let good = featurize_scenario(
        &scene.scenario,
        &scene.map,
        &TargetSelection::Focal,
        &config,
    )
    .unwrap()
    .remove(0);
    let device = candle_core::Device::Cpu;
    let breakages: [(&str, fn(&mut prophnet_data::AgentSample)); 5] = [
        ("neighbors", |s| {
            s.neighbors.pop();
        }),
        ("neighbor_mask", |s| {
            s.neighbor_mask.push(1);
        }),
        ("polyline attributes", |s| {
            s.polyline_marks.pop();
        }),
        ("future", |s| {
            s.future_mask.pop();
        }),
        ("history", |s| {
            s.history.truncate(10);
        }),
    ];
    for (what, breakage) in breakages {
        let mut bad = good.clone();
        breakage(&mut bad);
        let result = std::panic::catch_unwind(|| Batch::collate(&[bad.clone()], &config, &device));
        let err = result
            .unwrap_or_else(|_| panic!("{what}: collate panicked"))
            .unwrap_err()
            .to_string();
        assert!(err.contains(&good.meta.scenario_id), "{what}: {err}");
        // The cache codec refuses it too.
        let bytes = prophnet_data::cache::encode_entry(&[bad]);
        assert!(
            prophnet_data::cache::decode_entry(&bytes).is_err(),
            "{what}"
        );
    }
}
