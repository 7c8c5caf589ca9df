//! Seeded corruption of every reader's input, for a bounded time: truncations, byte
//! flips, dropped columns, changed types, huge lengths. Each input must give an
//! error or a valid result — never a panic. (The `fuzz/` folder has the same readers
//! as `cargo fuzz` targets for open-ended runs.)

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, Schema};
mod common;

use common::{read_batch, write_batch};
use prophnet_data::av2_parquet::{load_scenario_parquet_with, ScenarioReader};
use prophnet_data::cache::{decode_entry, encode_entry, ShardCache};
use prophnet_data::synth::{generate_scene, write_scene, SynthConfig};
use prophnet_data::test_support::corrupt::{corrupt, corrupt_text, Rng};
use prophnet_data::{featurize_scenario, ArgoverseMap, FeatureConfig, SceneFiles, TargetSelection};

/// Runs `check` on corrupted copies of `bytes` until `budget` is spent; returns how
/// many inputs were tried and how many were rejected with an error.
fn campaign(
    name: &str,
    bytes: &[u8],
    seed: u64,
    budget: Duration,
    check: &mut dyn FnMut(&[u8]) -> bool,
) -> (usize, usize) {
    campaign_with(name, bytes, seed, budget, corrupt, check)
}

/// [`campaign`] with another corruption (e.g. [`corrupt_text`] for text formats).
fn campaign_with(
    name: &str,
    bytes: &[u8],
    seed: u64,
    budget: Duration,
    mutate: fn(&[u8], &mut Rng) -> Vec<u8>,
    check: &mut dyn FnMut(&[u8]) -> bool,
) -> (usize, usize) {
    let mut rng = Rng(seed);
    let start = Instant::now();
    let (mut tried, mut rejected) = (0, 0);
    while start.elapsed() < budget {
        let input = mutate(bytes, &mut rng);
        let ok = catch_unwind(AssertUnwindSafe(|| check(&input))).unwrap_or_else(|_| {
            panic!("{name}: the reader panicked on input {tried} (seed {seed})")
        });
        tried += 1;
        rejected += usize::from(!ok);
    }
    eprintln!("{name}: {tried} corrupted inputs, {rejected} rejected with an error, no panic");
    (tried, rejected)
}

fn budget() -> Duration {
    let seconds = std::env::var("PROPHNET_CORRUPTION_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    Duration::from_secs_f64(seconds)
}

#[test]
fn scenario_parquet_reader_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let folder = write_scene(&generate_scene(77, &SynthConfig::default()), dir.path()).unwrap();
    let files = SceneFiles::locate(&folder).unwrap();
    let bytes = std::fs::read(&files.scenario).unwrap();
    let map = ArgoverseMap::from_json_file(files.map.as_ref().unwrap()).unwrap();
    let path = dir.path().join("scenario_fuzz.parquet");
    for reader in ScenarioReader::all() {
        let name = format!("scenario parquet ({reader:?} reader)");
        let (tried, _) = campaign(&name, &bytes, 1, budget(), &mut |input| {
            std::fs::write(&path, input).unwrap();
            match load_scenario_parquet_with(&path, reader) {
                // Whatever loads must featurize or fail cleanly too.
                Ok(scenario) => {
                    let _ = featurize_scenario(
                        &scenario,
                        &map,
                        &TargetSelection::Focal,
                        &FeatureConfig::default(),
                    );
                    true
                }
                Err(e) => {
                    assert!(e.to_string().contains("scenario_fuzz.parquet"), "{e}");
                    false
                }
            }
        });
        assert!(tried > 10);
    }
}

#[test]
fn dropped_columns_and_changed_types_are_errors_or_valid() {
    let dir = tempfile::tempdir().unwrap();
    let folder = write_scene(&generate_scene(78, &SynthConfig::default()), dir.path()).unwrap();
    let batch = read_batch(&SceneFiles::locate(&folder).unwrap().scenario);
    let targets = [
        DataType::Utf8,
        DataType::Int8,
        DataType::Float32,
        DataType::Boolean,
        DataType::Binary,
        DataType::LargeUtf8,
    ];
    let path = dir.path().join("scenario_schema.parquet");
    let mut outcomes = (0, 0);
    let mut polars_int8 = 0;
    for column in 0..batch.num_columns() {
        for change in 0..=targets.len() {
            let mut fields = Vec::new();
            let mut columns = Vec::new();
            for (i, (field, array)) in batch
                .schema()
                .fields()
                .iter()
                .zip(batch.columns())
                .enumerate()
            {
                if i != column {
                    fields.push(field.as_ref().clone());
                    columns.push(array.clone());
                } else if change < targets.len() {
                    // A cast that arrow cannot do is a change we skip.
                    let Ok(cast) = arrow::compute::cast(array, &targets[change]) else {
                        continue;
                    };
                    fields.push(Field::new(field.name(), targets[change].clone(), true));
                    columns.push(cast);
                }
            }
            let changed = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap();
            write_batch(&changed, &path);
            // Every reader gives the same answer: the same scenario, or an error.
            let results: Vec<_> = ScenarioReader::all()
                .into_iter()
                .map(|reader| {
                    catch_unwind(|| load_scenario_parquet_with(&path, reader)).unwrap_or_else(
                        |_| panic!("{reader:?}: panic on column {column}, change {change}"),
                    )
                })
                .collect();
            let what = format!(
                "column {column} ({}), change {change}",
                batch.schema().field(column).name()
            );
            for result in &results[1..] {
                match (&results[0], result) {
                    (Ok(a), Ok(b)) => assert_eq!(a, b, "{what}"),
                    (Err(_), Err(_)) => {}
                    // The one known difference: polars, built without its 8-bit
                    // integer types, cannot read an int8 column at all; arrow-rs reads
                    // it (as pandas, and so av2, do).
                    (Err(e), Ok(_))
                        if targets.get(change) == Some(&DataType::Int8)
                            && e.to_string().contains("Int8") =>
                    {
                        polars_int8 += 1
                    }
                    (a, b) => panic!(
                        "the readers disagree on {what}: {:?} vs {:?}",
                        a.as_ref().map(|_| "a scenario"),
                        b.as_ref().map(|_| "a scenario")
                    ),
                }
            }
            match &results[0] {
                Ok(_) => outcomes.0 += 1,
                Err(e) => {
                    assert!(e.to_string().contains("scenario_schema.parquet"), "{e}");
                    outcomes.1 += 1;
                }
            }
        }
    }
    eprintln!(
        "schema changes: {} read (compatible types), {} rejected with an error; \
         the readers agree on all but {polars_int8} int8 columns only arrow-rs reads",
        outcomes.0, outcomes.1
    );
    assert!(outcomes.1 > 0);
}

#[test]
fn map_json_reader_never_panics() {
    let scene = generate_scene(79, &SynthConfig::default());
    let text = scene.map.to_json_string();
    let (tried, _) = campaign("map JSON", text.as_bytes(), 2, budget(), &mut |input| {
        let text = String::from_utf8_lossy(input);
        ArgoverseMap::from_json_str(&text, Path::new("log_map_archive_fuzz.json")).is_ok()
    });
    assert!(tried > 10);
}

#[test]
fn cache_entries_and_shards_never_panic() {
    let scene = generate_scene(80, &SynthConfig::default());
    let samples = featurize_scenario(
        &scene.scenario,
        &scene.map,
        &TargetSelection::FocalAndScored,
        &FeatureConfig::default(),
    )
    .unwrap();
    let entry = encode_entry(&samples);
    let budget = budget();
    campaign("cache entry", &entry, 3, budget / 2, &mut |input| {
        decode_entry(input).is_ok()
    });
    // A whole shard: written, then corrupted on disk, then opened and read.
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("cache");
    let cache = ShardCache::open(&folder, 42).unwrap();
    let mut writer = cache.writer(1 << 30).unwrap();
    for key in 0..4u64 {
        writer.append(key, &samples).unwrap();
    }
    let shard = writer.finish_shard().unwrap().unwrap();
    let bytes = std::fs::read(&shard.path).unwrap();
    campaign("cache shard", &bytes, 4, budget / 2, &mut |input| {
        std::fs::write(&shard.path, input).unwrap();
        let cache = ShardCache::open(&folder, 42).unwrap();
        let mut all_ok = cache.unreadable.is_empty();
        for key in 0..4u64 {
            if let Some(location) = cache.get(key) {
                all_ok &= cache.read(&location).is_ok();
            }
        }
        all_ok
    });
}

#[test]
fn av1_csv_reader_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let written = prophnet_data::synth::write_av1_split(
        dir.path(),
        1,
        5,
        42,
        &SynthConfig::default(),
        &|| {},
    )
    .unwrap();
    // The clock shifted to start at 0 (as some exports do), so that a field turned
    // into `-0` meets a real `0`.
    let text = std::fs::read_to_string(&written[0]).unwrap();
    let first: f64 = text
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let shifted: String = text
        .lines()
        .enumerate()
        .map(|(i, line)| match (i, line.split_once(',')) {
            (0, _) | (_, None) => format!("{line}\n"),
            (_, Some((stamp, rest))) => {
                let t = stamp.parse::<f64>().unwrap() - first;
                format!("{:.1},{rest}\n", (t * 10.0).round() / 10.0)
            }
        })
        .collect();
    let bytes = shifted.into_bytes();
    let config = FeatureConfig::for_dataset(prophnet_data::Dataset::Av1);
    let path = dir.path().join("7.csv");
    let mutate = |input: &[u8], rng: &mut Rng| corrupt_text(input, rng);
    let (tried, rejected) = campaign_with("AV1 CSV", &bytes, 12, budget(), mutate, &mut |input| {
        std::fs::write(&path, input).unwrap();
        match prophnet_data::av1::load_av1_csv(&path) {
            Ok(scenario) => {
                // What loads must featurize or fail with an error naming the scene.
                let _ = featurize_scenario(
                    &scenario,
                    &ArgoverseMap::default(),
                    &TargetSelection::FocalAndScored,
                    &config,
                );
                true
            }
            Err(error) => {
                assert!(error.to_string().contains("7.csv"), "{error}");
                false
            }
        }
    });
    assert!(
        tried > 100 && rejected > 0,
        "{tried} tried, {rejected} rejected"
    );
}

/// A shard whose tail claims an extreme table offset (u64::MAX, 2⁶³, …) or entry
/// count is reported unreadable — the offset arithmetic used to overflow (a panic in
/// debug and test builds).
#[test]
fn shard_tails_with_extreme_offsets_are_unreadable_not_a_panic() {
    let scene = generate_scene(81, &SynthConfig::default());
    let samples = featurize_scenario(
        &scene.scenario,
        &scene.map,
        &TargetSelection::Focal,
        &FeatureConfig::default(),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("cache");
    let cache = ShardCache::open(&folder, 7).unwrap();
    let mut writer = cache.writer(1 << 30).unwrap();
    writer.append(1, &samples).unwrap();
    let shard = writer.finish_shard().unwrap().unwrap();
    let good = std::fs::read(&shard.path).unwrap();
    let n = good.len();
    // The tail: count (u32) | table offset (u64) | table checksum (u64) | magic.
    for (field, range) in [("table offset", n - 20..n - 12), ("count", n - 24..n - 20)] {
        for value in [u64::MAX, u64::MAX - 11, 1 << 63, 1 << 40] {
            let mut bad = good.clone();
            let bytes = value.to_le_bytes();
            bad[range.clone()].copy_from_slice(&bytes[..range.len()]);
            std::fs::write(&shard.path, &bad).unwrap();
            let opened = std::panic::catch_unwind(|| ShardCache::open(&folder, 7).unwrap());
            let opened =
                opened.unwrap_or_else(|_| panic!("{field} = {value}: the reader panicked"));
            assert_eq!(opened.unreadable.len(), 1, "{field} = {value}");
            assert!(opened.get(1).is_none(), "{field} = {value}");
        }
    }
}
