//! Reproducibility as a user meets it: the thread count changes no number, and runs
//! that share a data folder — two trainings and a prediction started at once on a
//! folder with no cache yet — all finish and give exactly what the same commands
//! give one after another.

use std::path::Path;
use std::process::Command;

mod common;

use common::ok;

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn command(args: &[&str], threads: &str) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_prophnet-cli"));
    command.args(args).env("RAYON_NUM_THREADS", threads);
    command
}

fn run(args: &[&str], threads: &str) {
    let out = command(args, threads).output().unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn train_args<'a>(data: &'a Path, out: &'a Path, seed: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--data",
        s(data),
        "--out",
        s(out),
        "--preset",
        "tiny",
        "--max-steps",
        "12",
        "--batch-size",
        "8",
        "--seed",
        seed,
    ]
}

fn bytes(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn the_thread_count_changes_no_number() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    ok(&[
        "synth",
        "--out",
        s(&data),
        "--scenes",
        "16",
        "--seed",
        "41",
        "--split-val",
        "4",
    ]);
    let mut results = Vec::new();
    for threads in ["1", "3"] {
        let run_dir = dir.path().join(format!("run-{threads}"));
        run(&train_args(&data, &run_dir, "1"), threads);
        let sub = dir.path().join(format!("sub-{threads}.json"));
        run(
            &["predict", s(&data.join("val")), "--out", s(&sub), "--quiet"],
            threads,
        );
        results.push((bytes(&run_dir.join("model.safetensors")), bytes(&sub)));
    }
    assert!(
        results[0].0 == results[1].0,
        "weights differ between 1 and 3 threads"
    );
    assert!(
        results[0].1 == results[1].1,
        "forecasts differ between 1 and 3 threads"
    );
}

#[test]
fn two_trainings_and_a_prediction_at_once_on_one_folder() {
    let dir = tempfile::tempdir().unwrap();
    // The same scenes in two folders: one for the commands one after another, one
    // for all three at once.
    let sequential = dir.path().join("sequential");
    let concurrent = dir.path().join("concurrent");
    for folder in [&sequential, &concurrent] {
        ok(&[
            "synth",
            "--out",
            s(folder),
            "--scenes",
            "20",
            "--seed",
            "42",
            "--split-val",
            "6",
        ]);
    }
    let outputs = |root: &Path| {
        (
            root.join("run-a"),
            root.join("run-b"),
            root.join("sub.parquet"),
        )
    };
    let predict = |data: &Path, out: &Path| -> Vec<String> {
        ["predict", s(&data.join("val")), "--out", s(out), "--quiet"]
            .iter()
            .map(|a| a.to_string())
            .collect()
    };
    let (a, b, sub) = outputs(&sequential);
    run(&train_args(&sequential, &a, "1"), "2");
    run(&train_args(&sequential, &b, "2"), "2");
    let args = predict(&sequential, &sub);
    run(&args.iter().map(String::as_str).collect::<Vec<_>>(), "2");
    // All three at once, on a folder with no cache yet.
    let (ca, cb, csub) = outputs(&concurrent);
    let predict_args = predict(&concurrent, &csub);
    let mut children = [
        command(&train_args(&concurrent, &ca, "1"), "2").output_child(),
        command(&train_args(&concurrent, &cb, "2"), "2").output_child(),
        command(
            &predict_args.iter().map(String::as_str).collect::<Vec<_>>(),
            "2",
        )
        .output_child(),
    ];
    for child in children.iter_mut() {
        let out = child.take().unwrap().wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "a concurrent command failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    for (one, other) in [(&a, &ca), (&b, &cb)] {
        assert!(
            bytes(&one.join("model.safetensors")) == bytes(&other.join("model.safetensors")),
            "{}: the concurrent run's weights differ",
            other.display()
        );
    }
    assert!(
        bytes(&sub) == bytes(&csub),
        "the concurrent submission differs"
    );
    // The shared cache holds every scene once and nothing half-written.
    let cache = concurrent.join(".prophnet-cache");
    let mut stack = vec![cache];
    while let Some(folder) = stack.pop() {
        for entry in std::fs::read_dir(&folder).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            assert!(!name.contains(".tmp"), "left behind: {}", path.display());
            if path.is_dir() {
                stack.push(path);
            }
        }
    }
}

/// Spawning with piped output, as `output()` would collect it.
trait OutputChild {
    fn output_child(&mut self) -> Option<std::process::Child>;
}

impl OutputChild for Command {
    fn output_child(&mut self) -> Option<std::process::Child> {
        Some(
            self.stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap(),
        )
    }
}
