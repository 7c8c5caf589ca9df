//! `plot`: a submission file drawn over its scenes, one picture per scenario; and
//! the drawing step `predict --plot` shares.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::{ArgoverseMap, Scenario};
use prophnet_forecast::read_submission;
use prophnet_forecast::score::horizon_of;
use prophnet_metrics::ScenarioPrediction;

use crate::input::discover;
use crate::picture::Format;
use crate::svg::{render_scene, PlotTarget};

#[derive(Args)]
pub struct PlotArgs {
    #[arg(long)]
    data: PathBuf,
    #[arg(long)]
    submission: PathBuf,
    /// Output folder (one picture per scenario of the submission).
    #[arg(long)]
    out: PathBuf,
    /// Picture format: svg or png.
    #[arg(long, value_enum, default_value = "svg")]
    format: Format,
    /// Fail on the first unreadable scene (default: skip it with a warning).
    #[arg(long)]
    strict: bool,
}

/// Draws a scene with its predictions (map frame) into `path`.
pub fn draw(
    scenario: &Scenario,
    map: &ArgoverseMap,
    prediction: Option<&ScenarioPrediction>,
    path: &Path,
    title: &str,
    format: Format,
) -> Result<()> {
    let t0 = scenario.current_step().unwrap_or(49);
    let targets: Vec<PlotTarget<'_>> = prediction
        .map(|p| {
            p.tracks
                .iter()
                .map(|(id, t)| PlotTarget {
                    track_id: id,
                    trajectories: &t.trajectories,
                    probabilities: &t.probabilities,
                })
                .collect()
        })
        .unwrap_or_default();
    let svg = render_scene(scenario, map, &targets, t0, title);
    crate::picture::write(path, &svg, format)
}

pub fn plot(args: PlotArgs) -> Result<()> {
    let on_bad = OnBadScene::strict(args.strict);
    let mut skips = SkipLog::default();
    let (scenes, _) = discover(&args.data, on_bad, &mut skips)?;
    let submission = read_submission(&args.submission, horizon_of(&scenes))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut drawn = 0;
    for files in &scenes {
        let loaded = files
            .load_scenario()
            .and_then(|s| files.load_map().map(|m| (s, m)));
        let (scenario, map) = match loaded {
            Ok(loaded) => loaded,
            Err(error) if scenes.len() == 1 => return Err(error.into()),
            Err(error) => {
                skips.record(&files.scenario, error, on_bad)?;
                continue;
            }
        };
        let Some(prediction) = submission.scenarios.get(&scenario.scenario_id) else {
            continue;
        };
        let path = args.out.join(format!(
            "{}.{}",
            scenario.scenario_id,
            args.format.extension()
        ));
        draw(
            &scenario,
            &map,
            Some(prediction),
            &path,
            &format!("{} — {}", scenario.scenario_id, args.submission.display()),
            args.format,
        )?;
        drawn += 1;
    }
    println!("drew {drawn} scenarios into {}", args.out.display());
    if !skips.is_empty() {
        let list = args.out.join("skipped.jsonl");
        skips
            .write(&list)
            .with_context(|| format!("cannot write {}", list.display()))?;
        eprintln!("{}; the list is in {}", skips.summary(), list.display());
    }
    Ok(())
}
