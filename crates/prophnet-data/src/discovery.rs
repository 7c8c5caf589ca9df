//! Finding the files of scenes: a scene is an AV2 scenario parquet with the map JSON
//! of the same id beside it, or an AV1 sequence CSV; a split is a folder of scene
//! folders (AV2's layout) or of scene files. Both datasets' readers are reached from
//! here ([`SceneFiles::load_scenario`]).

use std::path::{Path, PathBuf};

use crate::av1::{is_av1_csv, load_av1_csv};
use crate::av2_parquet::load_scenario_parquet;
use crate::config::Dataset;
use crate::error::{DataError, Result};
use crate::map::ArgoverseMap;
use crate::scenario::Scenario;

/// The files of one scene: an AV2 scenario parquet and its map JSON, or an AV1
/// sequence CSV (no map).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneFiles {
    /// `scenario_<id>.parquet` (AV2) or `<sequence id>.csv` (AV1).
    pub scenario: PathBuf,
    /// The AV2 map `log_map_archive_<id>.json`; `None` for AV1 (map-free).
    pub map: Option<PathBuf>,
}

/// `scenario_<id>.parquet` → `<id>`.
fn scenario_id_of(parquet: &Path) -> Option<&str> {
    parquet
        .file_name()?
        .to_str()?
        .strip_prefix("scenario_")?
        .strip_suffix(".parquet")
        .filter(|id| !id.is_empty())
}

/// Whether `path` is named like a scene file (AV2 parquet or AV1 CSV).
fn is_scene_file(path: &Path) -> bool {
    scenario_id_of(path).is_some() || is_av1_csv(path)
}

impl SceneFiles {
    /// The files of the scenario stored as `parquet`: its map is the
    /// `log_map_archive_<id>.json` of the same id in the same folder, and no other.
    pub fn for_parquet(parquet: &Path) -> Result<Self> {
        let id = scenario_id_of(parquet).ok_or_else(|| {
            DataError::invalid(
                parquet,
                "a scenario file is named `scenario_<id>.parquet` (its map is `log_map_archive_<id>.json`) or, for AV1, `<sequence id>.csv`",
            )
        })?;
        let map = parquet.with_file_name(format!("log_map_archive_{id}.json"));
        if !map.is_file() {
            return Err(DataError::MissingMap {
                path: parquet.to_path_buf(),
                map,
            });
        }
        Ok(Self {
            scenario: parquet.to_path_buf(),
            map: Some(map),
        })
    }

    /// The scene of one file: an AV1 `<id>.csv` (no map) or an AV2 parquet with its map.
    pub fn for_file(path: &Path) -> Result<Self> {
        if is_av1_csv(path) {
            return Ok(Self {
                scenario: path.to_path_buf(),
                map: None,
            });
        }
        Self::for_parquet(path)
    }

    /// The dataset the files are from.
    pub fn dataset(&self) -> Dataset {
        if self.map.is_none() && is_av1_csv(&self.scenario) {
            Dataset::Av1
        } else {
            Dataset::Av2
        }
    }

    /// Reads the scenario file (AV2 parquet or AV1 CSV); reader warnings stay in
    /// [`Scenario::warnings`].
    pub fn load_scenario(&self) -> Result<Scenario> {
        match self.dataset() {
            Dataset::Av1 => load_av1_csv(&self.scenario),
            Dataset::Av2 => load_scenario_parquet(&self.scenario),
        }
    }

    /// Reads the map: the AV2 map JSON, or an empty map for AV1.
    pub fn load_map(&self) -> Result<ArgoverseMap> {
        match &self.map {
            Some(map) => ArgoverseMap::from_json_file(map),
            None => Ok(ArgoverseMap::default()),
        }
    }

    /// Accepts a scenario folder (holding exactly one `scenario_<id>.parquet`), a
    /// scenario parquet path or an AV1 sequence CSV; an AV2 map is the one with the
    /// scenario's own id.
    pub fn locate(path: &Path) -> Result<Self> {
        let metadata = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?;
        if !metadata.is_dir() {
            return Self::for_file(path);
        }
        let parquets = scene_files_in(path)?;
        match parquets.as_slice() {
            [] => Err(DataError::NoScenario {
                path: path.to_path_buf(),
            }),
            [one] => Self::for_file(one),
            several => Err(DataError::invalid(
                path,
                format!(
                    "the folder holds {} scenario files (e.g. {}); pass one of them, or read the folder as a split",
                    several.len(),
                    several[0].display()
                ),
            )),
        }
    }
}

/// The scene files (`scenario_*.parquet`, AV1 `<id>.csv`) directly in `folder`, sorted.
fn scene_files_in(folder: &Path) -> Result<Vec<PathBuf>> {
    let folder_for_read = if folder.as_os_str().is_empty() {
        Path::new(".")
    } else {
        folder
    };
    let mut found: Vec<PathBuf> = std::fs::read_dir(folder_for_read)
        .map_err(|e| DataError::io(folder, e))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_scene_file(p))
        .collect();
    found.sort();
    Ok(found)
}

/// How many folder levels below a split folder scenes are looked for.
pub const MAX_SPLIT_DEPTH: usize = 4;

/// Appends the scene files of the sub-folders of `folder`, in path order. A
/// sub-folder named after its scenario costs one `stat` (the AV2 layout, no listing);
/// one without a scene file of its own is searched the same way, down to `depth`
/// levels (e.g. `train/extra/<id>/…`: a batch of scenes linked into a split). Hidden
/// folders (`.prophnet-cache`) are passed over.
fn scene_files_below(folder: &Path, depth: usize, found: &mut Vec<PathBuf>) -> Result<()> {
    let mut folders: Vec<PathBuf> = std::fs::read_dir(folder)
        .map_err(|e| DataError::io(folder, e))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && !p
                    .file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with('.'))
        })
        .collect();
    folders.sort();
    for sub in folders {
        let named = sub
            .file_name()
            .and_then(|n| n.to_str())
            .map(|id| sub.join(format!("scenario_{id}.parquet")));
        match named {
            Some(parquet) if parquet.is_file() => found.push(parquet),
            _ => {
                let files = scene_files_in(&sub)?;
                if files.is_empty() && depth > 1 {
                    scene_files_below(&sub, depth - 1, found)?;
                } else {
                    found.extend(files);
                }
            }
        }
    }
    Ok(())
}

/// Every scene under `root`, sorted by path:
/// - a scenario parquet or an AV1 sequence CSV: that scene;
/// - a folder that directly holds AV1 `<sequence id>.csv` files: each is a scene;
/// - a folder that directly holds `scenario_<id>.parquet` files: each of them is a
///   scene (several in one folder are several scenes, never one);
/// - a split folder (the AV2 layout `<split>/<id>/scenario_<id>.parquet`): the
///   scenes of its sub-folders; a sub-folder without a scene file of its own is
///   searched the same way ([`MAX_SPLIT_DEPTH`] levels in all: `<split>/<group>/<id>/…`
///   works too), hidden folders and folders without scenes are passed over.
///
/// Each scene's map is `log_map_archive_<id>.json` beside its parquet, found by its
/// own id; a missing map is an error naming both files. (Folder commands that skip
/// bad scenes use [`discover_scenes`], which reports such scenes instead.)
pub fn scenario_files(root: &Path) -> Result<Vec<SceneFiles>> {
    let found = discover_scenes(root)?;
    match found.unpaired.into_iter().next() {
        Some((_, error)) => Err(error),
        None => Ok(found.scenes),
    }
}

/// What [`discover_scenes`] found: the scenes with both files, and the scenario
/// parquets whose map is missing (with the error naming both files).
#[derive(Debug, Default)]
pub struct Discovery {
    pub scenes: Vec<SceneFiles>,
    pub unpaired: Vec<(PathBuf, DataError)>,
}

/// The scenes under `root` as [`scenario_files`] finds them, except that a scenario
/// without its map is reported in [`Discovery::unpaired`] instead of failing the
/// whole folder. A root with no scenario file at all is still an error.
pub fn discover_scenes(root: &Path) -> Result<Discovery> {
    let metadata = std::fs::metadata(root).map_err(|e| DataError::io(root, e))?;
    if metadata.is_file() {
        return Ok(Discovery {
            scenes: vec![SceneFiles::for_file(root)?],
            unpaired: Vec::new(),
        });
    }
    let mut parquets = scene_files_in(root)?;
    if parquets.is_empty() {
        scene_files_below(root, MAX_SPLIT_DEPTH, &mut parquets)?;
    }
    if parquets.is_empty() {
        return Err(DataError::NoScenario {
            path: root.to_path_buf(),
        });
    }
    let mut found = Discovery::default();
    for parquet in parquets {
        match SceneFiles::for_file(&parquet) {
            Ok(files) => found.scenes.push(files),
            Err(error) => found.unpaired.push((parquet, error)),
        }
    }
    Ok(found)
}

/// Loads the scenario and its map from a scenario folder, parquet or AV1 CSV path
/// (an AV1 scene has an empty map).
pub fn load_scene(path: &Path) -> Result<(Scenario, ArgoverseMap)> {
    let files = SceneFiles::locate(path)?;
    Ok((files.load_scenario()?, files.load_map()?))
}

/// The dataset of a list of scenes: the first one decides (AV2 when empty); a scene
/// of the other dataset is refused when it is featurized.
pub fn dataset_of(scenes: &[SceneFiles]) -> Dataset {
    scenes.first().map_or(Dataset::Av2, SceneFiles::dataset)
}

/// The dataset of the scenes under `root` ([`dataset_of`] what it finds).
pub fn detect_dataset(root: &Path) -> Result<Dataset> {
    Ok(dataset_of(&discover_scenes(root)?.scenes))
}
