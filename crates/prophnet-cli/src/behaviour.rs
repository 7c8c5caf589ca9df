//! `behaviour`: how the road users of a folder of scenes move (speed at t0 by type,
//! acceleration, yaw rate, time stopped, turning focal agents, slowing vehicles that
//! stop, distance from constant velocity by speed, lateral offset from the lanes), for
//! comparing the synthetic world with real data.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use prophnet_data::behaviour::{Behaviour, BehaviourMeter, Kinematics, Summary};
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::SceneFiles;
use rayon::prelude::*;

use crate::input::discover;

#[derive(Args)]
pub struct BehaviourArgs {
    /// A folder of scenes (AV2 scenario folders or AV1 CSVs), or one scene.
    data: PathBuf,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// Measure at most this many scenes.
    #[arg(long)]
    max_scenes: Option<usize>,
}

/// Measures the scenes of `data` (unreadable ones skipped with a warning).
pub fn measure(data: &std::path::Path, max_scenes: Option<usize>) -> Result<Behaviour> {
    let mut skips = SkipLog::default();
    let (mut scenes, _) = discover(data, OnBadScene::Skip, &mut skips)?;
    if let Some(limit) = max_scenes {
        scenes.truncate(limit);
    }
    let mut meter = BehaviourMeter::default();
    for part in scenes.chunks(256) {
        let loaded: Vec<_> = part
            .par_iter()
            .map(|files: &SceneFiles| {
                let scenario = files.load_scenario()?;
                let map = match &files.map {
                    Some(_) => Some(files.load_map()?),
                    None => None,
                };
                Ok::<_, prophnet_data::DataError>((scenario, map))
            })
            .collect();
        for (files, result) in part.iter().zip(loaded) {
            match result {
                Ok((scenario, map)) => meter.add(&scenario, map.as_ref()),
                Err(error) => skips.record(&files.scenario, error, OnBadScene::Skip)?,
            }
        }
    }
    if !skips.is_empty() {
        eprintln!("{}", skips.summary());
    }
    Ok(meter.finish())
}

pub fn behaviour(args: BehaviourArgs) -> Result<()> {
    let measured = measure(&args.data, args.max_scenes)
        .with_context(|| format!("cannot measure {}", args.data.display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&measured)?);
        return Ok(());
    }
    println!(
        "{} scenes; {} focal agents with a future, {:.1} % of them turn (> 30°)",
        measured.scenes,
        measured.focal_with_future,
        100.0 * measured.focal_turning_share
    );
    println!("  group          n   speed t0 m/s (p10 / median / p90)   |accel| m/s² (median / p90)   |yaw rate| °/s (median / p90)   stopped share (median / p90)");
    let row = |name: &str, k: &Kinematics| {
        let q = |s: &Summary| format!("{:>5.2} / {:>5.2} / {:>5.2}", s.p10, s.median, s.p90);
        let m = |s: &Summary| format!("{:>5.2} / {:>5.2}", s.median, s.p90);
        println!(
            "  {name:<12} {:>4}   {}                  {}                   {}                   {}",
            k.speed_t0.count,
            q(&k.speed_t0),
            m(&k.abs_longitudinal_acceleration),
            m(&k.abs_yaw_rate),
            m(&k.stopped_share)
        );
    };
    row("focal", &measured.focal);
    row("focal veh.", &measured.focal_vehicles);
    for (kind, k) in &measured.by_type {
        row(kind, k);
    }
    println!(
        "  vehicles slowing at t0 (≥ 3 m/s, ≥ 1 m/s slower than 1 s before): {}, {:.1} % of them stop within 2.5 s; speed 2.5 s on ÷ speed at t0: p10 {:.2}, median {:.2}, p90 {:.2}",
        measured.slowing_vehicles,
        100.0 * measured.slowing_vehicles_stopping_share,
        measured.slowing_vehicles_speed_ratio.p10,
        measured.slowing_vehicles_speed_ratio.median,
        measured.slowing_vehicles_speed_ratio.p90
    );
    println!(
        "  distance from constant velocity after {:.1} s, by speed at t0 (n: median / p90 m):",
        measured.constant_velocity_horizon_s
    );
    for band in &measured.constant_velocity_deviation {
        let speeds = match band.to_speed {
            Some(to) => format!("{}–{to} m/s", band.from_speed),
            None => format!("≥ {} m/s", band.from_speed),
        };
        println!(
            "    {speeds:<12} {:>6}: {:>6.2} / {:>6.2}",
            band.deviation.count, band.deviation.median, band.deviation.p90
        );
    }
    let lateral = &measured.vehicle_lateral_offset;
    if lateral.count > 0 {
        println!(
            "  moving vehicles' distance to the nearest centerline at t0: median {:.2} m, p90 {:.2} m ({} vehicles)",
            lateral.median, lateral.p90, lateral.count
        );
    }
    Ok(())
}
