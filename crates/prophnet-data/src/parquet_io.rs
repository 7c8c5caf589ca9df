//! Reading and writing AV2 scenario parquet files with polars, and finding the
//! files of a scene (the parquet and the map JSON beside it).

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use polars::prelude::*;

use crate::atomic::temp_path;
use crate::error::{DataError, Result};
use crate::map::ArgoverseMap;
use crate::scenario::{ObjectCategory, ObjectType, Scenario, Track, TrackState};

/// The two files of one AV2 scenario.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneFiles {
    pub parquet: PathBuf,
    pub map: PathBuf,
}

impl SceneFiles {
    /// Accepts a scenario folder or the scenario parquet path; the map is the
    /// `log_map_archive_*.json` in the same folder.
    pub fn locate(path: &Path) -> Result<Self> {
        let metadata = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?;
        let (folder, parquet) = if metadata.is_dir() {
            let parquet =
                find_in(path, "scenario_", ".parquet")?.ok_or_else(|| DataError::NoScenario {
                    path: path.to_path_buf(),
                })?;
            (path.to_path_buf(), parquet)
        } else {
            let folder = path.parent().map(Path::to_path_buf).unwrap_or_default();
            (folder, path.to_path_buf())
        };
        // Prefer the map named after the scenario id, else any map in the folder.
        let stem = parquet
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_prefix("scenario_"))
            .and_then(|n| n.strip_suffix(".parquet"))
            .map(str::to_owned);
        let named = stem.map(|id| folder.join(format!("log_map_archive_{id}.json")));
        let map = match named {
            Some(candidate) if candidate.is_file() => candidate,
            _ => find_in(&folder, "log_map_archive_", ".json")?.ok_or_else(|| {
                DataError::MissingMap {
                    path: parquet.clone(),
                }
            })?,
        };
        Ok(Self { parquet, map })
    }
}

fn find_in(folder: &Path, prefix: &str, suffix: &str) -> Result<Option<PathBuf>> {
    let folder_for_read = if folder.as_os_str().is_empty() {
        Path::new(".")
    } else {
        folder
    };
    let mut found: Vec<PathBuf> = std::fs::read_dir(folder_for_read)
        .map_err(|e| DataError::io(folder, e))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix) && n.ends_with(suffix))
        })
        .collect();
    found.sort();
    Ok(found.into_iter().next())
}

/// All scenario folders under a split folder (sorted), i.e. every sub-folder that
/// holds a `scenario_*.parquet`. A path that is itself a scenario (folder or
/// parquet) gives just that scenario.
pub fn scenario_files(root: &Path) -> Result<Vec<SceneFiles>> {
    let metadata = std::fs::metadata(root).map_err(|e| DataError::io(root, e))?;
    if metadata.is_file() || find_in(root, "scenario_", ".parquet")?.is_some() {
        return Ok(vec![SceneFiles::locate(root)?]);
    }
    let mut folders: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| DataError::io(root, e))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    folders.sort();
    let mut scenes = Vec::with_capacity(folders.len());
    for folder in folders {
        if find_in(&folder, "scenario_", ".parquet")?.is_some() {
            scenes.push(SceneFiles::locate(&folder)?);
        }
    }
    if scenes.is_empty() {
        return Err(DataError::NoScenario {
            path: root.to_path_buf(),
        });
    }
    Ok(scenes)
}

/// Loads the scenario and its map from a scenario folder or parquet path.
pub fn load_scene(path: &Path) -> Result<(Scenario, ArgoverseMap)> {
    let files = SceneFiles::locate(path)?;
    let scenario = load_scenario_parquet(&files.parquet)?;
    let map = ArgoverseMap::from_json_file(&files.map)?;
    Ok((scenario, map))
}

fn column<'a>(df: &'a DataFrame, path: &Path, name: &str) -> Result<&'a Column> {
    df.column(name).map_err(|_| DataError::Column {
        path: path.to_path_buf(),
        column: name.to_string(),
        message: "missing".to_string(),
    })
}

fn dtype_error(path: &Path, name: &str, expected: &str, column: &Column) -> DataError {
    DataError::Column {
        path: path.to_path_buf(),
        column: name.to_string(),
        message: format!("expected {expected}, found {}", column.dtype()),
    }
}

fn f64_values(df: &DataFrame, path: &Path, name: &str) -> Result<Vec<Option<f64>>> {
    let col = column(df, path, name)?;
    let cast = match col.dtype() {
        DataType::Float64 | DataType::Float32 => col
            .cast(&DataType::Float64)
            .map_err(|_| dtype_error(path, name, "a float", col))?,
        _ => return Err(dtype_error(path, name, "a float", col)),
    };
    let values = cast
        .f64()
        .map_err(|_| dtype_error(path, name, "a float", col))?;
    Ok(values.iter().collect())
}

fn i64_values(df: &DataFrame, path: &Path, name: &str) -> Result<Vec<Option<i64>>> {
    let col = column(df, path, name)?;
    if !col.dtype().is_integer() {
        return Err(dtype_error(path, name, "an integer", col));
    }
    let cast = col
        .cast(&DataType::Int64)
        .map_err(|_| dtype_error(path, name, "an integer", col))?;
    let values = cast
        .i64()
        .map_err(|_| dtype_error(path, name, "an integer", col))?;
    Ok(values.iter().collect())
}

fn str_values(df: &DataFrame, path: &Path, name: &str) -> Result<Vec<Option<String>>> {
    let col = column(df, path, name)?;
    let values = col
        .str()
        .map_err(|_| dtype_error(path, name, "a string", col))?;
    Ok(values.iter().map(|v| v.map(str::to_owned)).collect())
}

fn bool_values(df: &DataFrame, path: &Path, name: &str) -> Result<Vec<Option<bool>>> {
    let col = column(df, path, name)?;
    let values = col
        .bool()
        .map_err(|_| dtype_error(path, name, "a bool", col))?;
    Ok(values.iter().collect())
}

fn required<T>(value: Option<T>, path: &Path, name: &str, row: usize) -> Result<T> {
    value.ok_or_else(|| DataError::Column {
        path: path.to_path_buf(),
        column: name.to_string(),
        message: format!("null value in row {row}"),
    })
}

/// Reads one AV2 scenario parquet file into a typed [`Scenario`].
pub fn load_scenario_parquet(path: &Path) -> Result<Scenario> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let length = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    if length == 0 {
        return Err(DataError::Parquet {
            path: path.to_path_buf(),
            message: "the file is empty".into(),
        });
    }
    // polars can panic on some malformed files; a panic here must become an error.
    // Parallelism is per scene (rayon) upstream; polars' own pool nested inside it
    // only adds stack depth, so read each file on the calling thread.
    let read = std::panic::catch_unwind(move || {
        ParquetReader::new(file)
            .read_parallel(ParallelStrategy::None)
            .finish()
    });
    let df = match read {
        Ok(Ok(df)) => df,
        Ok(Err(e)) => {
            return Err(DataError::Parquet {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
        }
        Err(_) => {
            return Err(DataError::Parquet {
                path: path.to_path_buf(),
                message: "the reader failed on a malformed file".into(),
            })
        }
    };
    scenario_from_frame(&df, path)
}

fn scenario_from_frame(df: &DataFrame, path: &Path) -> Result<Scenario> {
    if df.height() == 0 {
        return Err(DataError::invalid(path, "the scenario has no rows"));
    }
    let observed = bool_values(df, path, "observed")?;
    let track_id = str_values(df, path, "track_id")?;
    let object_type = str_values(df, path, "object_type")?;
    let object_category = i64_values(df, path, "object_category")?;
    let timestep = i64_values(df, path, "timestep")?;
    let position_x = f64_values(df, path, "position_x")?;
    let position_y = f64_values(df, path, "position_y")?;
    let heading = f64_values(df, path, "heading")?;
    let velocity_x = f64_values(df, path, "velocity_x")?;
    let velocity_y = f64_values(df, path, "velocity_y")?;
    let scenario_id = str_values(df, path, "scenario_id")?;
    let start_timestamp = f64_values(df, path, "start_timestamp")?;
    let end_timestamp = f64_values(df, path, "end_timestamp")?;
    let num_timestamps = i64_values(df, path, "num_timestamps")?;
    let focal_track_id = str_values(df, path, "focal_track_id")?;
    let city = str_values(df, path, "city")?;
    let map_id = i64_values(df, path, "map_id")?;
    let slice_id = str_values(df, path, "slice_id")?;

    let mut order: Vec<String> = Vec::new();
    let mut tracks: HashMap<String, Track> = HashMap::new();
    for row in 0..df.height() {
        let id = required(track_id[row].clone(), path, "track_id", row)?;
        let type_text = required(object_type[row].clone(), path, "object_type", row)?;
        let kind = ObjectType::parse(&type_text).ok_or_else(|| DataError::Column {
            path: path.to_path_buf(),
            column: "object_type".into(),
            message: format!("unknown object type `{type_text}` in row {row}"),
        })?;
        let code = required(object_category[row], path, "object_category", row)?;
        let category = ObjectCategory::from_code(code).ok_or_else(|| DataError::Column {
            path: path.to_path_buf(),
            column: "object_category".into(),
            message: format!("unknown category {code} in row {row}"),
        })?;
        let step = required(timestep[row], path, "timestep", row)?;
        if !(0..=10_000).contains(&step) {
            return Err(DataError::Column {
                path: path.to_path_buf(),
                column: "timestep".into(),
                message: format!("timestep {step} out of range in row {row}"),
            });
        }
        let values = [
            ("position_x", position_x[row]),
            ("position_y", position_y[row]),
            ("heading", heading[row]),
            ("velocity_x", velocity_x[row]),
            ("velocity_y", velocity_y[row]),
        ];
        for (name, value) in values {
            let value = required(value, path, name, row)?;
            if !value.is_finite() {
                return Err(DataError::Column {
                    path: path.to_path_buf(),
                    column: name.into(),
                    message: format!("non-finite value {value} in row {row} (track {id})"),
                });
            }
        }
        let state = TrackState {
            timestep: step as usize,
            observed: required(observed[row], path, "observed", row)?,
            position: [
                position_x[row].unwrap_or(0.0),
                position_y[row].unwrap_or(0.0),
            ],
            heading: heading[row].unwrap_or(0.0),
            velocity: [
                velocity_x[row].unwrap_or(0.0),
                velocity_y[row].unwrap_or(0.0),
            ],
        };
        let entry = tracks.entry(id.clone()).or_insert_with(|| {
            order.push(id.clone());
            Track {
                track_id: id.clone(),
                object_type: kind,
                category,
                states: Vec::new(),
            }
        });
        entry.states.push(state);
    }
    let mut track_list = Vec::with_capacity(order.len());
    for id in order {
        let mut track = tracks.remove(&id).expect("track present");
        track.states.sort_by_key(|s| s.timestep);
        if track
            .states
            .windows(2)
            .any(|w| w[0].timestep == w[1].timestep)
        {
            return Err(DataError::invalid(
                path,
                format!("track {id} has two rows for the same timestep"),
            ));
        }
        track_list.push(track);
    }
    let scenario = Scenario {
        scenario_id: required(scenario_id[0].clone(), path, "scenario_id", 0)?,
        city: required(city[0].clone(), path, "city", 0)?,
        focal_track_id: required(focal_track_id[0].clone(), path, "focal_track_id", 0)?,
        map_id: required(map_id[0], path, "map_id", 0)? as u64,
        slice_id: required(slice_id[0].clone(), path, "slice_id", 0)?,
        start_timestamp: required(start_timestamp[0], path, "start_timestamp", 0)?,
        end_timestamp: required(end_timestamp[0], path, "end_timestamp", 0)?,
        num_timestamps: required(num_timestamps[0], path, "num_timestamps", 0)?.max(0) as usize,
        tracks: track_list,
    };
    Ok(scenario)
}

/// Writes a scenario as an AV2 parquet file with the dataset's column names and
/// dtypes (bool, string, int64, float64, uint64 for `map_id`). The file is written
/// to a temporary name and renamed, so a failure leaves no partial file.
pub fn write_scenario_parquet(scenario: &Scenario, path: &Path) -> Result<()> {
    let rows: usize = scenario.tracks.iter().map(|t| t.states.len()).sum();
    let mut observed = Vec::with_capacity(rows);
    let mut track_id = Vec::with_capacity(rows);
    let mut object_type = Vec::with_capacity(rows);
    let mut object_category = Vec::with_capacity(rows);
    let mut timestep = Vec::with_capacity(rows);
    let mut position_x = Vec::with_capacity(rows);
    let mut position_y = Vec::with_capacity(rows);
    let mut heading = Vec::with_capacity(rows);
    let mut velocity_x = Vec::with_capacity(rows);
    let mut velocity_y = Vec::with_capacity(rows);
    for track in &scenario.tracks {
        for state in &track.states {
            observed.push(state.observed);
            track_id.push(track.track_id.clone());
            object_type.push(track.object_type.as_str());
            object_category.push(track.category.code());
            timestep.push(state.timestep as i64);
            position_x.push(state.position[0]);
            position_y.push(state.position[1]);
            heading.push(state.heading);
            velocity_x.push(state.velocity[0]);
            velocity_y.push(state.velocity[1]);
        }
    }
    let repeat_str = |value: &str| vec![value.to_string(); rows];
    let columns = vec![
        Column::new("observed".into(), observed),
        Column::new("track_id".into(), track_id),
        Column::new("object_type".into(), object_type),
        Column::new("object_category".into(), object_category),
        Column::new("timestep".into(), timestep),
        Column::new("position_x".into(), position_x),
        Column::new("position_y".into(), position_y),
        Column::new("heading".into(), heading),
        Column::new("velocity_x".into(), velocity_x),
        Column::new("velocity_y".into(), velocity_y),
        Column::new("scenario_id".into(), repeat_str(&scenario.scenario_id)),
        Column::new(
            "start_timestamp".into(),
            vec![scenario.start_timestamp; rows],
        ),
        Column::new("end_timestamp".into(), vec![scenario.end_timestamp; rows]),
        Column::new(
            "num_timestamps".into(),
            vec![scenario.num_timestamps as i64; rows],
        ),
        Column::new(
            "focal_track_id".into(),
            repeat_str(&scenario.focal_track_id),
        ),
        Column::new("city".into(), repeat_str(&scenario.city)),
        Column::new("map_id".into(), vec![scenario.map_id; rows]),
        Column::new("slice_id".into(), repeat_str(&scenario.slice_id)),
    ];
    let to_error = |e: PolarsError| DataError::Parquet {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut df = DataFrame::new(rows, columns).map_err(to_error)?;
    let temp = temp_path(path);
    let file = File::create(&temp).map_err(|e| DataError::io(&temp, e))?;
    let written = ParquetWriter::new(file)
        .with_compression(ParquetCompression::Snappy)
        .finish(&mut df);
    if let Err(e) = written {
        let _ = std::fs::remove_file(&temp);
        return Err(to_error(e));
    }
    std::fs::rename(&temp, path).map_err(|e| DataError::io(path, e))
}
