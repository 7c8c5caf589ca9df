//! `prophnet-cli reverse-av1`: time-reversed copies of AV1 training sequences (every
//! track played backwards, [`prophnet_data::av1::time_reversed`]) — a map-free
//! augmentation that doubles the training trajectories. The copies go into their own
//! folder, named `<sequence id + offset>.csv`; nothing is overwritten.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use prophnet_data::av1::{
    load_av1_csv, sequence_id_of, time_reversed, write_av1_csv, AV1_SEQUENCE_STEPS,
};
use rayon::prelude::*;

use crate::progress::progress_bar;

#[derive(clap::Args)]
pub struct ReverseArgs {
    /// A folder of AV1 sequence CSVs (e.g. AV1/train).
    input: PathBuf,
    /// Where the reversed copies go (created; must not hold files of the same names).
    #[arg(long)]
    out: PathBuf,
    /// Added to each sequence id to name its copy (keeps the ids apart from the
    /// originals' when both sit in one training folder).
    #[arg(long, default_value_t = 1_000_000)]
    id_offset: u64,
}

pub fn reverse_av1(args: ReverseArgs) -> Result<()> {
    let mut inputs: Vec<(PathBuf, u64)> = std::fs::read_dir(&args.input)
        .with_context(|| format!("cannot read the folder {}", args.input.display()))?
        .filter_map(|entry| entry.ok())
        .map(|entry| entry.path())
        .filter_map(|path| sequence_id_of(&path).map(|id| (path, id)))
        .collect();
    inputs.sort();
    if inputs.is_empty() {
        bail!(
            "{}: no AV1 sequence files (<sequence id>.csv)",
            args.input.display()
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let named: Vec<(PathBuf, u64, PathBuf)> = inputs
        .into_iter()
        .map(|(path, id)| {
            let new_id = id.checked_add(args.id_offset).with_context(|| {
                format!("{}: sequence id {id} + offset overflows", path.display())
            })?;
            Ok((path, new_id, args.out.join(format!("{new_id}.csv"))))
        })
        .collect::<Result<_>>()?;
    // Refuse before writing anything: no user file is overwritten, no partial output.
    if let Some((_, _, existing)) = named.iter().find(|(_, _, out)| out.exists()) {
        bail!(
            "{} already exists; pick an empty --out folder or another --id-offset",
            existing.display()
        );
    }
    let bar = progress_bar(named.len(), "reverse");
    let reversed: Vec<Result<Option<String>>> = named
        .par_iter()
        .map(|(path, new_id, out)| {
            let scenario = load_av1_csv(path)?;
            let result = match time_reversed(&scenario, *new_id, path) {
                Ok(reversed) => {
                    write_av1_csv(&reversed, 0, AV1_SEQUENCE_STEPS, out)?;
                    None
                }
                // An incomplete sequence (a test-split file) is reported, not fatal.
                Err(error) => Some(error.to_string()),
            };
            bar.inc(1);
            Ok(result)
        })
        .collect();
    bar.finish_and_clear();
    let mut skipped = Vec::new();
    let mut failure = None;
    for result in reversed {
        match result {
            Ok(Some(why)) => skipped.push(why),
            Ok(None) => {}
            Err(error) => {
                failure.get_or_insert(error);
            }
        }
    }
    if let Some(error) = failure {
        // A bad input file: take back every copy this run wrote (none existed before).
        for (_, _, out) in &named {
            let _ = std::fs::remove_file(out);
        }
        return Err(error.context("no reversed copies were kept"));
    }
    for why in skipped.iter().take(5) {
        eprintln!("skipped: {why}");
    }
    eprintln!(
        "wrote {} time-reversed sequences to {} ({} skipped)",
        named.len() - skipped.len(),
        args.out.display(),
        skipped.len()
    );
    Ok(())
}
