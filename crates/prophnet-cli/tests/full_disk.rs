//! A disk that fills up while the project writes: caching, checkpointing, a
//! submission, reversed AV1 copies. Each ends with a clear error naming the file,
//! leaves no partial file under a final name, and leaves what was there before — the
//! previous cache shards, checkpoint, submission — intact. The full disk is
//! simulated (`PROPHNET_TEST_WRITE_LIMIT`: writes fail once that many bytes are
//! written), and once for real on a small tmpfs where the test can mount one.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;

use common::ok;

/// Runs the binary with writes limited to `limit` bytes; it must fail cleanly.
fn fails_when_full(args: &[&str], limit: u64) -> String {
    let out: Output = Command::new(env!("CARGO_BIN_EXE_prophnet-cli"))
        .args(args)
        .env("PROPHNET_TEST_WRITE_LIMIT", limit.to_string())
        .output()
        .expect("the binary runs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{args:?} should fail on a full disk");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("No space left on device"), "{stderr}");
    stderr
}

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Every file under `root` with its bytes.
fn snapshot(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                out.push((path.clone(), std::fs::read(&path).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// Temporary files (`.name.tmp…`) anywhere under `root`.
fn temporary_files(root: &Path) -> Vec<PathBuf> {
    snapshot(root)
        .into_iter()
        .map(|(p, _)| p)
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().contains(".tmp"))
        })
        .collect()
}

fn synth(out: &Path, scenes: &str, seed: &str) {
    ok(&[
        "synth",
        "--out",
        s(out),
        "--scenes",
        scenes,
        "--seed",
        seed,
        "--split-val",
        "2",
    ]);
}

fn train_args<'a>(data: &'a Path, run: &'a Path, config: &'a Path, steps: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--data",
        s(data),
        "--out",
        s(run),
        "--preset",
        "tiny",
        "--train-config",
        s(config),
        "--max-steps",
        steps,
    ]
}

#[test]
fn a_full_disk_while_caching_keeps_the_shards_there_were() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    synth(&data, "6", "31");
    let config = dir.path().join("train.json");
    std::fs::write(&config, r#"{"batch_size": 4}"#).unwrap();
    ok(&train_args(&data, &dir.path().join("run1"), &config, "1"));
    let cache = data.join(".prophnet-cache");
    let before = snapshot(&cache);
    assert!(before
        .iter()
        .any(|(p, _)| p.extension().is_some_and(|e| e == "pns")));
    // The split grows; caching the new scenes meets a full disk.
    let more = dir.path().join("more");
    synth(&more, "4", "77");
    for entry in std::fs::read_dir(more.join("train")).unwrap() {
        let entry = entry.unwrap();
        std::fs::rename(entry.path(), data.join("train").join(entry.file_name())).unwrap();
    }
    let run2 = dir.path().join("run2");
    let err = fails_when_full(&train_args(&data, &run2, &config, "1"), 2_000);
    assert!(err.contains(".pns"), "the error names the shard: {err}");
    let without_lock = |files: Vec<(PathBuf, Vec<u8>)>| -> Vec<(PathBuf, Vec<u8>)> {
        files
            .into_iter()
            .filter(|(p, _)| !p.ends_with(".build.lock"))
            .collect()
    };
    let (after, before) = (without_lock(snapshot(&cache)), without_lock(before));
    assert_eq!(
        after, before,
        "the shards there were are untouched, none added"
    );
    // Room again: the run caches the new scenes and trains.
    ok(&train_args(&data, &run2, &config, "1"));
}

#[test]
fn a_full_disk_while_checkpointing_keeps_the_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    synth(&data, "8", "32");
    let config = dir.path().join("train.json");
    std::fs::write(&config, r#"{"batch_size": 4, "checkpoint_every": 2}"#).unwrap();
    let run = dir.path().join("run");
    ok(&train_args(&data, &run, &config, "4"));
    let pointer = std::fs::read_to_string(run.join("checkpoint.json")).unwrap();
    let checkpoints = run.join("checkpoints");
    let before = snapshot(&checkpoints);
    let checkpoint_bytes: usize = before.iter().map(|(_, b)| b.len()).sum::<usize>() / 2;
    let mut resume = train_args(&data, &run, &config, "8");
    resume.push("--resume");
    let err = fails_when_full(&resume, checkpoint_bytes as u64 / 2);
    assert!(
        err.contains(s(&run)),
        "the error names a file of the run: {err}"
    );
    assert_eq!(
        std::fs::read_to_string(run.join("checkpoint.json")).unwrap(),
        pointer,
        "the pointer still names the last complete checkpoint"
    );
    for (path, bytes) in &before {
        assert_eq!(
            &std::fs::read(path).unwrap(),
            bytes,
            "{} changed",
            path.display()
        );
    }
    assert!(
        temporary_files(&run).is_empty(),
        "{:?}",
        temporary_files(&run)
    );
    // Room again: the run resumes from that checkpoint.
    ok(&resume);
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("trainer_state.json")).unwrap())
            .unwrap();
    assert_eq!(state["global_step"], 8);
}

#[test]
fn a_full_disk_while_writing_a_submission_keeps_the_old_one() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    synth(&data, "1", "33");
    let val = data.join("val");
    for name in ["sub.parquet", "sub.json"] {
        let out = dir.path().join(name);
        ok(&["predict", s(&val), "--out", s(&out), "--quiet"]);
        let old = std::fs::read(&out).unwrap();
        let err = fails_when_full(&["predict", s(&val), "--out", s(&out), "--quiet"], 100);
        assert!(err.contains(name), "the error names the submission: {err}");
        assert_eq!(
            std::fs::read(&out).unwrap(),
            old,
            "{name}: the old file is intact"
        );
        assert!(temporary_files(dir.path()).is_empty(), "{name}");
    }
}

#[test]
fn a_full_disk_while_reversing_leaves_no_copies() {
    let dir = tempfile::tempdir().unwrap();
    let av1 = dir.path().join("av1");
    ok(&[
        "synth",
        "--format",
        "av1",
        "--out",
        s(&av1),
        "--scenes",
        "6",
        "--seed",
        "34",
    ]);
    let out = dir.path().join("reversed");
    let err = fails_when_full(&["reverse-av1", s(&av1), "--out", s(&out)], 4_000);
    assert!(err.contains(".csv"), "the error names a file: {err}");
    let left: Vec<_> = std::fs::read_dir(&out).unwrap().collect();
    assert!(left.is_empty(), "no copies, no temporary files: {left:?}");
}

/// The same on a real full disk: a 64 KiB tmpfs (where this process may mount one).
#[test]
fn a_real_full_disk_on_a_small_tmpfs() {
    let dir = tempfile::tempdir().unwrap();
    let mount = dir.path().join("small-disk");
    std::fs::create_dir_all(&mount).unwrap();
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
        .arg(&mount)
        .output();
    if !mounted.as_ref().is_ok_and(|o| o.status.success()) {
        eprintln!("SKIPPED a_real_full_disk_on_a_small_tmpfs: cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN); the simulated full disk tests cover the same paths");
        return;
    }
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(self.0).status();
        }
    }
    let _unmount = Unmount(&mount);
    let data = dir.path().join("data");
    ok(&[
        "synth",
        "--out",
        s(&data),
        "--scenes",
        "1",
        "--seed",
        "35",
        "--split-val",
        "12",
    ]);
    let out = mount.join("sub.json");
    let result = Command::new(env!("CARGO_BIN_EXE_prophnet-cli"))
        .args([
            "predict",
            s(&data.join("val")),
            "--multi-agent",
            "--out",
            s(&out),
            "--quiet",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(
        !result.status.success(),
        "a 64 KiB disk cannot hold the submission"
    );
    assert!(
        !stderr.contains("panicked") && stderr.contains("sub.json"),
        "{stderr}"
    );
    let left: Vec<_> = std::fs::read_dir(&mount).unwrap().collect();
    assert!(left.is_empty(), "no partial file: {left:?}");
}
