//! `synth`: synthetic scenes in the AV2 on-disk format (or AV1 CSV sequences).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use prophnet_data::synth::{write_av1_split, write_split, SynthConfig};
use prophnet_data::Dataset;

use crate::progress::progress_bar;

#[derive(Args)]
pub struct SynthArgs {
    /// Output folder (with --split-val: DIR/train and DIR/val).
    #[arg(long)]
    out: PathBuf,
    /// Number of (training) scenes.
    #[arg(long, default_value_t = 100)]
    scenes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also write this many validation scenes (seeds disjoint from training).
    #[arg(long)]
    split_val: Option<usize>,
    /// av2 (scenario parquet + map JSON) or av1 (one CSV per sequence, no map).
    #[arg(long, default_value = "av2")]
    format: String,
}

pub fn synth(args: SynthArgs) -> Result<()> {
    let config = SynthConfig::default();
    let splits: Vec<(PathBuf, usize, u64)> = match args.split_val {
        Some(val) => vec![
            (args.out.join("train"), args.scenes, args.seed),
            (args.out.join("val"), val, args.seed.wrapping_add(1 << 40)),
        ],
        None => vec![(args.out.clone(), args.scenes, args.seed)],
    };
    let dataset = Dataset::parse(&args.format)
        .with_context(|| format!("unknown --format `{}` (av2, av1)", args.format))?;
    for (index, (folder, count, seed)) in splits.into_iter().enumerate() {
        let bar = progress_bar(count, "synth");
        let start = std::time::Instant::now();
        match dataset {
            Dataset::Av2 => write_split(&folder, count, seed, &config, &|| bar.inc(1)).map(drop),
            Dataset::Av1 => {
                // Sequence ids: 1.. for training, 1,000,001.. for validation.
                let first_id = 1 + index as u64 * 1_000_000;
                write_av1_split(&folder, count, seed, first_id, &config, &|| bar.inc(1)).map(drop)
            }
        }
        .with_context(|| format!("cannot write scenes into {}", folder.display()))?;
        bar.finish_and_clear();
        println!(
            "wrote {count} scenes to {} in {:.1}s",
            folder.display(),
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
