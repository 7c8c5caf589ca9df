//! Synthetic scenes on disk: one AV2 scene folder, a whole split in parallel, or an
//! AV1 split of CSV sequences.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};

use super::{generate_on_network, generate_scene, RoadNetwork, SynthConfig, SynthScene};
use crate::atomic::write_atomic;
use crate::av2_parquet::write_scenario_parquet;
use crate::error::{DataError, Result};

/// Writes one scene as `<split>/<id>/scenario_<id>.parquet` + `log_map_archive_<id>.json`.
pub fn write_scene(scene: &SynthScene, split: &Path) -> Result<PathBuf> {
    let id = &scene.scenario.scenario_id;
    let folder = split.join(id);
    std::fs::create_dir_all(&folder).map_err(|e| DataError::io(&folder, e))?;
    write_scenario_parquet(
        &scene.scenario,
        &folder.join(format!("scenario_{id}.parquet")),
    )?;
    let map_path = folder.join(format!("log_map_archive_{id}.json"));
    write_atomic(&map_path, scene.map.to_json_string().as_bytes())
        .map_err(|e| DataError::io(&map_path, e))?;
    Ok(folder)
}

/// Where generated scenes come from: the procedural world, traffic on real road
/// networks, or a mix (one generator: the same traffic on either kind of map).
#[derive(Debug, Clone, Default)]
pub struct World {
    /// Real road networks (none: procedural only).
    pub networks: Vec<RoadNetwork>,
    /// With networks: the share of scenes from the procedural world instead (0–1).
    pub procedural_share: f64,
}

impl World {
    /// The scene of `seed`: procedural, or on one of the networks (chosen by the seed).
    pub fn scene(&self, seed: u64, config: &SynthConfig) -> Result<SynthScene> {
        if self.networks.is_empty() {
            return Ok(generate_scene(seed, config));
        }
        let mut choice = rand::rngs::StdRng::seed_from_u64(seed ^ 0x3011_d5ca_7e50_0f1e);
        if choice.random_bool(self.procedural_share.clamp(0.0, 1.0)) {
            return Ok(generate_scene(seed, config));
        }
        let network = &self.networks[choice.random_range(0..self.networks.len())];
        generate_on_network(network, seed, config)
    }
}

/// Generates `count` procedural scenes with seeds `seed, seed+1, ...` into `split` in
/// parallel; `progress` is called once per finished scene.
pub fn write_split(
    split: &Path,
    count: usize,
    seed: u64,
    config: &SynthConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<PathBuf>> {
    write_world(split, count, seed, config, &World::default(), progress)
}

/// Generates `count` scenes of `world` with seeds `seed, seed+1, ...` into `split` in
/// parallel; `progress` is called once per finished scene.
pub fn write_world(
    split: &Path,
    count: usize,
    seed: u64,
    config: &SynthConfig,
    world: &World,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(split).map_err(|e| DataError::io(split, e))?;
    // polars' parquet writer uses deep stacks; give the workers room.
    let pool = rayon::ThreadPoolBuilder::new()
        .stack_size(64 << 20)
        .build()
        .map_err(|e| DataError::Other(e.to_string()))?;
    pool.install(|| {
        use rayon::prelude::*;
        (0..count)
            .into_par_iter()
            .map(|i| {
                let scene = world.scene(seed.wrapping_add(i as u64), config)?;
                let folder = write_scene(&scene, split)?;
                progress();
                Ok(folder)
            })
            .collect()
    })
}

/// Writes `count` synthetic sequences in the Argoverse 1 format into `split`
/// (`<split>/<n>.csv`, sequence ids `first_id, first_id + 1, ...`, scene seeds
/// `seed, seed + 1, ...`): each is the 5 s from 3 s before to 3 s after an AV2
/// scene's t0 (steps 30..80), so that AV1's t0 (step 19) is the scene's.
pub fn write_av1_split(
    split: &Path,
    count: usize,
    seed: u64,
    first_id: u64,
    config: &SynthConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<PathBuf>> {
    use crate::av1::{write_av1_csv, AV1_CURRENT_STEP, AV1_SEQUENCE_STEPS};
    std::fs::create_dir_all(split).map_err(|e| DataError::io(split, e))?;
    let first_step = 49 - AV1_CURRENT_STEP;
    use rayon::prelude::*;
    (0..count)
        .into_par_iter()
        .map(|i| {
            let mut scene = generate_scene(seed.wrapping_add(i as u64), config);
            // AV1 timestamps are seconds (AV2's are nanoseconds).
            scene.scenario.start_timestamp = scene
                .scenario
                .start_timestamp
                .map(|ns| ns / 1e9 + first_step as f64 * 0.1);
            let path = split.join(format!("{}.csv", first_id + i as u64));
            write_av1_csv(&scene.scenario, first_step, AV1_SEQUENCE_STEPS, &path)?;
            progress();
            Ok(path)
        })
        .collect()
}
