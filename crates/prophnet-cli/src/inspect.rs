//! `inspect`: a scene summarised, or its featurized sample with the arrays' shapes.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use prophnet_data::{
    featurize_scenario, load_scene, Dataset, FeatureConfig, SceneFiles, TargetSelection,
};
use serde_json::json;

#[derive(Args)]
pub struct InspectArgs {
    /// A scenario folder, scenario parquet or AV1 sequence CSV.
    scene: PathBuf,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// Show the featurized sample (arrays with their shapes).
    #[arg(long)]
    features: bool,
    /// The target track for --features (default: the focal track).
    #[arg(long)]
    track: Option<String>,
}

pub fn inspect(args: InspectArgs) -> Result<()> {
    let (scenario, map) = load_scene(&args.scene)?;
    let dataset = SceneFiles::locate(&args.scene)?.dataset();
    if args.features {
        let config = FeatureConfig::for_dataset(dataset);
        let selection = args
            .track
            .clone()
            .map_or(TargetSelection::Focal, TargetSelection::Track);
        let samples = featurize_scenario(&scenario, &map, &selection, &config)
            .with_context(|| format!("cannot featurize {}", args.scene.display()))?;
        let s = &samples[0];
        let (t, p, f) = (
            config.history_steps,
            config.segments_per_polyline,
            config.segment_features(),
        );
        let value = json!({
            "scenario_id": s.meta.scenario_id, "track_id": s.meta.track_id,
            "object_type": s.meta.object_type.as_str(), "origin": s.meta.origin, "heading": s.meta.heading,
            "history": {"shape": [t, 6], "data": s.history},
            "history_mask": {"shape": [t], "data": s.history_mask},
            "neighbors": {"shape": [s.num_neighbors(), t, 6], "data": s.neighbors},
            "neighbor_mask": {"shape": [s.num_neighbors(), t], "data": s.neighbor_mask},
            "neighbor_types": {"shape": [s.num_neighbors()], "data": s.neighbor_types},
            "polylines": {"shape": [s.num_polylines(), p, f], "data": s.polylines},
            "polyline_kinds": {"shape": [s.num_polylines()], "data": s.polyline_kinds},
            "polyline_lane_types": {"shape": [s.num_polylines()], "data": s.polyline_lane_types},
            "polyline_marks": {"shape": [s.num_polylines()], "data": s.polyline_marks},
            "polyline_intersections": {"shape": [s.num_polylines()], "data": s.polyline_intersections},
            "future": {"shape": [config.future_steps, 2], "data": s.future},
            "future_mask": {"shape": [config.future_steps], "data": s.future_mask},
        });
        if args.json {
            println!("{value}");
        } else {
            println!(
                "sample of track {} in scenario {} (agent frame)",
                s.meta.track_id, s.meta.scenario_id
            );
            for key in [
                "history",
                "history_mask",
                "neighbors",
                "neighbor_mask",
                "polylines",
                "future",
                "future_mask",
            ] {
                println!("  {key:<14} shape {}", value[key]["shape"]);
            }
            println!("  t0 state: {:?}", &s.history[(t - 1) * 6..t * 6]);
        }
        return Ok(());
    }
    let counts = scenario.object_type_counts();
    let t0 = scenario.current_step();
    let has_future = t0.is_some_and(|t0| scenario.has_future(t0));
    if args.json {
        println!(
            "{}",
            json!({
                "scenario_id": scenario.scenario_id, "city": scenario.city, "focal_track_id": scenario.focal_track_id,
                "dataset": dataset.name(), "num_tracks": scenario.tracks.len(), "num_lane_segments": map.lane_segments.len(),
                "num_crosswalks": map.pedestrian_crossings.len(), "num_drivable_areas": map.drivable_areas.len(),
                "object_types": counts, "num_timestamps": scenario.num_timestamps, "has_future": has_future, "current_step": t0,
                "scored_tracks": scenario.tracks.iter().filter(|t| t.category == prophnet_data::ObjectCategory::Scored).count(),
            })
        );
    } else {
        println!(
            "scenario {} ({})",
            scenario.scenario_id,
            scenario.city.as_deref().unwrap_or("city not in the file")
        );
        println!(
            "  current step t0 {}",
            t0.map_or("none (no observed row)".to_string(), |t| t.to_string())
        );
        println!(
            "  dataset         {}{}",
            dataset.name().to_uppercase(),
            if dataset == Dataset::Av1 {
                " (no map: map-free)"
            } else {
                ""
            }
        );
        println!("  focal track     {}", scenario.focal_track_id);
        println!("  tracks          {}", scenario.tracks.len());
        for (kind, n) in &counts {
            println!("    {kind:<18} {n}");
        }
        println!("  lane segments   {}", map.lane_segments.len());
        println!("  crosswalks      {}", map.pedestrian_crossings.len());
        println!("  drivable areas  {}", map.drivable_areas.len());
        println!(
            "  future rows     {}",
            if has_future {
                "yes (train/val)"
            } else {
                "no (test split)"
            }
        );
    }
    Ok(())
}
