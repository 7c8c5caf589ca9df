//! `synth`: synthetic scenes in the AV2 on-disk format (or AV1 CSV sequences).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use prophnet_data::synth::{
    write_av1_split, write_world, CrosswalkTraffic, RoadNetwork, SynthConfig, World,
};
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
    /// Simulate traffic on the real maps under this folder (AV2 scene folders or
    /// `log_map_archive_*.json` files) instead of the procedural world. Scenes made on
    /// a licensed map are licensed data: --out must lie outside any git repository.
    #[arg(long)]
    maps: Option<PathBuf>,
    /// With --maps: the share of scenes (0–1) from the procedural world instead.
    #[arg(long, default_value_t = 0.0)]
    procedural_share: f64,
    /// With --maps: leave out every map of this city (`austin`, `pittsburgh`,
    /// `washington-dc`, …; repeatable) — for leave-one-city-out evaluation, where no
    /// training map may overlap the held-out city's scenes.
    #[arg(long)]
    leave_out_city: Vec<String>,
    /// With --maps: how drivers and pedestrians meet at crosswalks. `calibrated`: many
    /// pedestrians wait at the kerb and drivers yield to one in their path (the world
    /// the behaviour test holds); `any-pedestrian`: drivers stop for anyone on the
    /// crosswalk (the world the shipped AV2 model was fine-tuned on).
    #[arg(long, value_enum, default_value_t = Crosswalks::Calibrated)]
    crosswalks: Crosswalks,
    /// With --maps: the share (0–1) of the scenes that are not all-way stops whose
    /// intersections are run by two-phase traffic signals (drivers stop for red while
    /// they still can and wait for green); the rest give way to whoever comes first.
    #[arg(long, default_value_t = 0.0)]
    signals: f64,
    /// With --maps: the least share (0–1] of their desired speed drivers keep through
    /// intersections (each draws one between this and 1, eases to it before the
    /// intersection and speeds up behind it); 1: no easing.
    #[arg(long, default_value_t = 1.0)]
    intersection_speed: f64,
    /// With --maps: a focal or scored road user whose route is too short for its drawn
    /// speed keeps that speed for the next 10 tries instead of drawing a new one
    /// (placement otherwise prefers slow road users).
    #[arg(long)]
    keep_drawn_speed: bool,
    /// With --maps: the share (0–1) of vehicles whose desired speed changes once for
    /// no cause on the map, 3–8 s in (half brake to 0–50 %, half speed up to
    /// 120–160 %); the procedural world keeps 0.35
    #[arg(long, default_value_t = prophnet_data::synth::SPEED_CHANGE_SHARE)]
    speed_changes: f64,
}

/// `--crosswalks`: [`CrosswalkTraffic`] on the command line.
#[derive(Clone, Copy, clap::ValueEnum)]
enum Crosswalks {
    Calibrated,
    AnyPedestrian,
}

/// The git work tree that holds `path` (or would, once created), if any.
fn repository_holding(path: &std::path::Path) -> Option<PathBuf> {
    let absolute = std::path::absolute(path).ok()?;
    absolute
        .ancestors()
        .find(|folder| folder.join(".git").exists())
        .map(std::path::Path::to_path_buf)
}

/// The world `args` asks for: procedural, or traffic on the real maps of --maps.
fn world(args: &SynthArgs) -> Result<World> {
    let Some(maps) = &args.maps else {
        return Ok(World::default());
    };
    if !(0.0..=1.0).contains(&args.procedural_share) {
        anyhow::bail!(
            "--procedural-share {} is not a share between 0 and 1",
            args.procedural_share
        );
    }
    if !(0.0..=1.0).contains(&args.speed_changes) {
        anyhow::bail!(
            "--speed-changes {} is not a share between 0 and 1",
            args.speed_changes
        );
    }
    if !(0.0..=1.0).contains(&args.signals) {
        anyhow::bail!("--signals {} is not a share between 0 and 1", args.signals);
    }
    if !(args.intersection_speed > 0.0 && args.intersection_speed <= 1.0) {
        anyhow::bail!(
            "--intersection-speed {} is not a share in (0, 1]",
            args.intersection_speed
        );
    }
    if let Some(repository) = repository_holding(&args.out) {
        anyhow::bail!(
            "--out {} lies inside the git repository {}: scenes simulated on real (licensed) maps must be written outside any repository",
            args.out.display(),
            repository.display()
        );
    }
    let mut networks = RoadNetwork::discover(maps)
        .with_context(|| format!("cannot read the maps under {}", maps.display()))?;
    networks.retain(|network| !args.leave_out_city.contains(&network.city));
    if networks.is_empty() {
        anyhow::bail!(
            "no map under {} is left once {} are left out",
            maps.display(),
            args.leave_out_city.join(", ")
        );
    }
    for network in &networks {
        eprintln!(
            "map {} ({}, {} lanes)",
            network.source.display(),
            network.city,
            network.lane_count()
        );
    }
    Ok(World {
        networks,
        procedural_share: args.procedural_share,
    })
}

pub fn synth(args: SynthArgs) -> Result<()> {
    let config = SynthConfig {
        real_map_crosswalks: match args.crosswalks {
            Crosswalks::Calibrated => CrosswalkTraffic::Calibrated,
            Crosswalks::AnyPedestrian => CrosswalkTraffic::AnyPedestrian,
        },
        real_map_signals: args.signals,
        real_map_intersection_speed: args.intersection_speed,
        real_map_keep_drawn_speed: args.keep_drawn_speed,
        real_map_speed_change_share: args.speed_changes,
        ..SynthConfig::default()
    };
    let world = world(&args)?;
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
            Dataset::Av2 => {
                write_world(&folder, count, seed, &config, &world, &|| bar.inc(1)).map(drop)
            }
            Dataset::Av1 if !world.networks.is_empty() => {
                anyhow::bail!("--maps writes AV2 scenes (maps and all); --format av1 is the procedural world only")
            }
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
