//! Running the built `prophnet-cli` binary from the integration tests.

#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// The workspace root, from the `CARGO_MANIFEST_DIR` that cargo sets when it runs
/// the test — not the compile-time one: a test binary built in another clone that
/// shares the target folder (CI's clone, with `.ci/run`'s cached target) and found fresh here must
/// read this clone's fixtures, not that clone's (which may be gone).
pub fn repo_root() -> PathBuf {
    PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("run by cargo test")).join("../..")
}

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_prophnet-cli"))
}

pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("the binary runs")
}

/// Runs a command that must succeed; returns (stdout, stderr).
pub fn ok_with_stderr(args: &[&str]) -> (String, String) {
    let out = run(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Runs a command that must succeed; returns its stdout.
pub fn ok(args: &[&str]) -> String {
    ok_with_stderr(args).0
}

/// Runs a command that must fail without a panic; returns its stderr.
pub fn fails(args: &[&str]) -> String {
    let out = run(args);
    assert!(!out.status.success(), "{args:?} should fail");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!stderr.contains("panicked"), "{stderr}");
    stderr
}
