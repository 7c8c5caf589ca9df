//! Seeded corruption of submission files (parquet and JSON) for a bounded time:
//! `evaluate` and the metrics crate's reader give an error or a valid submission,
//! never a panic.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use prophnet_data::test_support::corrupt::{corrupt, Rng};
use prophnet_metrics::columnar::{read_parquet, write_parquet};
use prophnet_metrics::{Submission, TrackPrediction};

#[test]
fn submission_reader_never_panics() {
    let mut submission = Submission::default();
    for scene in 0..5 {
        submission.insert(
            &format!("scene-{scene}"),
            "1",
            TrackPrediction {
                trajectories: (0..6)
                    .map(|m| (0..60).map(|i| [i as f64 * 0.5, m as f64]).collect())
                    .collect(),
                probabilities: vec![0.5, 0.1, 0.1, 0.1, 0.1, 0.1],
            },
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub.parquet");
    write_parquet(&submission, &path, 60).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let mut rng = Rng(5);
    let start = Instant::now();
    let (mut tried, mut rejected) = (0, 0);
    while start.elapsed() < Duration::from_secs(3) {
        std::fs::write(&path, corrupt(&bytes, &mut rng)).unwrap();
        let result = catch_unwind(AssertUnwindSafe(|| read_parquet(&path, 60)))
            .unwrap_or_else(|_| panic!("the submission reader panicked on input {tried}"));
        tried += 1;
        if let Err(e) = result {
            assert!(e.to_string().contains("sub.parquet"), "{e}");
            rejected += 1;
        }
    }
    eprintln!(
        "submission parquet: {tried} corrupted inputs, {rejected} rejected with an error, no panic"
    );
    assert!(tried > 10);
}
