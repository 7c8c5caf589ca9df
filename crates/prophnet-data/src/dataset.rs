//! A dataset over an AV2 split folder (thousands of scenario folders): an index of
//! scene files, parallel featurization with rayon, and the on-disk sample cache.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use crate::cache::SampleCache;
use crate::config::FeatureConfig;
use crate::error::Result;
use crate::features::{featurize_scenario, AgentSample, TargetSelection};
use crate::map::ArgoverseMap;
use crate::parquet_io::{load_scenario_parquet, scenario_files, SceneFiles};

/// An indexed split folder.
#[derive(Debug, Clone)]
pub struct SplitDataset {
    pub root: PathBuf,
    pub scenes: Vec<SceneFiles>,
    pub config: FeatureConfig,
    pub selection: TargetSelection,
    cache: Option<SampleCache>,
}

/// What a load did, for throughput reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LoadStats {
    pub scenes: usize,
    pub samples: usize,
    pub cache_hits: usize,
    pub seconds: f64,
}

impl SplitDataset {
    /// Indexes `root` (a split folder, a scenario folder or a parquet file).
    pub fn open(
        root: &Path,
        config: FeatureConfig,
        selection: TargetSelection,
        cache_root: Option<&Path>,
    ) -> Result<Self> {
        let scenes = scenario_files(root)?;
        let tag = format!("{selection:?}");
        let cache = cache_root.map(|r| {
            SampleCache::new(
                r,
                config.fingerprint() ^ crate::config::fnv1a(tag.as_bytes()),
            )
        });
        Ok(Self {
            root: root.to_path_buf(),
            scenes,
            config,
            selection,
            cache,
        })
    }

    pub fn len(&self) -> usize {
        self.scenes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scenes.is_empty()
    }

    pub fn cache(&self) -> Option<&SampleCache> {
        self.cache.as_ref()
    }

    /// Featurizes (or reads from the cache) one scene.
    pub fn load_scene(&self, index: usize) -> Result<(Vec<AgentSample>, bool)> {
        let files = &self.scenes[index];
        let tag = format!("{:?}", self.selection);
        if let Some(cache) = &self.cache {
            let entry = cache.entry_path(&files.parquet, &tag);
            if let Some(samples) = cache.load(&entry)? {
                return Ok((samples, true));
            }
            let samples = featurize_files(files, &self.selection, &self.config)?;
            cache.store(&entry, &samples)?;
            return Ok((samples, false));
        }
        Ok((
            featurize_files(files, &self.selection, &self.config)?,
            false,
        ))
    }

    /// Loads every scene in parallel; `progress` is called with the number of scenes
    /// done so far (from worker threads). Samples keep the scene order.
    pub fn load_all(
        &self,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<(Vec<AgentSample>, LoadStats)> {
        let start = std::time::Instant::now();
        let done = AtomicUsize::new(0);
        let hits = AtomicUsize::new(0);
        let per_scene: Vec<Vec<AgentSample>> = (0..self.scenes.len())
            .into_par_iter()
            .map(|i| {
                let (samples, hit) = self.load_scene(i)?;
                if hit {
                    hits.fetch_add(1, Ordering::Relaxed);
                }
                progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                Ok(samples)
            })
            .collect::<Result<_>>()?;
        let samples: Vec<AgentSample> = per_scene.into_iter().flatten().collect();
        let stats = LoadStats {
            scenes: self.scenes.len(),
            samples: samples.len(),
            cache_hits: hits.load(Ordering::Relaxed),
            seconds: start.elapsed().as_secs_f64(),
        };
        Ok((samples, stats))
    }
}

/// Loads and featurizes one scene's files.
pub fn featurize_files(
    files: &SceneFiles,
    selection: &TargetSelection,
    config: &FeatureConfig,
) -> Result<Vec<AgentSample>> {
    let scenario = load_scenario_parquet(&files.parquet)?;
    let map = ArgoverseMap::from_json_file(&files.map)?;
    featurize_scenario(&scenario, &map, selection, config).map_err(|e| match e {
        crate::DataError::Other(message) => crate::DataError::InvalidScenario {
            path: files.parquet.clone(),
            message,
        },
        other => other,
    })
}
