//! The scenes a folder command reads: discovery with skip-and-report, shared by
//! `predict`, `evaluate` and `plot`.

use std::path::Path;

use anyhow::{Context, Result};
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::{discover_scenes, SceneFiles};

/// The scenes of a folder command's input (and whether it is more than one): a
/// scene without its map is skipped and reported, or fatal in strict mode or when
/// it is the only one.
pub fn discover(
    input: &Path,
    on_bad: OnBadScene,
    skips: &mut SkipLog,
) -> Result<(Vec<SceneFiles>, bool)> {
    let found = discover_scenes(input)
        .with_context(|| format!("cannot read scenes from {}", input.display()))?;
    let many = found.scenes.len() + found.unpaired.len() > 1;
    for (parquet, error) in found.unpaired {
        if !many {
            return Err(error.into());
        }
        skips.record(&parquet, error, on_bad)?;
    }
    Ok((found.scenes, many))
}
