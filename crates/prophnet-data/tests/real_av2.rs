//! The real AV2 scenes (licensed, read in place from `PROPHNET_REAL_DATA`; see
//! `prophnet_data::test_support::real_data`): every scene loads and featurizes, the synthetic files
//! have the dataset's schema, and one scene's numbers and featurized focal sample are
//! checked against values computed independently here.

use std::path::{Path, PathBuf};

use prophnet_data::av2_parquet::{
    av2_arrow_schema, load_scenario_parquet_with, ScenarioReader, AV2_COLUMNS,
};
use prophnet_data::dataset::SplitDataset;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::synth::{generate_scene, write_scene, SynthConfig};
use prophnet_data::test_support::real_data::real_av2_scenes_or_skip;
use prophnet_data::{
    featurize_scenario, load_scene, scenario_files, FeatureConfig, ObjectCategory, SceneFiles,
    TargetSelection,
};

const AUSTIN: &str = "0a1e6f0a-1817-4a98-b02e-db8c9327d151";
const TEST_SPLIT: &str = "0a0af725-fbc3-41de-b969-3be718f694e2";

fn scene(scenes: &[PathBuf], id: &str) -> PathBuf {
    scenes
        .iter()
        .find(|p| p.ends_with(id))
        .cloned()
        .unwrap_or_else(|| panic!("the real data lacks scene {id}"))
}

fn arrow_schema(parquet: &Path) -> arrow::datatypes::SchemaRef {
    let file = std::fs::File::open(parquet).unwrap();
    parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .schema()
        .clone()
}

#[test]
fn every_real_scene_loads_and_featurizes() {
    let Some(scenes) = real_av2_scenes_or_skip("every_real_scene_loads_and_featurizes") else {
        return;
    };
    assert_eq!(scenes.len(), 7);
    let config = FeatureConfig::default();
    for folder in &scenes {
        let (scenario, map) =
            load_scene(folder).unwrap_or_else(|e| panic!("{}: {e}", folder.display()));
        assert_eq!(scenario.current_step(), Some(49), "{}", folder.display());
        assert_eq!(scenario.num_timestamps, Some(110));
        assert!(!map.lane_segments.is_empty());
        let samples =
            featurize_scenario(&scenario, &map, &TargetSelection::FocalAndScored, &config)
                .unwrap_or_else(|e| panic!("{}: {e}", folder.display()));
        assert_eq!(samples[0].meta.track_id, scenario.focal_track_id);
        assert_eq!(samples[0].meta.category, ObjectCategory::Focal);
        for s in &samples {
            s.check_consistent().unwrap();
            assert_eq!(s.history.len(), 50 * 6);
            assert_eq!(s.history_mask[49], 1, "every target is observed at t0");
            assert!(s.num_neighbors() <= 32 && s.num_polylines() <= 128);
            assert!(s.num_polylines() > 0, "{}: no polyline", folder.display());
            assert_eq!(s.polylines.len(), s.num_polylines() * 10 * 9);
            assert_eq!(s.future.len(), 60 * 2);
            let finite = s.history.iter().chain(&s.neighbors).chain(&s.polylines);
            assert!(finite.into_iter().all(|v| v.is_finite()));
            // Masked steps hold zeros, never data.
            for (step, m) in s.history_mask.iter().enumerate() {
                if *m == 0 {
                    assert!(s.history[step * 6..step * 6 + 6].iter().all(|v| *v == 0.0));
                }
            }
            for (step, m) in s.neighbor_mask.iter().enumerate() {
                if *m == 0 {
                    assert!(s.neighbors[step * 6..step * 6 + 6]
                        .iter()
                        .all(|v| *v == 0.0));
                }
            }
        }
        let test_split = folder.ends_with(TEST_SPLIT);
        assert_eq!(scenario.has_future(49), !test_split);
        assert_eq!(samples[0].has_future(), !test_split);
        if !test_split {
            assert!(samples[0].future_mask.iter().all(|m| *m == 1));
        }
    }
    // The real scenes as one split: the discovery finds each with its own map.
    let root = scenes[0].parent().unwrap();
    let files = scenario_files(root).unwrap();
    assert_eq!(files.len(), 7);
    for f in &files {
        let id = f
            .scenario
            .parent()
            .unwrap()
            .file_name()
            .unwrap()
            .to_str()
            .unwrap();
        assert!(f
            .map
            .as_ref()
            .unwrap()
            .ends_with(format!("log_map_archive_{id}.json")));
    }
}

/// The two scenario readers (polars, arrow-rs alone — what the Python wheel builds)
/// give the same scenario for every real scene and for synthetic scenes of every
/// object kind.
#[test]
fn both_readers_read_every_scene_alike() {
    let dir = tempfile::tempdir().unwrap();
    let mut parquets: Vec<PathBuf> = (0..12u64)
        .map(|seed| {
            let folder =
                write_scene(&generate_scene(seed, &SynthConfig::default()), dir.path()).unwrap();
            SceneFiles::locate(&folder).unwrap().scenario
        })
        .collect();
    let real = real_av2_scenes_or_skip("both_readers_read_every_scene_alike (real part)");
    if let Some(scenes) = &real {
        assert_eq!(scenes.len(), 7);
        parquets.extend(
            scenes
                .iter()
                .map(|s| SceneFiles::locate(s).unwrap().scenario),
        );
    }
    let readers = ScenarioReader::all();
    assert!(readers.len() >= 2, "this test needs the polars feature");
    for parquet in &parquets {
        let first = load_scenario_parquet_with(parquet, readers[0]).unwrap();
        assert!(!first.tracks.is_empty());
        for reader in &readers[1..] {
            let other = load_scenario_parquet_with(parquet, *reader).unwrap();
            assert_eq!(other, first, "{} ({reader:?})", parquet.display());
        }
    }
    eprintln!(
        "{} scenario files read alike by {readers:?} ({} real)",
        parquets.len(),
        real.map_or(0, |r| r.len())
    );
}

#[test]
fn real_split_through_the_cache() {
    let Some(scenes) = real_av2_scenes_or_skip("real_split_through_the_cache") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let root = scenes[0].parent().unwrap();
    let config = FeatureConfig::default();
    let mut set = SplitDataset::open(
        root,
        config.clone(),
        TargetSelection::Focal,
        Some(dir.path()),
    )
    .unwrap();
    let stats = set
        .build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
        .unwrap();
    assert_eq!((stats.scenes, stats.samples, stats.cache_hits), (7, 7, 0));
    assert_eq!(
        stats.samples_with_future, 6,
        "the test-split scene has no future"
    );
    let set = SplitDataset::open(
        root,
        config.clone(),
        TargetSelection::Focal,
        Some(dir.path()),
    )
    .unwrap();
    assert_eq!(set.cached_scenes(), 7);
    for (i, folder) in scenes.iter().enumerate() {
        let (cached, hit) = set.load_scene(i).unwrap();
        assert!(hit);
        let (scenario, map) = load_scene(folder).unwrap();
        let fresh = featurize_scenario(&scenario, &map, &TargetSelection::Focal, &config).unwrap();
        assert_eq!(cached, fresh);
    }
}

#[test]
fn synthetic_files_have_the_real_schema() {
    let Some(scenes) = real_av2_scenes_or_skip("synthetic_files_have_the_real_schema") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let folder = write_scene(&generate_scene(3, &SynthConfig::default()), dir.path()).unwrap();
    let synthetic = arrow_schema(&scenario_files(&folder).unwrap()[0].scenario);
    let fields = |schema: &arrow::datatypes::Schema| -> Vec<(String, String)> {
        schema
            .fields()
            .iter()
            .map(|f| (f.name().clone(), f.data_type().to_string()))
            .collect()
    };
    assert_eq!(fields(&synthetic), fields(&av2_arrow_schema()));
    let mut compared = 0;
    for folder in &scenes {
        let files = scenario_files(folder).unwrap();
        let real = arrow_schema(&files[0].scenario);
        if real.fields().len() == AV2_COLUMNS.len() {
            assert_eq!(fields(&real), fields(&synthetic), "{}", folder.display());
            compared += 1;
        } else {
            // The av2-api test file: the 16 columns first, then map_id and slice_id.
            assert_eq!(fields(&real)[..16], fields(&synthetic)[..]);
        }
    }
    assert_eq!(
        compared, 6,
        "six scenes are the dataset's own 16-column files"
    );
}

#[test]
fn real_fixture_loads_with_its_numbers() {
    let Some(scenes) = real_av2_scenes_or_skip("real_fixture_loads_with_its_numbers") else {
        return;
    };
    let fixture_dir = || scene(&scenes, AUSTIN);
    let (scenario, map) = load_scene(&fixture_dir()).unwrap();
    assert_eq!(scenario.scenario_id, AUSTIN);
    assert_eq!(scenario.city.as_deref(), Some("austin"));
    assert!(scenario.map_id.is_some());
    assert!(scenario.slice_id.is_some());
    assert_eq!(scenario.focal_track_id, "138951");
    assert_eq!(scenario.tracks.len(), 58);
    assert_eq!(map.lane_segments.len(), 71);
    assert_eq!(map.pedestrian_crossings.len(), 6);
    assert_eq!(map.drivable_areas.len(), 2);
    assert_eq!(scenario.num_timestamps, Some(110));
    let rows: usize = scenario.tracks.iter().map(|t| t.states.len()).sum();
    assert_eq!(rows, 2434);
    let focal = scenario.focal_track().unwrap();
    assert_eq!(focal.states.len(), 110);
    let counts = scenario.object_type_counts();
    assert_eq!(counts.values().sum::<usize>(), 58);
    assert!(counts.contains_key("vehicle") && counts.contains_key("pedestrian"));
    // The parquet path works as well as the folder.
    let parquet = fixture_dir().join(format!("scenario_{AUSTIN}.parquet"));
    let (again, _) = load_scene(&parquet).unwrap();
    assert_eq!(again, scenario);
}

#[test]
fn focal_sample_matches_independent_computation() {
    let Some(scenes) = real_av2_scenes_or_skip("focal_sample_matches_independent_computation")
    else {
        return;
    };
    let (scenario, map) = load_scene(&scene(&scenes, AUSTIN)).unwrap();
    let config = FeatureConfig::default();
    let samples = featurize_scenario(&scenario, &map, &TargetSelection::Focal, &config).unwrap();
    assert_eq!(samples.len(), 1);
    let s = &samples[0];
    let focal = scenario.focal_track().unwrap();
    let now = focal.state_at(49).unwrap();
    let (x0, y0, th) = (now.position[0], now.position[1], now.heading);
    // Independent frame: rotate by −θ0 about the t0 position.
    let local = |x: f64, y: f64| {
        let (dx, dy) = (x - x0, y - y0);
        (
            dx * th.cos() + dy * th.sin(),
            -dx * th.sin() + dy * th.cos(),
        )
    };
    // t0 of the history is the origin, heading east.
    let t0 = 49 * 6;
    assert!(s.history[t0].abs() < 1e-4 && s.history[t0 + 1].abs() < 1e-4);
    assert!((s.history[t0 + 4]).abs() < 1e-6 && (s.history[t0 + 5] - 1.0).abs() < 1e-6);
    // An early history step and the last future step.
    let early = focal.state_at(10).unwrap();
    let (ex, ey) = local(early.position[0], early.position[1]);
    assert!((f64::from(s.history[10 * 6]) - ex).abs() < 1e-3);
    assert!((f64::from(s.history[10 * 6 + 1]) - ey).abs() < 1e-3);
    let v = early.velocity;
    let vx = v[0] * th.cos() + v[1] * th.sin();
    assert!((f64::from(s.history[10 * 6 + 2]) - vx).abs() < 1e-3);
    let last = focal.state_at(109).unwrap();
    let (fx, fy) = local(last.position[0], last.position[1]);
    assert!((f64::from(s.future[59 * 2]) - fx).abs() < 1e-3);
    assert!((f64::from(s.future[59 * 2 + 1]) - fy).abs() < 1e-3);
    assert!(s.future_mask.iter().all(|m| *m == 1));
    // Neighbours are nearest first and within the radius.
    assert!(s.num_neighbors() > 0 && s.num_neighbors() <= 32);
    let dists: Vec<f32> = (0..s.num_neighbors())
        .map(|i| {
            let b = (i * 50 + 49) * 6;
            (s.neighbors[b].powi(2) + s.neighbors[b + 1].powi(2)).sqrt()
        })
        .collect();
    assert!(dists.windows(2).all(|w| w[0] <= w[1] + 1e-4), "{dists:?}");
    assert!(dists.iter().all(|d| *d <= 50.0 + 1e-3));
    // Polylines: P = 10 segments × 9 features each; nearest first.
    assert!(s.num_polylines() > 10 && s.num_polylines() <= 128);
    assert_eq!(s.polylines.len(), s.num_polylines() * 10 * 9);
    // Recompute the first segment of the first polyline from its stored points:
    // [(a−b)/|a−b|, |c|, c/|c|, |a−c|, α, sin α, cos α].
    let pts = &s.polyline_points;
    let (ax, ay, bx, by) = (
        f64::from(pts[0]),
        f64::from(pts[1]),
        f64::from(pts[2]),
        f64::from(pts[3]),
    );
    let len = ((ax - bx).powi(2) + (ay - by).powi(2)).sqrt();
    let t = (-(ax * (bx - ax) + ay * (by - ay)) / (len * len)).clamp(0.0, 1.0);
    let (cx, cy) = (ax + t * (bx - ax), ay + t * (by - ay));
    let cn = (cx * cx + cy * cy).sqrt();
    let alpha = (by - ay).atan2(bx - ax);
    let expected = [
        (ax - bx) / len,
        (ay - by) / len,
        cn,
        cx / cn,
        cy / cn,
        ((ax - cx).powi(2) + (ay - cy).powi(2)).sqrt(),
        alpha,
        alpha.sin(),
        alpha.cos(),
    ];
    for (i, e) in expected.iter().enumerate() {
        assert!(
            (f64::from(s.polylines[i]) - e).abs() < 2e-3,
            "feature {i}: {} vs {e}",
            s.polylines[i]
        );
    }
    // The resampled points of a polyline are equally spaced.
    let seg = |j: usize| {
        let k = j * 2;
        ((pts[k + 2] - pts[k]).powi(2) + (pts[k + 3] - pts[k + 1]).powi(2)).sqrt()
    };
    for j in 1..10 {
        assert!((seg(j) - seg(0)).abs() < 1e-2 * seg(0).max(1.0));
    }
    // The first polyline is the nearest: no other is closer to the origin than its |c| minimum.
    let min_c = (0..10)
        .map(|j| s.polylines[j * 9 + 2])
        .fold(f32::INFINITY, f32::min);
    for l in 1..s.num_polylines() {
        let other = (0..10)
            .map(|j| s.polylines[(l * 10 + j) * 9 + 2])
            .fold(f32::INFINITY, f32::min);
        assert!(other + 1e-3 >= min_c);
    }
    // Round trip to the map frame.
    let back = s
        .meta
        .frame()
        .to_map([f64::from(s.future[118]), f64::from(s.future[119])]);
    assert!((back[0] - last.position[0]).abs() < 1e-3 && (back[1] - last.position[1]).abs() < 1e-3);
}

#[test]
fn scored_targets_and_track_selection() {
    let Some(scenes) = real_av2_scenes_or_skip("scored_targets_and_track_selection") else {
        return;
    };
    let (scenario, map) = load_scene(&scene(&scenes, AUSTIN)).unwrap();
    let config = FeatureConfig::default();
    let all =
        featurize_scenario(&scenario, &map, &TargetSelection::FocalAndScored, &config).unwrap();
    assert_eq!(all[0].meta.track_id, "138951");
    assert!(all.len() >= 2, "the fixture has a scored track");
    let one = featurize_scenario(
        &scenario,
        &map,
        &TargetSelection::Track(all[1].meta.track_id.clone()),
        &config,
    )
    .unwrap();
    assert_eq!(one[0], all[1]);
}

/// Mean |second difference| of consecutive positions (m per step²) over the vehicle
/// tracks of some scenarios: the tracking jitter plus real changes of motion.
fn vehicle_jitter(scenarios: &[prophnet_data::Scenario]) -> f64 {
    let (mut total, mut count) = (0f64, 0usize);
    for scenario in scenarios {
        for track in scenario
            .tracks
            .iter()
            .filter(|t| t.object_type == prophnet_data::ObjectType::Vehicle)
        {
            for w in track.states.windows(3) {
                if w[2].timestep != w[0].timestep + 2 {
                    continue;
                }
                let d = |k: usize| w[2].position[k] - 2.0 * w[1].position[k] + w[0].position[k];
                total += d(0).hypot(d(1));
                count += 1;
            }
        }
    }
    total / count.max(1) as f64
}

/// The synthetic world's tracking noise is like the real files': the vehicles' mean
/// |second difference| of position is within a factor of 2 of the real scenes'.
#[test]
fn synthetic_tracks_are_as_smooth_as_real_ones() {
    let Some(scenes) = real_av2_scenes_or_skip("synthetic_tracks_are_as_smooth_as_real_ones")
    else {
        return;
    };
    let real: Vec<_> = scenes.iter().map(|s| load_scene(s).unwrap().0).collect();
    let synthetic: Vec<_> = (0..40)
        .map(|seed| generate_scene(seed, &SynthConfig::default()).scenario)
        .collect();
    let (real, synthetic) = (vehicle_jitter(&real), vehicle_jitter(&synthetic));
    eprintln!("mean |second difference| of vehicle positions: real {real:.4}, synthetic {synthetic:.4} m/step²");
    assert!(
        synthetic > 0.5 * real && synthetic < 2.0 * real,
        "real {real:.4} vs synthetic {synthetic:.4}"
    );
}
