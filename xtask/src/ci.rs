//! `cargo xtask ci`: formatting, lints with warnings as errors, the vendored crate's
//! check and candle's gradient tests on it, then the workspace tests.

use anyhow::Result;

use crate::{cargo, run};

pub fn ci() -> Result<()> {
    let mut fmt = cargo();
    fmt.args(["fmt", "--all", "--check"]);
    run(fmt)?;
    let mut clippy = cargo();
    clippy.args([
        "clippy",
        "--workspace",
        "--all-targets",
        "--",
        "-D",
        "warnings",
    ]);
    run(clippy)?;
    crate::vendor::check()?;
    crate::vendor::grad_tests()?;
    let mut test = cargo();
    test.args(["test", "--workspace"]);
    run(test)
}
