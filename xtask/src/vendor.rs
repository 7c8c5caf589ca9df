//! `cargo xtask vendor`: keeps `vendor/candle-core` honest. The folder must be exactly
//! the registry's candle-core 0.11.1 with the patches in `vendor/patches/` applied in
//! name order, one patch per change (each says why and which upstream issue or pull
//! request it corresponds to). `--check` rebuilds that tree from the published crate
//! (downloaded by this task, since `[patch.crates-io]` keeps cargo from fetching it,
//! and verified against the SHA-256 of crates.io's index) and fails on any difference,
//! so a hand edit inside `vendor/` cannot go unnoticed; `--write` regenerates the
//! folder the same way (after changing a patch); `--grad-tests` runs candle's own
//! gradient tests against the patched copy.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};

use crate::{cargo, root, run};

const CRATE: &str = "candle-core";
const VERSION: &str = "0.11.1";
/// The crate file's SHA-256, as crates.io's index gives it (`cksum`).
const SHA256: &str = "d11c8be87cfbaef9ebb62fb3f850d1fc8e00cc1d11d393fdbe55a4d5c2cdb325";

#[derive(clap::Args)]
pub struct VendorArgs {
    /// Fail when vendor/candle-core differs from the published crate + patches.
    #[arg(long)]
    check: bool,
    /// Rebuild vendor/candle-core from the published crate + patches.
    #[arg(long, conflicts_with = "check")]
    write: bool,
    /// Run candle's gradient tests (`tests/grad_tests.rs`) on the patched copy.
    #[arg(long)]
    grad_tests: bool,
}

pub fn vendor(args: VendorArgs) -> Result<()> {
    if !(args.check || args.write || args.grad_tests) {
        bail!("say what to do: --check, --write and/or --grad-tests");
    }
    if args.write {
        write()?;
    }
    if args.check {
        check()?;
    }
    if args.grad_tests {
        grad_tests()?;
    }
    Ok(())
}

fn vendored() -> PathBuf {
    root().join("vendor").join(CRATE)
}

/// The published crate file: cached under the user's cache folder, downloaded when
/// absent; its SHA-256 must be the index's.
fn published_crate() -> Result<PathBuf> {
    let cache = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|home| PathBuf::from(home).join(".cache")))
        .unwrap_or_else(std::env::temp_dir)
        .join("prophnet-vendor");
    std::fs::create_dir_all(&cache)
        .with_context(|| format!("cannot create {}", cache.display()))?;
    let file = cache.join(format!("{CRATE}-{VERSION}.crate"));
    if !file.is_file() || sha256_of(&file)? != SHA256 {
        let url = format!("https://static.crates.io/crates/{CRATE}/{CRATE}-{VERSION}.crate");
        let partial = cache.join(format!(".{CRATE}-{VERSION}.crate.part"));
        eprintln!("downloading {url}");
        let status = Command::new("curl")
            .args([
                "--fail",
                "--silent",
                "--show-error",
                "--location",
                "--retry",
                "3",
                "-o",
            ])
            .arg(&partial)
            .arg(&url)
            .status()
            .context("cannot run curl to download the published crate (is curl installed?)")?;
        if !status.success() {
            bail!("downloading {url} failed ({status})");
        }
        std::fs::rename(&partial, &file)
            .with_context(|| format!("cannot move the download to {}", file.display()))?;
    }
    let sum = sha256_of(&file)?;
    if sum != SHA256 {
        bail!(
            "{}: SHA-256 {sum}, but crates.io's index says {SHA256} for {CRATE} {VERSION}; not using it",
            file.display()
        );
    }
    Ok(file)
}

fn sha256_of(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(format!("{:x}", Sha256::digest(&bytes)))
}

/// The patches in name order.
fn patches() -> Result<Vec<PathBuf>> {
    let dir = root().join("vendor/patches");
    let mut patches: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|path| path.extension().is_some_and(|e| e == "patch"))
        .collect();
    patches.sort();
    Ok(patches)
}

/// A scratch folder holding the published crate with the patches applied; returns
/// (scratch folder, the crate's tree inside it).
fn rebuild() -> Result<(PathBuf, PathBuf)> {
    let crate_file = published_crate()?;
    let scratch = std::env::temp_dir().join(format!("prophnet-vendor-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch)?;
    let archive = std::fs::File::open(&crate_file)?;
    tar::Archive::new(flate2::read::GzDecoder::new(archive))
        .unpack(&scratch)
        .with_context(|| format!("cannot unpack {}", crate_file.display()))?;
    let tree = scratch.join(format!("{CRATE}-{VERSION}"));
    for patch in patches()? {
        let status = Command::new("git")
            .args(["apply", "--whitespace=nowarn", "-p1"])
            .arg(&patch)
            .current_dir(&tree)
            .status()
            .context("cannot run git apply")?;
        if !status.success() {
            bail!(
                "{} does not apply to the published {CRATE} {VERSION} (or to the patches before it)",
                patch.display()
            );
        }
    }
    Ok((scratch, tree))
}

/// Every file under `dir` by its relative path (sorted).
fn files_under(dir: &Path) -> Result<BTreeMap<String, PathBuf>> {
    fn walk(dir: &Path, root: &Path, out: &mut BTreeMap<String, PathBuf>) -> Result<()> {
        for entry in
            std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))?
        {
            let path = entry?.path();
            if path.is_dir() {
                walk(&path, root, out)?;
            } else {
                let relative = path.strip_prefix(root)?.to_string_lossy().into_owned();
                out.insert(relative, path);
            }
        }
        Ok(())
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out)?;
    Ok(out)
}

/// Fails, listing every difference, when vendor/candle-core is not the published
/// crate with the patches applied.
pub fn check() -> Result<()> {
    let (scratch, tree) = rebuild()?;
    let result = compare(&tree, &vendored());
    let _ = std::fs::remove_dir_all(&scratch);
    let differences = result?;
    if !differences.is_empty() {
        bail!(
            "vendor/{CRATE} is not {CRATE} {VERSION} + vendor/patches/*.patch:\n  {}\nput every change in a patch of its own (vendor/README.md) and run `cargo xtask vendor --write`",
            differences.join("\n  ")
        );
    }
    eprintln!(
        "vendor/{CRATE} = the published {CRATE} {VERSION} (SHA-256 {}…) + {} patch(es): identical",
        &SHA256[..12],
        patches()?.len()
    );
    Ok(())
}

fn compare(expected: &Path, actual: &Path) -> Result<Vec<String>> {
    let (want, have) = (files_under(expected)?, files_under(actual)?);
    let mut differences = Vec::new();
    for (name, path) in &want {
        match have.get(name) {
            None => differences.push(format!("{name}: missing")),
            Some(other) => {
                if std::fs::read(path)? != std::fs::read(other)? {
                    differences.push(format!("{name}: differs"));
                }
            }
        }
    }
    for name in have.keys().filter(|name| !want.contains_key(*name)) {
        differences.push(format!("{name}: not in the published crate"));
    }
    Ok(differences)
}

/// Replaces vendor/candle-core by the published crate with the patches applied.
fn write() -> Result<()> {
    let (scratch, tree) = rebuild()?;
    let target = vendored();
    let result = (|| -> Result<()> {
        if target.exists() {
            std::fs::remove_dir_all(&target)?;
        }
        for (name, path) in files_under(&tree)? {
            let out = target.join(&name);
            std::fs::create_dir_all(out.parent().expect("a file has a folder"))?;
            std::fs::copy(&path, &out)?;
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    result?;
    eprintln!("rebuilt {}", target.display());
    Ok(())
}

/// candle's own gradient tests on the patched copy (its own lock file and
/// dev-dependencies).
pub fn grad_tests() -> Result<()> {
    let mut test = cargo();
    test.args(["test", "--manifest-path"])
        .arg(vendored().join("Cargo.toml"))
        .args(["--locked", "--test", "grad_tests"]);
    run(test)
}
