//! A dataset over a split folder (AV2 scenes or AV1 sequences) (up to the full dataset's ≈200,000 scenes): an
//! index of scene files, parallel featurization with rayon streamed into the sharded
//! sample cache, and reads of single scenes. Nothing here holds the samples of the
//! whole split: memory stays flat as the split grows.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use crate::av1::in_av2_timeline;
use crate::cache::ShardCache;
use crate::config::{fnv1a, Dataset, FeatureConfig};
use crate::discovery::{discover_scenes, SceneFiles};
use crate::error::{DataError, Result};
use crate::features::{featurize_scenario, AgentSample, TargetSelection, FEATURIZER_VERSION};
use crate::skip::{OnBadScene, SkipLog};

/// Scenes featurized together (in parallel) while building the cache: bounds the
/// samples held in memory at once.
pub const BUILD_CHUNK_SCENES: usize = 256;
/// Shards are closed once they pass this size.
pub const SHARD_BYTES: u64 = 256 << 20;

/// An indexed split folder.
#[derive(Debug, Clone)]
pub struct SplitDataset {
    pub root: PathBuf,
    scenes: Vec<SceneFiles>,
    /// Per scene: a hash of its parquet's and map's paths, sizes and mtimes.
    scene_keys: Vec<u64>,
    pub config: FeatureConfig,
    pub selection: TargetSelection,
    cache: Option<ShardCache>,
    /// Scenario files found without their map: reported by the next
    /// [`SplitDataset::build_cache`] (skipped, or fatal in strict mode).
    unpaired: Vec<PathBuf>,
}

/// What a cache build did, for throughput reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LoadStats {
    pub scenes: usize,
    /// Samples of the split (all targets) and those with a future (trainable).
    pub samples: usize,
    pub samples_with_future: usize,
    /// Scenes found in the cache (not featurized again).
    pub cache_hits: usize,
    /// Scenes that could not be featurized (dropped from the dataset).
    pub skipped: usize,
    pub seconds: f64,
}

fn file_stamp(root: &Path, path: &Path) -> String {
    let (size, modified) = std::fs::metadata(path)
        .map(|m| {
            let modified = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            (m.len(), modified)
        })
        .unwrap_or((0, 0));
    let relative = path.strip_prefix(root).unwrap_or(path);
    format!("{}|{size}|{modified}", relative.display())
}

/// The cache key of a scene: both of its files (path below the split root, size,
/// modification time), so a changed map invalidates it too.
pub fn scene_key(split_root: &Path, files: &SceneFiles) -> u64 {
    fnv1a(
        format!(
            "{}#{}",
            file_stamp(split_root, &files.scenario),
            files
                .map
                .as_ref()
                .map_or_else(|| "no map".into(), |map| file_stamp(split_root, map))
        )
        .as_bytes(),
    )
}

/// The cache folder of a split under `cache_root`: keyed by the feature config, the
/// target selection, the featurizer version and the split folder itself.
pub fn cache_folder(
    cache_root: &Path,
    split_root: &Path,
    config: &FeatureConfig,
    selection: &TargetSelection,
) -> (PathBuf, u64) {
    let key = fnv1a(
        format!(
            "{:016x}|{selection:?}|v{FEATURIZER_VERSION}",
            config.fingerprint()
        )
        .as_bytes(),
    );
    let canonical = split_root
        .canonicalize()
        .unwrap_or_else(|_| split_root.to_path_buf());
    let name = canonical
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "split".into());
    let root_hash = fnv1a(canonical.to_string_lossy().as_bytes()) as u32;
    (
        cache_root
            .join(format!("{key:016x}"))
            .join(format!("{name}-{root_hash:08x}")),
        key,
    )
}

impl SplitDataset {
    /// Indexes `root` (a split folder, a scenario folder or a parquet file) and, with
    /// a `cache_root`, opens the split's cache there (reading only its shard tables).
    pub fn open(
        root: &Path,
        config: FeatureConfig,
        selection: TargetSelection,
        cache_root: Option<&Path>,
    ) -> Result<Self> {
        let found = discover_scenes(root)?;
        let scenes = found.scenes;
        let scene_keys = scenes.iter().map(|files| scene_key(root, files)).collect();
        let cache = match cache_root {
            Some(cache_root) => {
                let (folder, key) = cache_folder(cache_root, root, &config, &selection);
                let cache = ShardCache::open(&folder, key)?;
                for (path, message) in &cache.unreadable {
                    eprintln!(
                        "warning: cache shard {} is unreadable ({message}); its scenes will be featurized again",
                        path.display()
                    );
                }
                Some(cache)
            }
            None => None,
        };
        Ok(Self {
            root: root.to_path_buf(),
            scenes,
            scene_keys,
            config,
            selection,
            cache,
            unpaired: found.unpaired.into_iter().map(|(p, _)| p).collect(),
        })
    }

    pub fn len(&self) -> usize {
        self.scenes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scenes.is_empty()
    }

    pub fn scenes(&self) -> &[SceneFiles] {
        &self.scenes
    }

    /// Keeps the first `count` scenes (e.g. a validation subset).
    pub fn truncate(&mut self, count: usize) {
        self.scenes.truncate(count);
        self.scene_keys.truncate(count);
    }

    pub fn cache(&self) -> Option<&ShardCache> {
        self.cache.as_ref()
    }

    /// Scenes of the split that the cache holds.
    pub fn cached_scenes(&self) -> usize {
        self.cache.as_ref().map_or(0, |cache| {
            self.scene_keys
                .iter()
                .filter(|k| cache.get(**k).is_some())
                .count()
        })
    }

    /// Sample counts from the cache (all, with a future) when every scene is cached.
    pub fn cached_sample_counts(&self) -> Option<(usize, usize)> {
        let cache = self.cache.as_ref()?;
        let mut counts = (0, 0);
        for key in &self.scene_keys {
            let entry = cache.get(*key)?;
            counts.0 += entry.samples as usize;
            counts.1 += entry.samples_with_future as usize;
        }
        Some(counts)
    }

    /// The samples of one scene: from the cache when it holds them (a corrupt entry is
    /// reported and the scene featurized again), else featurized now. The flag says
    /// whether they came from the cache.
    pub fn load_scene(&self, index: usize) -> Result<(Vec<AgentSample>, bool)> {
        let files = &self.scenes[index];
        let Some(cache) = &self.cache else {
            return Ok((
                featurize_files(files, &self.selection, &self.config)?,
                false,
            ));
        };
        let key = self.scene_keys[index];
        let Some(entry) = cache.get(key) else {
            return Ok((
                featurize_files(files, &self.selection, &self.config)?,
                false,
            ));
        };
        match cache.read(&entry) {
            Ok(samples) => Ok((samples, true)),
            Err(e) => {
                eprintln!(
                    "warning: {e}; featurizing {} again and writing it back to the cache",
                    files.scenario.display()
                );
                let samples = featurize_files(files, &self.selection, &self.config)?;
                // Healed for later reads (this run's and every later run's); a
                // cache that cannot be written is only a slower cache.
                if let Err(error) = cache.heal(key, &samples) {
                    eprintln!("warning: cannot write the cache entry back: {error}");
                }
                Ok((samples, false))
            }
        }
    }

    /// Featurizes every scene the cache lacks, in parallel chunks of
    /// [`BUILD_CHUNK_SCENES`], and appends them to new shards as it goes: memory holds
    /// one chunk, and an interrupted build keeps every finished shard (the next call
    /// resumes from there). A scene that cannot be featurized is recorded in `skips`
    /// and dropped from the dataset (or, with [`OnBadScene::Fail`], ends the build
    /// with its error). `progress` gets the number of scenes done so far. Without a
    /// cache every scene is still featurized once, to find the bad ones.
    pub fn build_cache(
        &mut self,
        progress: &(dyn Fn(usize) + Sync),
        on_bad: OnBadScene,
        skips: &mut SkipLog,
    ) -> Result<LoadStats> {
        let start = std::time::Instant::now();
        let unpaired = std::mem::take(&mut self.unpaired);
        let unpaired_count = unpaired.len();
        for parquet in unpaired {
            if let Err(error) = SceneFiles::for_file(&parquet) {
                skips.record(&parquet, error, on_bad)?;
            }
        }
        // One build at a time per cache folder: a process that finds another one
        // building waits, then reads the shards that one wrote.
        let split = self.root.display().to_string();
        let _lock = match self.cache.as_mut() {
            Some(cache) => {
                let folder = cache.folder().display().to_string();
                let lock = cache.lock_build(&|| {
                    eprintln!("waiting for another process that is caching {split} (in {folder}) …")
                })?;
                cache.refresh()?;
                Some(lock)
            }
            None => None,
        };
        let missing: Vec<usize> = (0..self.scenes.len())
            .filter(|&i| {
                self.cache
                    .as_ref()
                    .is_none_or(|cache| cache.get(self.scene_keys[i]).is_none())
            })
            .collect();
        let hits = self.scenes.len() - missing.len();
        progress(hits);
        let done = AtomicUsize::new(hits);
        let mut writer = match &self.cache {
            Some(cache) => Some(cache.writer(SHARD_BYTES)?),
            None => None,
        };
        let mut bad = vec![false; self.scenes.len()];
        let (mut samples, mut samples_with_future) = (0usize, 0usize);
        for chunk in missing.chunks(BUILD_CHUNK_SCENES) {
            let featurized: Vec<Result<Vec<AgentSample>>> = chunk
                .par_iter()
                .map(|&i| {
                    let samples = featurize_files(&self.scenes[i], &self.selection, &self.config);
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                    samples
                })
                .collect();
            for (&i, result) in chunk.iter().zip(featurized) {
                match result {
                    Ok(scene_samples) => {
                        samples += scene_samples.len();
                        samples_with_future +=
                            scene_samples.iter().filter(|s| s.has_future()).count();
                        if let (Some(writer), Some(cache)) = (writer.as_mut(), self.cache.as_ref())
                        {
                            if let Some(finished) =
                                writer.append(self.scene_keys[i], &scene_samples)?
                            {
                                cache.add_shard(finished);
                            }
                        }
                    }
                    Err(error) => {
                        skips.record(&self.scenes[i].scenario, error, on_bad)?;
                        bad[i] = true;
                    }
                }
            }
        }
        if let (Some(mut writer), Some(cache)) = (writer, self.cache.as_ref()) {
            if let Some(finished) = writer.finish_shard()? {
                cache.add_shard(finished);
            }
        }
        let featurize_failures = bad.iter().filter(|b| **b).count();
        let skipped = featurize_failures + unpaired_count;
        if featurize_failures > 0 {
            let mut keep = bad.iter().map(|b| !b);
            self.scenes.retain(|_| keep.next().unwrap_or(true));
            let mut keep = bad.iter().map(|b| !b);
            self.scene_keys.retain(|_| keep.next().unwrap_or(true));
        }
        let (samples, samples_with_future) = self
            .cached_sample_counts()
            .unwrap_or((samples, samples_with_future));
        Ok(LoadStats {
            scenes: self.scenes.len(),
            samples,
            samples_with_future,
            cache_hits: hits,
            skipped,
            seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// Visits the samples of every scene in order, `chunk` scenes at a time (read in
    /// parallel); memory holds one chunk. Stops at the first error of `visit`.
    pub fn for_each_chunk<E: From<DataError>>(
        &self,
        chunk: usize,
        visit: &mut dyn FnMut(&[usize], Vec<Vec<AgentSample>>) -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E> {
        let indices: Vec<usize> = (0..self.scenes.len()).collect();
        for part in indices.chunks(chunk.max(1)) {
            let loaded: Vec<Vec<AgentSample>> = part
                .par_iter()
                .map(|&i| self.load_scene(i).map(|(samples, _)| samples))
                .collect::<Result<_>>()?;
            visit(part, loaded)?;
        }
        Ok(())
    }

    /// Every sample of the split in scene order, held in memory at once: for small
    /// splits only (tests, a handful of scenes); large splits go through
    /// [`SplitDataset::build_cache`] and [`SplitDataset::for_each_chunk`].
    pub fn load_all(&self) -> Result<Vec<AgentSample>> {
        let mut all = Vec::new();
        self.for_each_chunk::<DataError>(BUILD_CHUNK_SCENES, &mut |_, loaded| {
            all.extend(loaded.into_iter().flatten());
            Ok(())
        })?;
        Ok(all)
    }
}

/// Loads and featurizes one scene's files; errors name the scenario file once.
pub fn featurize_files(
    files: &SceneFiles,
    selection: &TargetSelection,
    config: &FeatureConfig,
) -> Result<Vec<AgentSample>> {
    let mut scenario = files.load_scenario()?;
    for warning in &scenario.warnings {
        eprintln!("warning: {}: {warning}", files.scenario.display());
    }
    let placed_on_av2 = files.dataset() == Dataset::Av1
        && config.dataset == Dataset::Av2
        && config.av1_in_av2_timeline;
    if placed_on_av2 {
        scenario = in_av2_timeline(&scenario);
    } else if files.dataset() != config.dataset {
        return Err(DataError::invalid(
            &files.scenario,
            format!(
                "an {} scene, but the features are configured for {}",
                files.dataset().name(),
                config.dataset.name()
            ),
        ));
    }
    let map = files.load_map()?;
    featurize_scenario(&scenario, &map, selection, config).map_err(|e| match e {
        DataError::Other(message) => DataError::InvalidScenario {
            path: files.scenario.clone(),
            message,
        },
        other => other,
    })
}
