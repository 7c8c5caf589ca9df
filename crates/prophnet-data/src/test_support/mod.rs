//! Support for the project's tests, public so that every crate's tests can use it:
//! where the licensed real scenes are ([`real_data`], read in place through
//! `PROPHNET_REAL_DATA`, or the test says SKIPPED) and seeded corruption of files
//! ([`corrupt`], for the reader campaigns). Nothing here is used by the library itself.

pub mod corrupt;
pub mod real_data;

/// The workspace root of the clone under test, from the `CARGO_MANIFEST_DIR` that cargo
/// sets when it runs a test (every crate lies at `crates/<name>`) — not the
/// compile-time `env!` one: a test binary that another clone built into a shared
/// target folder (CI's, with `.ci/run`'s cached target) and that cargo finds fresh here
/// must read this clone's fixtures, not that clone's, which may be gone.
pub fn workspace_root() -> std::path::PathBuf {
    std::path::PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("run by cargo test"))
        .join("../..")
}
