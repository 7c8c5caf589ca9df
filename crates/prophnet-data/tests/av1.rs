//! The Argoverse 1 reader: the real sample CSVs (read in place through
//! `PROPHNET_REAL_DATA`), synthetic AV1-format sequences, and bad files.

use std::path::Path;

use prophnet_data::av1::{
    load_av1_csv, time_reversed, write_av1_csv, AV1_CURRENT_STEP, AV1_SEQUENCE_STEPS,
};
use prophnet_data::dataset::SplitDataset;
use prophnet_data::synth::{generate_scene, write_av1_split, SynthConfig};
use prophnet_data::test_support::real_data::real_av1_sequences_or_skip;
use prophnet_data::{
    discover_scenes, featurize_scenario, load_scene, ArgoverseMap, Dataset, FeatureConfig,
    ObjectCategory, ObjectType, SceneFiles, TargetSelection,
};

/// Rows of a CSV counted independently of the reader: (rows, AGENT rows, unique timestamps).
fn count_rows(path: &Path) -> (usize, usize, usize) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let kind = header.iter().position(|h| *h == "OBJECT_TYPE").unwrap();
    let ts = header.iter().position(|h| *h == "TIMESTAMP").unwrap();
    let (mut rows, mut agent) = (0, 0);
    let mut stamps = std::collections::BTreeSet::new();
    for line in lines {
        let fields: Vec<&str> = line.split(',').collect();
        rows += 1;
        agent += usize::from(fields[kind] == "AGENT");
        stamps.insert(fields[ts].to_string());
    }
    (rows, agent, stamps.len())
}

#[test]
fn real_av1_samples_load_and_featurize() {
    let Some(files) = real_av1_sequences_or_skip("real_av1_samples_load_and_featurize") else {
        return;
    };
    let config = FeatureConfig::for_dataset(Dataset::Av1);
    for path in &files {
        let scenario = load_av1_csv(path).unwrap_or_else(|e| panic!("{e}"));
        let (rows, agent_rows, stamps) = count_rows(path);
        assert_eq!(stamps, AV1_SEQUENCE_STEPS, "{}", path.display());
        assert_eq!(
            scenario
                .tracks
                .iter()
                .map(|t| t.states.len())
                .sum::<usize>(),
            rows
        );
        assert_eq!(scenario.current_step(), Some(AV1_CURRENT_STEP));
        let focal = scenario.focal_track().unwrap();
        assert_eq!(focal.states.len(), agent_rows);
        assert_eq!(focal.category, ObjectCategory::Focal);
        assert!(scenario
            .tracks
            .iter()
            .any(|t| t.object_type == ObjectType::Vehicle && t.track_id.ends_with("0000")));
        assert_eq!(
            scenario.scenario_id,
            path.file_stem().unwrap().to_str().unwrap()
        );
        let (loaded, map) = load_scene(path).unwrap();
        assert_eq!(loaded, scenario);
        assert_eq!(map, ArgoverseMap::default());
        let samples =
            featurize_scenario(&scenario, &map, &TargetSelection::FocalAndScored, &config).unwrap();
        let s = &samples[0];
        assert_eq!(s.history_mask.len(), 20);
        assert_eq!(s.future_mask.len(), 30);
        assert!(
            s.future_mask.iter().all(|m| *m == 1),
            "AGENT is observed 5 s"
        );
        assert!(s.history_mask.iter().all(|m| *m == 1));
        assert_eq!(s.num_polylines(), 0);
        // The frame's origin is the AGENT at t0, its x axis the derived heading.
        let at_t0 = focal.state_at(AV1_CURRENT_STEP).unwrap();
        assert_eq!(s.meta.origin, at_t0.position);
        assert_eq!(&s.history[19 * 6..19 * 6 + 2], &[0.0, 0.0]);
        assert!(s.history[19 * 6 + 3].abs() < 1e-4, "velocity along x at t0");
        // Extra training targets: every track observed at all 50 steps.
        let full = scenario
            .tracks
            .iter()
            .filter(|t| t.states.len() == AV1_SEQUENCE_STEPS && t.track_id != focal.track_id)
            .count();
        assert_eq!(samples.len(), 1 + full, "{}", path.display());
    }
    // The folder is one split of 5 sequences.
    let folder = files[0].parent().unwrap();
    let found = discover_scenes(folder).unwrap();
    assert_eq!(found.scenes.len(), files.len());
    assert!(found.scenes.iter().all(|f| f.dataset() == Dataset::Av1));
}

#[test]
fn synthetic_av1_sequences_match_their_scene() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig::default();
    let written = write_av1_split(dir.path(), 3, 7, 100, &config, &|| {}).unwrap();
    assert_eq!(written[0], dir.path().join("100.csv"));
    for (i, path) in written.iter().enumerate() {
        let scenario = load_av1_csv(path).unwrap();
        let scene = generate_scene(7 + i as u64, &config);
        let original = scene.scenario.focal_track().unwrap();
        let focal = scenario.focal_track().unwrap();
        assert_eq!(focal.track_id, original.track_id);
        for state in &focal.states {
            let source = original.state_at(state.timestep + 30).unwrap();
            assert!((state.position[0] - source.position[0]).abs() < 1e-9);
        }
        assert_eq!(scenario.current_step(), Some(19));
    }
    let mut set = SplitDataset::open(
        dir.path(),
        FeatureConfig::for_dataset(Dataset::Av1),
        TargetSelection::FocalAndScored,
        Some(&dir.path().join("cache")),
    )
    .unwrap();
    let mut skips = prophnet_data::skip::SkipLog::default();
    let stats = set
        .build_cache(&|_| {}, prophnet_data::skip::OnBadScene::Fail, &mut skips)
        .unwrap();
    assert_eq!(stats.scenes, 3);
    assert!(stats.samples > 3);
    // AV2 features on AV1 files are refused per scene, naming the file.
    let err = prophnet_data::dataset::featurize_files(
        &SceneFiles::for_file(&written[0]).unwrap(),
        &TargetSelection::Focal,
        &FeatureConfig::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("100.csv") && err.contains("av1 scene"),
        "{err}"
    );
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// A valid sequence of `steps` steps: AGENT moving east at 10 m/s, one OTHERS.
fn sequence(steps: usize) -> String {
    let mut text = String::from("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n");
    for s in 0..steps {
        let t = 100.0 + s as f64 * 0.1;
        text.push_str(&format!("{t:.1},a,AGENT,{},5.0,PIT\n", s as f64));
        text.push_str(&format!(
            "{t:.1},b,OTHERS,3.0,{},PIT\n",
            2.0 + s as f64 * 0.5
        ));
    }
    text
}

#[test]
fn bad_av1_files_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let good = write(dir.path(), "1.csv", &sequence(50));
    let scenario = load_av1_csv(&good).unwrap();
    let agent = scenario.focal_track().unwrap();
    assert!((agent.state_at(19).unwrap().velocity[0] - 10.0).abs() < 1e-9);
    assert!(agent.state_at(19).unwrap().heading.abs() < 1e-12);
    let other = scenario.track("b").unwrap();
    assert!((other.state_at(5).unwrap().heading - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    // A test-split sequence (20 steps) loads, with no future.
    let test = load_av1_csv(&write(dir.path(), "2.csv", &sequence(20))).unwrap();
    assert!(!test.has_future(19));
    assert_eq!(test.future_capacity(19), 30);

    let cases: Vec<(&str, String, &str)> = vec![
        (
            "3.csv",
            sequence(50).replace("TIMESTAMP,", "TIME,"),
            "TIMESTAMP",
        ),
        ("4.csv", sequence(50).replace("AGENT", "OTHERS"), "no AGENT"),
        (
            "5.csv",
            sequence(50).replace("b,OTHERS", "b,AGENT"),
            "2 AGENT tracks",
        ),
        (
            "6.csv",
            sequence(50).replacen(",5.0,PIT", ",abc,PIT", 1),
            "`abc` is not a number",
        ),
        ("7.csv", sequence(19), "19 timestamps"),
        ("8.csv", sequence(51), "at most 50"),
        (
            "9.csv",
            sequence(50).replacen("OTHERS", "CAR", 1),
            "not AGENT, AV or OTHERS",
        ),
        ("10.csv", String::new(), "TIMESTAMP"),
    ];
    for (name, text, expected) in cases {
        let path = write(dir.path(), name, &text);
        let err = load_av1_csv(&path).unwrap_err().to_string();
        assert!(
            err.contains(name) && err.contains(expected),
            "{name}: {err}"
        );
    }
    let err = load_av1_csv(&write(dir.path(), "seq.csv", &sequence(50)))
        .unwrap_err()
        .to_string();
    assert!(err.contains("<sequence id>.csv"), "{err}");
}

/// `0` and `-0` are one timestamp (IEEE says they are equal): a sequence whose clock
/// starts at 0 and that writes one row's `0` as `-0` loads with both rows at step 0.
/// (The reader used to panic on it: its sort and its lookup disagreed on −0.)
#[test]
fn signed_zero_timestamps_are_one_step() {
    let dir = tempfile::tempdir().unwrap();
    let shifted: String = sequence(50)
        .lines()
        .enumerate()
        .map(|(i, line)| {
            if i == 0 {
                return format!("{line}\n");
            }
            let (stamp, rest) = line.split_once(',').unwrap();
            let t: f64 = stamp.parse::<f64>().unwrap() - 100.0;
            format!("{:.1},{rest}\n", (t * 10.0).round() / 10.0)
        })
        .collect();
    assert!(shifted.contains("\n0.0,a,AGENT"), "{shifted}");
    let signed = shifted.replacen("\n0.0,b,OTHERS", "\n-0,b,OTHERS", 1);
    assert_ne!(signed, shifted);
    for (name, text) in [("11.csv", &shifted), ("12.csv", &signed)] {
        let path = write(dir.path(), name, text);
        let scenario = load_av1_csv(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(scenario.track("b").unwrap().states[0].timestep, 0, "{name}");
        assert_eq!(scenario.focal_track().unwrap().states.len(), 50, "{name}");
        assert_eq!(scenario.start_timestamp, Some(0.0), "{name}");
    }
    // The real sample files, shifted the same way (where the licensed data is here).
    if let Some(samples) = prophnet_data::test_support::real_data::real_av1_sequences_or_skip(
        "signed_zero_timestamps_are_one_step (real samples)",
    ) {
        let text = std::fs::read_to_string(&samples[0]).unwrap();
        let mut lines = text.lines();
        let header = lines.next().unwrap();
        let column = header.split(',').position(|c| c == "TIMESTAMP").unwrap();
        let rows: Vec<Vec<String>> = lines
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect();
        let first = rows
            .iter()
            .map(|r| r[column].parse::<f64>().unwrap())
            .fold(f64::INFINITY, f64::min);
        let mut out = format!("{header}\n");
        for (i, row) in rows.iter().enumerate() {
            let mut row = row.clone();
            let t = row[column].parse::<f64>().unwrap() - first;
            row[column] = if t == 0.0 && i % 2 == 1 {
                "-0".to_string()
            } else {
                format!("{t:.6}")
            };
            out.push_str(&row.join(","));
            out.push('\n');
        }
        let path = write(dir.path(), "13.csv", &out);
        let scenario = load_av1_csv(&path).unwrap_or_else(|e| panic!("13.csv: {e}"));
        assert!(scenario.focal_track().unwrap().state_at(0).is_some());
    }
}

/// The mirror augmentation equals featurizing the mirrored scene (y → −y of every
/// position and velocity, heading → −heading), its segment features equal those of
/// the mirrored points, and mirroring twice gives the sample back.
#[test]
fn mirroring_a_sample_is_featurizing_the_mirrored_scene() {
    let dir = tempfile::tempdir().unwrap();
    let written = write_av1_split(dir.path(), 2, 21, 1, &SynthConfig::default(), &|| {}).unwrap();
    let config = FeatureConfig::for_dataset(Dataset::Av1);
    for path in &written {
        let scenario = load_av1_csv(path).unwrap();
        let mut mirrored = scenario.clone();
        for track in &mut mirrored.tracks {
            for state in &mut track.states {
                state.position[1] = -state.position[1];
                state.velocity[1] = -state.velocity[1];
                state.heading = -state.heading;
            }
        }
        let map = ArgoverseMap::default();
        let selection = TargetSelection::FocalAndScored;
        let samples = featurize_scenario(&scenario, &map, &selection, &config).unwrap();
        let expected = featurize_scenario(&mirrored, &map, &selection, &config).unwrap();
        for (sample, expected) in samples.iter().zip(&expected) {
            let mut sample = sample.clone();
            sample.mirror();
            for (a, b) in sample.history.iter().zip(&expected.history) {
                assert!((a - b).abs() < 1e-4, "{a} vs {b}");
            }
            for (a, b) in sample.neighbors.iter().zip(&expected.neighbors) {
                assert!((a - b).abs() < 1e-4, "{a} vs {b}");
            }
            for (a, b) in sample.future.iter().zip(&expected.future) {
                assert!((a - b).abs() < 1e-4, "{a} vs {b}");
            }
        }
    }
    // With a road graph: segment features follow the mirrored points; twice = identity.
    let scene = generate_scene(4, &SynthConfig::default());
    let features = FeatureConfig::default();
    let sample = featurize_scenario(
        &scene.scenario,
        &scene.map,
        &TargetSelection::Focal,
        &features,
    )
    .unwrap()
    .remove(0);
    assert!(sample.num_polylines() > 0);
    let mut mirrored = sample.clone();
    mirrored.mirror();
    let p = features.segments_per_polyline;
    let width = features.segment_features();
    for i in 0..sample.num_polylines() {
        let points = &mirrored.polyline_points[i * (p + 1) * 2..(i + 1) * (p + 1) * 2];
        for s in 0..p {
            let mut recomputed = Vec::new();
            prophnet_data::geometry::segment_features(
                [points[2 * s] as f64, points[2 * s + 1] as f64],
                [points[2 * s + 2] as f64, points[2 * s + 3] as f64],
                features.segment_sincos,
                &mut recomputed,
            );
            let stored = &mirrored.polylines[(i * p + s) * width..(i * p + s + 1) * width];
            for (j, (a, b)) in stored.iter().zip(&recomputed).enumerate() {
                let close = (a - b).abs() < 1e-3
                    || (j == 6 && ((a - b).abs() - 2.0 * std::f32::consts::PI).abs() < 1e-3);
                assert!(close, "polyline {i} segment {s} feature {j}: {a} vs {b}");
            }
        }
    }
    assert_ne!(mirrored, sample);
    mirrored.mirror();
    assert_eq!(mirrored, sample);
}

/// The rotation augmentation equals featurizing with the frame's x axis turned by
/// −angle (the target's t0 heading lowered by the angle): every position, velocity,
/// heading, future point and segment feature agrees, except the target's own t0
/// heading (0 in the turned frame, `angle` in the rotated sample by construction);
/// rotating back gives the sample again.
#[test]
fn rotating_a_sample_is_featurizing_in_a_turned_frame() {
    let angle = 0.3f32;
    let scene = generate_scene(4, &SynthConfig::default());
    let features = FeatureConfig::default();
    let t0 = features.history_steps - 1;
    let mut turned = scene.scenario.clone();
    let focal = turned.focal_track_id.clone();
    let track = turned
        .tracks
        .iter_mut()
        .find(|t| t.track_id == focal)
        .unwrap();
    let state = track.states.iter_mut().find(|s| s.timestep == t0).unwrap();
    state.heading -= f64::from(angle);
    let featurize = |scenario| {
        featurize_scenario(scenario, &scene.map, &TargetSelection::Focal, &features)
            .unwrap()
            .remove(0)
    };
    let sample = featurize(&scene.scenario);
    let expected = featurize(&turned);
    assert!(sample.num_polylines() > 0 && sample.num_neighbors() > 0);
    assert_eq!(sample.polyline_kinds, expected.polyline_kinds);
    let mut rotated = sample.clone();
    rotated.rotate(angle);
    let close = |what: &str, a: &[f32], b: &[f32], skip: &dyn Fn(usize) -> bool| {
        assert_eq!(a.len(), b.len(), "{what}");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            if skip(i) {
                continue;
            }
            let angle_wrap = (x - y).abs() - 2.0 * std::f32::consts::PI;
            assert!(
                (x - y).abs() < 2e-3 || angle_wrap.abs() < 2e-3,
                "{what}[{i}]: {x} vs {y}"
            );
        }
    };
    let t0_heading = |i: usize| i / 6 == t0 && i % 6 >= 4;
    close("history", &rotated.history, &expected.history, &t0_heading);
    close(
        "neighbors",
        &rotated.neighbors,
        &expected.neighbors,
        &|_| false,
    );
    close("future", &rotated.future, &expected.future, &|_| false);
    close(
        "polylines",
        &rotated.polylines,
        &expected.polylines,
        &|_| false,
    );
    close(
        "polyline points",
        &rotated.polyline_points,
        &expected.polyline_points,
        &|_| false,
    );
    let t0_state = &rotated.history[t0 * 6..t0 * 6 + 6];
    assert!((t0_state[4] - angle.sin()).abs() < 1e-5 && (t0_state[5] - angle.cos()).abs() < 1e-5);
    rotated.rotate(-angle);
    close("rotated back", &rotated.history, &sample.history, &|_| {
        false
    });
    close(
        "rotated back",
        &rotated.polylines,
        &sample.polylines,
        &|_| false,
    );
}

#[test]
fn a_time_reversed_sequence_is_the_drive_backwards_and_reads_back_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let mut files = write_av1_split(dir.path(), 2, 11, 1, &SynthConfig::default(), &|| {}).unwrap();
    match real_av1_sequences_or_skip("a_time_reversed_sequence_is_the_drive_backwards") {
        Some(real) => files.extend(real),
        None => eprintln!("SKIPPED the real AV1 samples: synthetic sequences only"),
    }
    for path in &files {
        let scenario = load_av1_csv(path).unwrap();
        let reversed = time_reversed(&scenario, 1_000_000, path).unwrap();
        assert_eq!(reversed.scenario_id, "1000000");
        for (track, back) in scenario.tracks.iter().zip(&reversed.tracks) {
            assert_eq!(track.track_id, back.track_id);
            assert_eq!(track.category, back.category, "full tracks stay targets");
            assert_eq!(track.states.len(), back.states.len());
            for state in &back.states {
                let source = track
                    .state_at(AV1_SEQUENCE_STEPS - 1 - state.timestep)
                    .unwrap();
                assert_eq!(state.position, source.position);
                assert_eq!(state.observed, state.timestep <= AV1_CURRENT_STEP);
            }
        }
        // The AGENT now drives the other way: at the new t0 (old step 30) its velocity
        // is about the negated velocity there.
        let old = scenario.focal_track().unwrap().state_at(30).unwrap();
        let new = reversed.focal_track().unwrap().state_at(19).unwrap();
        let speed = old.velocity[0].hypot(old.velocity[1]);
        let sum = (old.velocity[0] + new.velocity[0]).hypot(old.velocity[1] + new.velocity[1]);
        assert!(sum <= 0.5 * speed + 0.5, "{path:?}: {old:?} vs {new:?}");
        // Written and read back: the same scenario (kinematics derived as the reader
        // does); reversed twice: the original positions.
        let out = dir.path().join("1000000.csv");
        write_av1_csv(&reversed, 0, AV1_SEQUENCE_STEPS, &out).unwrap();
        let read = load_av1_csv(&out).unwrap();
        assert_eq!(read.tracks.len(), reversed.tracks.len());
        for a in &read.tracks {
            let b = reversed.track(&a.track_id).unwrap();
            assert_eq!(a.states.len(), b.states.len());
            for (x, y) in a.states.iter().zip(&b.states) {
                assert_eq!(
                    (x.timestep, x.position, x.observed),
                    (y.timestep, y.position, y.observed)
                );
                assert!((x.velocity[0] - y.velocity[0]).abs() < 1e-6);
                assert!((x.heading - y.heading).abs() < 1e-6);
            }
        }
        let twice = time_reversed(&reversed, 7, path).unwrap();
        for (a, b) in twice.tracks.iter().zip(&scenario.tracks) {
            let positions = |t: &prophnet_data::Track| {
                t.states
                    .iter()
                    .map(|s| (s.timestep, s.position))
                    .collect::<Vec<_>>()
            };
            assert_eq!(positions(a), positions(b));
        }
    }
    // A test-split file (20 steps) has nothing to reverse: refused, naming the file.
    let text = std::fs::read_to_string(&files[0]).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    let mut stamps: Vec<f64> = lines
        .clone()
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    stamps.sort_by(f64::total_cmp);
    stamps.dedup();
    let cut = stamps[19];
    let short: Vec<&str> = std::iter::once(header)
        .chain(lines.filter(|l| l.split(',').next().unwrap().parse::<f64>().unwrap() <= cut))
        .collect();
    let test_file = dir.path().join("5.csv");
    std::fs::write(&test_file, short.join("\n")).unwrap();
    let scenario = load_av1_csv(&test_file).unwrap();
    let err = time_reversed(&scenario, 9, &test_file)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("5.csv") && err.contains("20 of the 50"),
        "{err}"
    );
}

#[test]
fn av1_sequences_on_av2_timeline_join_an_av2_split() {
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("train");
    let config = SynthConfig::default();
    prophnet_data::synth::write_split(&split, 2, 40, &config, &|| {}).unwrap();
    let av1 = write_av1_split(&split.join("av1"), 2, 7, 100, &config, &|| {}).unwrap();
    let av2_features = FeatureConfig {
        include_scored_targets: true,
        ..FeatureConfig::default()
    };
    let mut mixed_features = av2_features.clone();
    mixed_features.av1_in_av2_timeline = true;
    // Off, the config JSON (and so every cache key) is what it was without the switch.
    assert!(!serde_json::to_string(&av2_features)
        .unwrap()
        .contains("av1_in_av2_timeline"));
    assert_ne!(av2_features.fingerprint(), mixed_features.fingerprint());

    // One AV1 sequence: the AV1-shaped sample is the last 20 history steps and the
    // first 30 future steps of the AV2-shaped one; the rest is masked.
    let files = SceneFiles::for_file(&av1[0]).unwrap();
    let native = prophnet_data::dataset::featurize_files(
        &files,
        &TargetSelection::FocalAndScored,
        &FeatureConfig {
            include_scored_targets: true,
            ..FeatureConfig::for_dataset(Dataset::Av1)
        },
    )
    .unwrap();
    let placed = prophnet_data::dataset::featurize_files(
        &files,
        &TargetSelection::FocalAndScored,
        &mixed_features,
    )
    .unwrap();
    assert_eq!(native.len(), placed.len());
    assert!(placed.len() > 1, "the AGENT and fully observed neighbours");
    for (native, placed) in native.iter().zip(&placed) {
        assert_eq!(native.meta.track_id, placed.meta.track_id);
        assert_eq!(native.meta.origin, placed.meta.origin);
        assert_eq!(placed.meta.object_type, ObjectType::Vehicle);
        assert_eq!(placed.history_mask.len(), 50);
        assert!(placed.history_mask[..30].iter().all(|m| *m == 0));
        assert_eq!(&placed.history_mask[30..], &native.history_mask[..]);
        assert_eq!(&placed.history[30 * 6..], &native.history[..]);
        assert_eq!(placed.future_mask.len(), 60);
        assert_eq!(&placed.future_mask[..30], &native.future_mask[..]);
        assert!(placed.future_mask[30..].iter().all(|m| *m == 0));
        assert_eq!(&placed.future[..60], &native.future[..]);
        assert!(placed.polylines.is_empty(), "AV1 has no map");
    }

    // The split folder with both: the AV2 scenes and the AV1 sub-folder all featurize
    // with the switch; without it the AV1 sequences are refused, naming the file.
    let mut set = SplitDataset::open(
        &split,
        mixed_features,
        TargetSelection::FocalAndScored,
        Some(&dir.path().join("cache")),
    )
    .unwrap();
    assert_eq!(set.len(), 4);
    let mut skips = prophnet_data::skip::SkipLog::default();
    let stats = set
        .build_cache(&|_| {}, prophnet_data::skip::OnBadScene::Fail, &mut skips)
        .unwrap();
    assert_eq!(stats.scenes, 4);
    let err =
        prophnet_data::dataset::featurize_files(&files, &TargetSelection::Focal, &av2_features)
            .unwrap_err()
            .to_string();
    assert!(
        err.contains("100.csv") && err.contains("av1 scene"),
        "{err}"
    );
}
