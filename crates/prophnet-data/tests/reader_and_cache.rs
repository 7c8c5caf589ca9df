//! Reader parity with av2's `load_argoverse_scenario_parquet` (other string
//! encodings, int timestamps, optional and extra columns; for both readers, polars
//! and arrow-rs), strict split discovery,
//! time indices from the data, and the sharded sample cache (resume, corruption,
//! invalidation).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch};
use arrow::datatypes::{DataType, Field, Schema};
mod common;

use common::{read_batch, write_batch};
use prophnet_data::av2_parquet::{load_scenario_parquet_with, ScenarioReader};
use prophnet_data::dataset::SplitDataset;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::synth::{generate_scene, write_scene, write_split, SynthConfig};
use prophnet_data::{
    featurize_scenario, load_scenario_parquet, load_scene, scenario_files, FeatureConfig,
    SceneFiles, TargetSelection,
};

fn scene_folder(dir: &Path, seed: u64) -> PathBuf {
    write_scene(&generate_scene(seed, &SynthConfig::default()), dir).unwrap()
}

fn parquet_of(folder: &Path) -> PathBuf {
    SceneFiles::locate(folder).unwrap().scenario
}

/// The batch with some columns cast (`Some(type)`) or dropped (`None`), and extra
/// columns appended.
fn rewrite(
    batch: &RecordBatch,
    changes: &[(&str, Option<DataType>)],
    extra: Vec<(Field, ArrayRef)>,
) -> RecordBatch {
    let mut fields = Vec::new();
    let mut columns = Vec::new();
    for (field, column) in batch.schema().fields().iter().zip(batch.columns()) {
        match changes.iter().find(|(name, _)| name == field.name()) {
            Some((_, None)) => {}
            Some((_, Some(dtype))) => {
                fields.push(Field::new(field.name(), dtype.clone(), true));
                columns.push(arrow::compute::cast(column, dtype).unwrap());
            }
            None => {
                fields.push(field.as_ref().clone());
                columns.push(column.clone());
            }
        }
    }
    for (field, column) in extra {
        fields.push(field);
        columns.push(column);
    }
    RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap()
}

#[test]
fn other_encodings_read_as_the_same_scenario() {
    let dir = tempfile::tempdir().unwrap();
    let folder = scene_folder(dir.path(), 5);
    let parquet = parquet_of(&folder);
    let expected = load_scenario_parquet(&parquet).unwrap();
    let batch = read_batch(&parquet);
    let strings = [
        "track_id",
        "object_type",
        "scenario_id",
        "focal_track_id",
        "city",
    ];
    let dictionary = DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8));
    for (label, dtype) in [
        ("large string", DataType::LargeUtf8),
        ("string view", DataType::Utf8View),
        ("dictionary", dictionary),
    ] {
        let changes: Vec<(&str, Option<DataType>)> =
            strings.iter().map(|c| (*c, Some(dtype.clone()))).collect();
        let path = dir
            .path()
            .join(format!("scenario_{}.parquet", label.replace(' ', "_")));
        write_batch(&rewrite(&batch, &changes, vec![]), &path);
        for reader in ScenarioReader::all() {
            let loaded = load_scenario_parquet_with(&path, reader)
                .unwrap_or_else(|e| panic!("{label}, {reader:?}: {e}"));
            assert_eq!(loaded, expected, "{label}, {reader:?}");
        }
    }
    // Integer timestamps, int32 categories and a float timestep column.
    let path = dir.path().join("scenario_ints.parquet");
    let changes = [
        ("start_timestamp", Some(DataType::Int64)),
        ("end_timestamp", Some(DataType::UInt64)),
        ("object_category", Some(DataType::Int32)),
        ("timestep", Some(DataType::Float64)),
        ("num_timestamps", Some(DataType::Int32)),
    ];
    write_batch(&rewrite(&batch, &changes, vec![]), &path);
    for reader in ScenarioReader::all() {
        let loaded = load_scenario_parquet_with(&path, reader).unwrap();
        assert_eq!(loaded.tracks, expected.tracks, "{reader:?}");
        assert_eq!(loaded.num_timestamps, Some(110), "{reader:?}");
        assert_eq!(
            loaded.start_timestamp.map(f64::round),
            expected.start_timestamp.map(f64::round),
            "{reader:?}"
        );
    }
}

#[test]
fn only_the_used_columns_are_required() {
    let dir = tempfile::tempdir().unwrap();
    let folder = scene_folder(dir.path(), 6);
    let parquet = parquet_of(&folder);
    let expected = load_scenario_parquet(&parquet).unwrap();
    let batch = read_batch(&parquet);
    // Without the timestamps and the city, plus unknown extra columns (a list
    // column polars would have to understand if it read it) and av2-api's map_id.
    let rows = batch.num_rows();
    let list: ArrayRef = Arc::new(arrow::array::ListArray::from_iter_primitive::<
        arrow::datatypes::Int32Type,
        _,
        _,
    >((0..rows).map(|i| Some(vec![Some(i as i32)]))));
    let map_id: ArrayRef = Arc::new(arrow::array::UInt64Array::from(vec![7u64; rows]));
    let slim = rewrite(
        &batch,
        &[
            ("start_timestamp", None),
            ("end_timestamp", None),
            ("num_timestamps", None),
            ("city", None),
        ],
        vec![
            (
                Field::new(
                    "extra_list",
                    DataType::List(Arc::new(Field::new("item", DataType::Int32, true))),
                    true,
                ),
                list,
            ),
            (Field::new("map_id", DataType::UInt64, true), map_id),
        ],
    );
    let path = dir.path().join("scenario_slim.parquet");
    write_batch(&slim, &path);
    for reader in ScenarioReader::all() {
        let loaded = load_scenario_parquet_with(&path, reader).unwrap();
        assert_eq!(loaded.tracks, expected.tracks, "{reader:?}");
        assert_eq!(loaded.city, None);
        assert_eq!(loaded.num_timestamps, None);
        assert_eq!(loaded.map_id, Some(7), "{reader:?}");
    }
    // A required column missing is an error naming file and column.
    for column in ["observed", "focal_track_id", "velocity_y"] {
        let path = dir.path().join(format!("scenario_no_{column}.parquet"));
        write_batch(&rewrite(&batch, &[(column, None)], vec![]), &path);
        for reader in ScenarioReader::all() {
            let err = load_scenario_parquet_with(&path, reader)
                .unwrap_err()
                .to_string();
            assert!(
                err.contains(path.to_str().unwrap())
                    && err.contains(&format!("`{column}`"))
                    && err.contains("missing"),
                "{reader:?}: {err}"
            );
        }
    }
}

#[test]
fn timesteps_outside_the_scenario_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let folder = scene_folder(dir.path(), 7);
    let mut scenario = load_scene(&folder).unwrap().0;
    scenario.tracks[1].states[0].timestep = 500;
    let path = dir.path().join("scenario_late.parquet");
    prophnet_data::av2_parquet::write_scenario_parquet(&scenario, &path).unwrap();
    let err = load_scenario_parquet(&path).unwrap_err().to_string();
    assert!(
        err.contains("timestep 500") && err.contains(&scenario.tracks[1].track_id),
        "{err}"
    );
}

#[test]
fn discovery_pairs_each_scene_with_its_own_map() {
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("split");
    let a = scene_folder(&split, 1);
    let b = scene_folder(&split, 2);
    let (id_a, id_b) = (
        a.file_name().unwrap().to_str().unwrap().to_string(),
        b.file_name().unwrap().to_str().unwrap().to_string(),
    );
    // A folder holding one scene's parquet and another scene's map: never paired.
    std::fs::rename(
        b.join(format!("log_map_archive_{id_b}.json")),
        b.join(format!("log_map_archive_{id_a}.json")),
    )
    .unwrap();
    let err = scenario_files(&split).unwrap_err().to_string();
    assert!(
        err.contains(&format!("scenario_{id_b}.parquet"))
            && err.contains(&format!("log_map_archive_{id_b}.json"))
            && err.contains("does not exist"),
        "{err}"
    );
    let err = load_scene(&b).unwrap_err().to_string();
    assert!(
        err.contains(&format!("log_map_archive_{id_b}.json")),
        "{err}"
    );
    std::fs::rename(
        b.join(format!("log_map_archive_{id_a}.json")),
        b.join(format!("log_map_archive_{id_b}.json")),
    )
    .unwrap();
    // A flat folder with several scenario parquets: several scenes, each with its map.
    let flat = dir.path().join("flat");
    std::fs::create_dir_all(&flat).unwrap();
    for (folder, id) in [(&a, &id_a), (&b, &id_b)] {
        for name in [
            format!("scenario_{id}.parquet"),
            format!("log_map_archive_{id}.json"),
        ] {
            std::fs::copy(folder.join(&name), flat.join(&name)).unwrap();
        }
    }
    let files = scenario_files(&flat).unwrap();
    assert_eq!(files.len(), 2);
    for f in &files {
        let id = f.scenario.file_name().unwrap().to_str().unwrap();
        let id = id
            .strip_prefix("scenario_")
            .unwrap()
            .strip_suffix(".parquet")
            .unwrap();
        assert_eq!(f.map, Some(flat.join(format!("log_map_archive_{id}.json"))));
    }
    // As one scene, such a folder is refused with a clear message.
    let err = load_scene(&flat).unwrap_err().to_string();
    assert!(err.contains("holds 2 scenario files"), "{err}");
    // A parquet not named scenario_<id>.parquet cannot find its map.
    let odd = dir.path().join("odd.parquet");
    std::fs::copy(flat.join(format!("scenario_{id_a}.parquet")), &odd).unwrap();
    let err = load_scene(&odd).unwrap_err().to_string();
    assert!(err.contains("scenario_<id>.parquet"), "{err}");
    // The split folder finds both scenes.
    assert_eq!(scenario_files(&split).unwrap().len(), 2);
    // Scene folders grouped one level deeper (`<split>/<group>/<id>/…`, e.g. a batch
    // linked into a split) are found too; a hidden folder is not.
    let grouped = dir.path().join("grouped");
    std::fs::create_dir_all(grouped.join("extra")).unwrap();
    std::fs::create_dir_all(grouped.join(".hidden")).unwrap();
    for (folder, id) in [(&a, &id_a), (&b, &id_b)] {
        let target = if *id == id_a {
            grouped.join(id)
        } else {
            grouped.join("extra").join(id)
        };
        std::fs::create_dir_all(&target).unwrap();
        for name in [
            format!("scenario_{id}.parquet"),
            format!("log_map_archive_{id}.json"),
        ] {
            std::fs::copy(folder.join(&name), target.join(&name)).unwrap();
        }
    }
    let hidden = grouped.join(".hidden").join(&id_a);
    std::fs::create_dir_all(&hidden).unwrap();
    std::fs::copy(
        a.join(format!("scenario_{id_a}.parquet")),
        hidden.join(format!("scenario_{id_a}.parquet")),
    )
    .unwrap();
    let found = scenario_files(&grouped).unwrap();
    assert_eq!(found.len(), 2, "{found:?}");
    let nested = grouped
        .join("extra")
        .join(&id_b)
        .join(format!("scenario_{id_b}.parquet"));
    assert!(found.iter().any(|f| f.scenario == nested), "{found:?}");
    assert!(found
        .iter()
        .all(|f| !f.scenario.starts_with(grouped.join(".hidden"))));
}

#[test]
fn time_indices_come_from_the_data() {
    let dir = tempfile::tempdir().unwrap();
    let folder = scene_folder(dir.path(), 9);
    let (scenario, map) = load_scene(&folder).unwrap();
    assert_eq!(scenario.current_step(), Some(49));
    let full = featurize_scenario(
        &scenario,
        &map,
        &TargetSelection::Focal,
        &FeatureConfig::default(),
    )
    .unwrap()
    .remove(0);
    // T = 20: the last 20 steps up to t0 = 49, not steps 0..19; H = 30: steps 50..79.
    let config = FeatureConfig {
        history_steps: 20,
        future_steps: 30,
        ..FeatureConfig::default()
    };
    let short = featurize_scenario(&scenario, &map, &TargetSelection::Focal, &config)
        .unwrap()
        .remove(0);
    assert_eq!(short.history[..], full.history[30 * 6..]);
    assert_eq!(short.history_mask[..], full.history_mask[30..]);
    assert_eq!(short.future[..], full.future[..30 * 2]);
    assert!(short.history[19 * 6].abs() < 1e-6, "t0 is the origin");
    // More history or horizon than the data holds: errors that say what is wrong.
    for (t, h, needle) in [
        (60, 60, "needs T = 60 history steps but the data has 50"),
        (
            50,
            70,
            "predicts H = 70 steps but the data spans 60 steps after t0 = 49",
        ),
    ] {
        let config = FeatureConfig {
            history_steps: t,
            future_steps: h,
            ..FeatureConfig::default()
        };
        let err = featurize_scenario(&scenario, &map, &TargetSelection::Focal, &config)
            .unwrap_err()
            .to_string();
        assert!(err.contains(needle), "{err}");
    }
}

fn open(split: &Path, cache: &Path) -> SplitDataset {
    SplitDataset::open(
        split,
        FeatureConfig::default(),
        TargetSelection::FocalAndScored,
        Some(cache),
    )
    .unwrap()
}

#[test]
fn cache_build_resumes_and_survives_corruption() {
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("train");
    let cache = dir.path().join("cache");
    write_split(&split, 3, 200, &SynthConfig::default(), &|| {}).unwrap();
    let mut set = open(&split, &cache);
    assert_eq!(
        set.build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
            .unwrap()
            .cache_hits,
        0
    );
    // An interrupted build leaves a temporary shard: ignored and removed.
    let folder = set.cache().unwrap().folder().to_path_buf();
    std::fs::write(folder.join(".shard-00007.pns.tmp999"), b"half a shard").unwrap();
    // The split grows: only the new scenes are featurized (resume).
    for seed in [203, 204] {
        scene_folder(&split, seed);
    }
    let mut set = open(&split, &cache);
    assert!(!folder.join(".shard-00007.pns.tmp999").exists());
    assert_eq!(set.cached_scenes(), 3);
    let stats = set
        .build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
        .unwrap();
    assert_eq!((stats.scenes, stats.cache_hits), (5, 3));
    assert_eq!(set.cache().unwrap().shard_paths().len(), 2);
    let reference = set.load_all().unwrap();

    // A flipped byte inside an entry: a warning, the scene featurized again.
    let first_shard = set.cache().unwrap().shard_paths()[0].clone();
    let mut bytes = std::fs::read(&first_shard).unwrap();
    bytes[40] ^= 0x55;
    std::fs::write(&first_shard, &bytes).unwrap();
    let set = open(&split, &cache);
    let mut misses = 0;
    for i in 0..set.len() {
        let (_, hit) = set.load_scene(i).unwrap();
        misses += usize::from(!hit);
    }
    assert_eq!(misses, 1, "exactly the corrupt entry is featurized again");
    assert_eq!(set.load_all().unwrap(), reference);
    // …and written back: a later run reads every scene from the cache again.
    let set = open(&split, &cache);
    assert_eq!(
        set.cache().unwrap().shard_paths().len(),
        3,
        "one healed shard"
    );
    for i in 0..set.len() {
        assert!(
            set.load_scene(i).unwrap().1,
            "scene {i} read from the cache"
        );
    }
    assert_eq!(set.load_all().unwrap(), reference);

    // A truncated shard (its table gone): unreadable, its scenes featurized again
    // (but the healed one, which its own shard holds).
    std::fs::write(&first_shard, &bytes[..bytes.len() - 10]).unwrap();
    let mut set = open(&split, &cache);
    assert_eq!(set.cache().unwrap().unreadable.len(), 1);
    assert_eq!(set.cached_scenes(), 3);
    let stats = set
        .build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
        .unwrap();
    assert_eq!(stats.cache_hits, 3);
    assert_eq!(set.load_all().unwrap(), reference);

    // A changed map is a changed scene: its entry is not read.
    let files = set.scenes()[0].clone();
    let mut map = prophnet_data::ArgoverseMap::from_json_file(files.map.as_ref().unwrap()).unwrap();
    map.pedestrian_crossings.clear();
    std::fs::write(files.map.as_ref().unwrap(), map.to_json_string()).unwrap();
    let set = open(&split, &cache);
    assert_eq!(set.cached_scenes(), 4);
    let (samples, hit) = set.load_scene(0).unwrap();
    assert!(!hit);
    assert!(
        samples[0].polyline_kinds.iter().all(|k| *k != 3),
        "no crosswalk left"
    );

    // Another feature config never reads these shards.
    let other = SplitDataset::open(
        &split,
        FeatureConfig {
            max_neighbors: 3,
            ..FeatureConfig::default()
        },
        TargetSelection::FocalAndScored,
        Some(&cache),
    )
    .unwrap();
    assert_eq!(other.cached_scenes(), 0);
}

/// A corrupt entry is featurized again once and written back: the next run reads
/// every scene from the cache (it used to featurize that scene on every read of
/// every later run).
#[test]
fn a_corrupt_cache_entry_heals() {
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("train");
    let cache = dir.path().join("cache");
    write_split(&split, 3, 300, &SynthConfig::default(), &|| {}).unwrap();
    let mut set = open(&split, &cache);
    set.build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
        .unwrap();
    let reference = set.load_all().unwrap();
    let shard = set.cache().unwrap().shard_paths()[0].clone();
    let mut bytes = std::fs::read(&shard).unwrap();
    bytes[40] ^= 0x55;
    std::fs::write(&shard, &bytes).unwrap();
    for run in 0..3 {
        let set = open(&split, &cache);
        let hits = (0..set.len())
            .filter(|&i| set.load_scene(i).unwrap().1)
            .count();
        assert_eq!(hits, if run == 0 { 2 } else { 3 }, "run {run}");
        assert_eq!(set.load_all().unwrap(), reference, "run {run}");
    }
}

/// Several builders of one cache at once (threads here; the command-line test runs
/// processes): no temporary file of one is taken or removed by another, every shard
/// is readable, each scene is featurized once, and all read the same samples.
#[test]
fn several_builders_share_one_cache() {
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("train");
    let cache = dir.path().join("cache");
    write_split(&split, 12, 400, &SynthConfig::default(), &|| {}).unwrap();
    let reference = SplitDataset::open(
        &split,
        FeatureConfig::default(),
        TargetSelection::FocalAndScored,
        None,
    )
    .unwrap()
    .load_all()
    .unwrap();
    let results: Vec<_> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..3)
            .map(|_| {
                scope.spawn(|| {
                    let mut set = open(&split, &cache);
                    let stats = set
                        .build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
                        .unwrap();
                    (stats, set.load_all().unwrap())
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (stats, samples) in &results {
        assert_eq!(stats.scenes, 12);
        assert_eq!(samples, &reference);
    }
    // One builder featurized everything; the others waited and read its shards.
    let featurized: usize = results.iter().map(|(s, _)| s.scenes - s.cache_hits).sum();
    assert_eq!(featurized, 12);
    let set = open(&split, &cache);
    assert!(set.cache().unwrap().unreadable.is_empty());
    assert_eq!(set.cached_scenes(), 12);
    let leftovers: Vec<_> = std::fs::read_dir(set.cache().unwrap().folder())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| name.contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// A writer's temporary shard survives another process opening the folder (it is
/// locked while written); one whose writer is gone is removed.
#[test]
fn only_abandoned_temporary_shards_are_removed() {
    use prophnet_data::cache::ShardCache;
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("train");
    let cache_root = dir.path().join("cache");
    write_split(&split, 1, 500, &SynthConfig::default(), &|| {}).unwrap();
    let set = open(&split, &cache_root);
    let samples = set.load_all().unwrap();
    let cache = set.cache().unwrap();
    let mut writer = cache.writer(1 << 30).unwrap();
    writer.append(9, &samples).unwrap();
    let temporary = |folder: &Path| -> usize {
        std::fs::read_dir(folder)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
            .count()
    };
    assert_eq!(temporary(cache.folder()), 1);
    let other = ShardCache::open(cache.folder(), 0).unwrap();
    assert_eq!(temporary(cache.folder()), 1, "a live writer's file is kept");
    let finished = writer.finish_shard().unwrap().unwrap();
    assert!(finished.path.is_file());
    drop(other);
    std::fs::write(
        cache.folder().join(".shard-x-00000.pns.tmp1-0"),
        b"abandoned",
    )
    .unwrap();
    ShardCache::open(cache.folder(), 0).unwrap();
    assert_eq!(temporary(cache.folder()), 0, "an abandoned one is removed");
}
