//! Reading and writing AV2 scenario parquet files: two readers (polars by default,
//! arrow-rs alone for the Python wheel) read any file av2's
//! `load_argoverse_scenario_parquet` reads (any string encoding, int or float
//! timestamps, extra columns) through one set of column rules and one scenario
//! builder; arrow-rs writes files with exactly the dataset's schema.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType as ArrowType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::sync::Arc;

mod arrow_reader;
mod columns;
#[cfg(feature = "polars")]
mod polars_reader;

use columns::{
    bool_values, f64_values, first_present, i64_values, require, str_values, ColumnSource,
};

use crate::atomic::AtomicFile;
use crate::error::{DataError, Result};
use crate::scenario::{ObjectCategory, ObjectType, Scenario, Track, TrackState, MAX_COORDINATE};

/// The columns of the dataset's own scenario files, in their order. The reader
/// requires [`REQUIRED_COLUMNS`] and reads the rest when present; any other column
/// (the av2-api test file's `map_id`, `slice_id`, ...) is read if known, else ignored.
pub const AV2_COLUMNS: [&str; 16] = [
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "start_timestamp",
    "end_timestamp",
    "num_timestamps",
    "focal_track_id",
    "city",
];

/// The columns the featurizer and the submission need; a file without one of them is
/// rejected with an error naming the column.
pub const REQUIRED_COLUMNS: [&str; 12] = [
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "focal_track_id",
];

/// Optional columns written by other tools (the av2-api unit-test file).
const EXTRA_COLUMNS: [&str; 2] = ["map_id", "slice_id"];

/// The largest timestep of an AV2 scenario (110 steps at 10 Hz); AV2 files with a
/// larger one are rejected.
pub const MAX_TIMESTEP: i64 = 109;

fn required<T>(value: Option<T>, path: &Path, name: &str, row: usize) -> Result<T> {
    value.ok_or_else(|| DataError::Column {
        path: path.to_path_buf(),
        column: name.to_string(),
        message: format!("null value in row {row}"),
    })
}

thread_local! {
    /// Set while this thread runs a reader whose panics become errors.
    static IN_GUARDED_READ: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// `catch_unwind` for third-party readers that panic on malformed files (polars
/// does, on corrupt pages): the panic becomes an `Err`, and the panic hook stays
/// quiet for it (no "thread panicked" lines before the clean error). Panics
/// elsewhere are reported by the previous hook as before.
fn quiet_catch_unwind<R>(
    work: impl FnOnce() -> R + std::panic::UnwindSafe,
) -> std::thread::Result<R> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !IN_GUARDED_READ.with(std::cell::Cell::get) {
                previous(info);
            }
        }));
    });
    IN_GUARDED_READ.with(|flag| flag.set(true));
    let result = std::panic::catch_unwind(work);
    IN_GUARDED_READ.with(|flag| flag.set(false));
    result
}

/// A third-party read of `path` (`read`), with [`quiet_catch_unwind`] around it: its
/// error and its panic both become a [`DataError::Parquet`] naming the file.
pub(crate) fn guarded_read<T, E: std::fmt::Display>(
    path: &Path,
    read: impl FnOnce() -> std::result::Result<T, E> + std::panic::UnwindSafe,
) -> Result<T> {
    let message = match quiet_catch_unwind(read) {
        Ok(Ok(value)) => return Ok(value),
        Ok(Err(e)) => e.to_string(),
        Err(_) => "the reader failed on a malformed file".into(),
    };
    Err(DataError::Parquet {
        path: path.to_path_buf(),
        message,
    })
}

/// Which library reads the scenario parquet files. Both apply the same column rules
/// ([`columns`]) and give the same [`Scenario`] for the same file; polars is the
/// default where it is built, arrow-rs alone is what the Python wheel builds (no
/// polars, a third of the cold build).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScenarioReader {
    /// polars (the `polars` feature, on by default).
    #[cfg(feature = "polars")]
    Polars,
    /// arrow-rs and the parquet crate only.
    Arrow,
}

impl ScenarioReader {
    /// The reader [`load_scenario_parquet`] uses: polars when built, else arrow-rs.
    pub const DEFAULT: ScenarioReader = {
        #[cfg(feature = "polars")]
        {
            ScenarioReader::Polars
        }
        #[cfg(not(feature = "polars"))]
        {
            ScenarioReader::Arrow
        }
    };

    /// Every reader this build has (for parity tests).
    pub fn all() -> Vec<ScenarioReader> {
        vec![
            #[cfg(feature = "polars")]
            ScenarioReader::Polars,
            ScenarioReader::Arrow,
        ]
    }
}

/// Whether a column is one the readers read ([`AV2_COLUMNS`] and av2-api's extras);
/// any other column is not read at all.
pub(crate) fn is_known_column(name: &str) -> bool {
    AV2_COLUMNS.contains(&name) || EXTRA_COLUMNS.contains(&name)
}

/// Opens a scenario file, refusing an empty one with an error naming it.
pub(crate) fn open_nonempty(path: &Path) -> Result<File> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let length = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    if length == 0 {
        return Err(DataError::Parquet {
            path: path.to_path_buf(),
            message: "the file is empty".into(),
        });
    }
    Ok(file)
}

/// Reads one AV2 scenario parquet file into a typed [`Scenario`], as av2's
/// `load_argoverse_scenario_parquet` does: the columns in [`REQUIRED_COLUMNS`] must
/// be there; timestamps, `num_timestamps`, `city`, `map_id` and `slice_id` are read
/// when present; other columns are not read at all. Uses
/// [`ScenarioReader::DEFAULT`].
pub fn load_scenario_parquet(path: &Path) -> Result<Scenario> {
    load_scenario_parquet_with(path, ScenarioReader::DEFAULT)
}

/// [`load_scenario_parquet`] with a chosen reader.
pub fn load_scenario_parquet_with(path: &Path, reader: ScenarioReader) -> Result<Scenario> {
    match reader {
        #[cfg(feature = "polars")]
        ScenarioReader::Polars => polars_reader::load(path),
        ScenarioReader::Arrow => arrow_reader::load(path),
    }
}

pub(crate) fn scenario_from_columns(df: &dyn ColumnSource, path: &Path) -> Result<Scenario> {
    require(df, path, &REQUIRED_COLUMNS)?;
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
    let focal_track_id = str_values(df, path, "focal_track_id")?;

    let focal = required(focal_track_id[0].clone(), path, "focal_track_id", 0)?;
    let mut order: Vec<String> = Vec::new();
    let mut tracks: HashMap<String, Track> = HashMap::new();
    let mut warnings = Vec::new();
    'rows: for row in 0..df.height() {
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
        if !(0..=MAX_TIMESTEP).contains(&step) {
            return Err(DataError::Column {
                path: path.to_path_buf(),
                column: "timestep".into(),
                message: format!(
                    "timestep {step} in row {row} (track {id}) is outside 0..={MAX_TIMESTEP}"
                ),
            });
        }
        let mut values = [0.0f64; 5];
        for (slot, (name, value)) in values.iter_mut().zip([
            ("position_x", position_x[row]),
            ("position_y", position_y[row]),
            ("heading", heading[row]),
            ("velocity_x", velocity_x[row]),
            ("velocity_y", velocity_y[row]),
        ]) {
            let value = required(value, path, name, row)?;
            let bad = |message: String| DataError::Column {
                path: path.to_path_buf(),
                column: name.into(),
                message,
            };
            if !value.is_finite() {
                // A neighbour's bad row is dropped (as a gap in its track); the
                // focal track's is a bad scene.
                if id == focal {
                    return Err(bad(format!(
                        "non-finite value {value} in row {row} (the focal track {id})"
                    )));
                }
                warnings.push(format!(
                    "dropped row {row} (track {id}, timestep {step}): non-finite {name}"
                ));
                continue 'rows;
            }
            if name.starts_with("position") && value.abs() > MAX_COORDINATE {
                return Err(bad(format!(
                    "{value} in row {row} (track {id}) is beyond ±{MAX_COORDINATE:e} m"
                )));
            }
            if name == "heading" && value.abs() > std::f64::consts::TAU {
                return Err(bad(format!(
                    "{value} rad in row {row} (track {id}) is outside ±2π"
                )));
            }
            *slot = value;
        }
        let state = TrackState {
            timestep: step as usize,
            observed: required(observed[row], path, "observed", row)?,
            position: [values[0], values[1]],
            heading: values[2],
            velocity: [values[3], values[4]],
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
        if let Some(pair) = track
            .states
            .windows(2)
            .find(|w| w[0].timestep == w[1].timestep)
        {
            return Err(DataError::invalid(
                path,
                format!("track {id} has two rows for timestep {}", pair[0].timestep),
            ));
        }
        track_list.push(track);
    }
    let num_timestamps = first_present(df, "num_timestamps", || {
        i64_values(df, path, "num_timestamps")
    })?;
    if let Some(n) = num_timestamps {
        if !(1..=MAX_TIMESTEP + 1).contains(&n) {
            return Err(DataError::Column {
                path: path.to_path_buf(),
                column: "num_timestamps".into(),
                message: format!("{n} is outside 1..={}", MAX_TIMESTEP + 1),
            });
        }
    }
    let map_id = first_present(df, "map_id", || i64_values(df, path, "map_id"))?;
    let scenario = Scenario {
        scenario_id: required(scenario_id[0].clone(), path, "scenario_id", 0)?,
        city: first_present(df, "city", || str_values(df, path, "city"))?,
        focal_track_id: focal,
        map_id: map_id.map(|v| v as u64),
        slice_id: first_present(df, "slice_id", || str_values(df, path, "slice_id"))?,
        start_timestamp: first_present(df, "start_timestamp", || {
            f64_values(df, path, "start_timestamp")
        })?,
        end_timestamp: first_present(df, "end_timestamp", || {
            f64_values(df, path, "end_timestamp")
        })?,
        num_timestamps: num_timestamps.map(|n| n as usize),
        tracks: track_list,
        warnings,
    };
    Ok(scenario)
}

/// The arrow schema of the dataset's own scenario files: the 16 columns of
/// [`AV2_COLUMNS`] with their types (bool, plain utf8 strings, int64, float64).
pub fn av2_arrow_schema() -> Arc<Schema> {
    let field = |name: &str, dtype: ArrowType| Field::new(name, dtype, true);
    Arc::new(Schema::new(vec![
        field("observed", ArrowType::Boolean),
        field("track_id", ArrowType::Utf8),
        field("object_type", ArrowType::Utf8),
        field("object_category", ArrowType::Int64),
        field("timestep", ArrowType::Int64),
        field("position_x", ArrowType::Float64),
        field("position_y", ArrowType::Float64),
        field("heading", ArrowType::Float64),
        field("velocity_x", ArrowType::Float64),
        field("velocity_y", ArrowType::Float64),
        field("scenario_id", ArrowType::Utf8),
        field("start_timestamp", ArrowType::Float64),
        field("end_timestamp", ArrowType::Float64),
        field("num_timestamps", ArrowType::Int64),
        field("focal_track_id", ArrowType::Utf8),
        field("city", ArrowType::Utf8),
    ]))
}

/// Writes a scenario as an AV2 parquet file with exactly the dataset's 16 columns
/// and arrow types ([`av2_arrow_schema`]; snappy, one row group), so pandas and
/// pyarrow see the schema of a real file. The file is written to a temporary name,
/// synced and renamed: a failure leaves no partial file.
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
            track_id.push(track.track_id.as_str());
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
    let repeat_str = |value: &str| -> ArrayRef { Arc::new(StringArray::from(vec![value; rows])) };
    let repeat_f64 = |value: f64| -> ArrayRef { Arc::new(Float64Array::from(vec![value; rows])) };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(BooleanArray::from(observed)),
        Arc::new(StringArray::from(track_id)),
        Arc::new(StringArray::from(object_type)),
        Arc::new(Int64Array::from(object_category)),
        Arc::new(Int64Array::from(timestep)),
        Arc::new(Float64Array::from(position_x)),
        Arc::new(Float64Array::from(position_y)),
        Arc::new(Float64Array::from(heading)),
        Arc::new(Float64Array::from(velocity_x)),
        Arc::new(Float64Array::from(velocity_y)),
        repeat_str(&scenario.scenario_id),
        repeat_f64(scenario.start_timestamp.unwrap_or(0.0)),
        repeat_f64(scenario.end_timestamp.unwrap_or(0.0)),
        Arc::new(Int64Array::from(vec![
            scenario.num_timestamps.unwrap_or(MAX_TIMESTEP as usize + 1)
                as i64;
            rows
        ])),
        repeat_str(&scenario.focal_track_id),
        repeat_str(scenario.city.as_deref().unwrap_or("")),
    ];
    let to_error = |message: String| DataError::Parquet {
        path: path.to_path_buf(),
        message,
    };
    let batch =
        RecordBatch::try_new(av2_arrow_schema(), columns).map_err(|e| to_error(e.to_string()))?;
    let properties = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let file = AtomicFile::create(path).map_err(|e| DataError::io(path, e))?;
    let mut writer = ArrowWriter::try_new(file, batch.schema(), Some(properties))
        .map_err(|e| to_error(e.to_string()))?;
    writer.write(&batch).map_err(|e| to_error(e.to_string()))?;
    let file = writer.into_inner().map_err(|e| to_error(e.to_string()))?;
    file.commit().map_err(|e| DataError::io(path, e))
}
