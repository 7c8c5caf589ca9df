//! The columnar interface: a submission as an arrow RecordBatch in the AV2 schema
//! (scenario_id: utf8, track_id: utf8, probability: float64,
//! predicted_trajectory_x / predicted_trajectory_y: list<float64>), one row per
//! predicted trajectory, and parquet submission files read and written with it.

use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, Float64Array, Float64Builder, ListBuilder, RecordBatch, StringArray,
};
use arrow::datatypes::{DataType, Field, Float64Type, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

use crate::error::MetricsError;
use crate::submission::{ScenarioPrediction, Submission, TrackPrediction};

pub const COLUMNS: [&str; 5] = [
    "scenario_id",
    "track_id",
    "probability",
    "predicted_trajectory_x",
    "predicted_trajectory_y",
];

/// The submission schema.
pub fn submission_schema() -> Arc<Schema> {
    let item = Arc::new(Field::new("item", DataType::Float64, true));
    Arc::new(Schema::new(vec![
        Field::new("scenario_id", DataType::Utf8, false),
        Field::new("track_id", DataType::Utf8, false),
        Field::new("probability", DataType::Float64, false),
        Field::new(
            "predicted_trajectory_x",
            DataType::List(item.clone()),
            false,
        ),
        Field::new("predicted_trajectory_y", DataType::List(item), false),
    ]))
}

fn arrow_error(context: &str) -> impl Fn(arrow::error::ArrowError) -> MetricsError + '_ {
    move |e| MetricsError::invalid(context, e.to_string())
}

/// Submission → RecordBatch (rows ordered by scenario, track, mode).
pub fn to_record_batch(submission: &Submission) -> Result<RecordBatch, MetricsError> {
    let mut scenario_ids = Vec::new();
    let mut track_ids = Vec::new();
    let mut probabilities = Vec::new();
    let mut xs = ListBuilder::new(Float64Builder::new());
    let mut ys = ListBuilder::new(Float64Builder::new());
    for (scenario_id, scenario) in &submission.scenarios {
        for (track_id, track) in &scenario.tracks {
            for (trajectory, probability) in track.trajectories.iter().zip(&track.probabilities) {
                scenario_ids.push(scenario_id.as_str());
                track_ids.push(track_id.as_str());
                probabilities.push(*probability);
                for p in trajectory {
                    xs.values().append_value(p[0]);
                    ys.values().append_value(p[1]);
                }
                xs.append(true);
                ys.append(true);
            }
        }
    }
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(scenario_ids)),
        Arc::new(StringArray::from(track_ids)),
        Arc::new(Float64Array::from(probabilities)),
        Arc::new(xs.finish()),
        Arc::new(ys.finish()),
    ];
    RecordBatch::try_new(submission_schema(), columns).map_err(arrow_error("submission"))
}

fn list_values(array: &dyn Array, row: usize, context: &str) -> Result<Vec<f64>, MetricsError> {
    let values = match array.data_type() {
        DataType::List(_) => array.as_list::<i32>().value(row),
        DataType::LargeList(_) => array.as_list::<i64>().value(row),
        other => {
            return Err(MetricsError::invalid(
                context,
                format!("trajectory column is {other}, expected a list of floats"),
            ))
        }
    };
    let values = arrow::compute::cast(&values, &DataType::Float64).map_err(arrow_error(context))?;
    let values = values.as_primitive::<Float64Type>();
    if values.null_count() > 0 {
        return Err(MetricsError::invalid(context, "trajectory contains nulls"));
    }
    Ok(values.values().to_vec())
}

fn string_column<'a>(
    batch: &'a RecordBatch,
    name: &str,
    context: &str,
) -> Result<Vec<Option<&'a str>>, MetricsError> {
    let column = batch
        .column_by_name(name)
        .ok_or_else(|| MetricsError::invalid(context, format!("missing column `{name}`")))?;
    match column.data_type() {
        DataType::Utf8 => Ok(column.as_string::<i32>().iter().collect()),
        DataType::LargeUtf8 => Ok(column.as_string::<i64>().iter().collect()),
        DataType::Utf8View => Ok(column.as_string_view().iter().collect()),
        other => Err(MetricsError::invalid(
            context,
            format!("column `{name}` is {other}, expected strings"),
        )),
    }
}

/// Appends the rows of a RecordBatch in the submission schema to `submission`.
pub fn append_record_batch(
    submission: &mut Submission,
    batch: &RecordBatch,
    context: &str,
) -> Result<(), MetricsError> {
    let scenario_ids = string_column(batch, "scenario_id", context)?;
    let track_ids = string_column(batch, "track_id", context)?;
    let probability = batch
        .column_by_name("probability")
        .ok_or_else(|| MetricsError::invalid(context, "missing column `probability`"))?;
    let probability =
        arrow::compute::cast(probability, &DataType::Float64).map_err(arrow_error(context))?;
    let probability = probability.as_primitive::<Float64Type>();
    let xs = batch
        .column_by_name("predicted_trajectory_x")
        .ok_or_else(|| MetricsError::invalid(context, "missing column `predicted_trajectory_x`"))?;
    let ys = batch
        .column_by_name("predicted_trajectory_y")
        .ok_or_else(|| MetricsError::invalid(context, "missing column `predicted_trajectory_y`"))?;
    for row in 0..batch.num_rows() {
        let (Some(scenario_id), Some(track_id)) = (scenario_ids[row], track_ids[row]) else {
            return Err(MetricsError::invalid(
                context,
                format!("row {row}: null id"),
            ));
        };
        if probability.is_null(row) {
            return Err(MetricsError::invalid(
                context,
                format!("row {row}: null probability"),
            ));
        }
        let x = list_values(xs.as_ref(), row, context)?;
        let y = list_values(ys.as_ref(), row, context)?;
        if x.len() != y.len() {
            return Err(MetricsError::invalid(
                context,
                format!("row {row}: {} x values but {} y values", x.len(), y.len()),
            ));
        }
        let entry = submission
            .scenarios
            .entry(scenario_id.to_string())
            .or_default()
            .tracks
            .entry(track_id.to_string())
            .or_insert_with(|| TrackPrediction {
                trajectories: vec![],
                probabilities: vec![],
            });
        entry
            .trajectories
            .push(x.into_iter().zip(y).map(|(a, b)| [a, b]).collect());
        entry.probabilities.push(probability.value(row));
    }
    Ok(())
}

/// RecordBatch → Submission.
pub fn from_record_batch(batch: &RecordBatch) -> Result<Submission, MetricsError> {
    let mut submission = Submission::default();
    append_record_batch(&mut submission, batch, "record batch")?;
    Ok(submission)
}

fn file_error(path: &Path, message: impl ToString) -> MetricsError {
    MetricsError::File {
        path: path.display().to_string(),
        message: message.to_string(),
    }
}

/// Rows buffered before a row group is written by [`SubmissionWriter`].
const ROWS_PER_GROUP: usize = 16_384;

/// Writes a parquet submission scenario by scenario, validating each one, in
/// bounded memory (a row group every [`ROWS_PER_GROUP`] rows), into any writer. With
/// [`SubmissionWriter::create`] the file appears under its name only at
/// [`SubmissionWriter::finish`] (temp file, sync, rename) and dropping the writer
/// early removes the temporary file; with [`SubmissionWriter::to_writer`] the caller
/// owns the writer and gets it back from [`SubmissionWriter::into_inner`].
pub struct SubmissionWriter<W: Write + Send = File> {
    /// The file named in errors.
    path: std::path::PathBuf,
    /// The temporary file of [`SubmissionWriter::create`], removed on drop.
    temp: Option<std::path::PathBuf>,
    horizon: usize,
    writer: Option<ArrowWriter<W>>,
    pending: Submission,
    pending_rows: usize,
    tracks: usize,
}

impl SubmissionWriter<File> {
    /// Writes the submission file `path` (through a temporary file beside it).
    pub fn create(path: &Path, horizon: usize) -> Result<Self, MetricsError> {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let temp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
        let file = File::create(&temp).map_err(|e| file_error(path, e))?;
        let mut writer = Self::to_writer(file, path, horizon)?;
        writer.temp = Some(temp);
        Ok(writer)
    }

    /// Writes what is left, syncs the file and renames it into place.
    pub fn finish(mut self) -> Result<(), MetricsError> {
        let temp = self
            .temp
            .take()
            .expect("created by SubmissionWriter::create");
        let path = self.path.clone();
        let result = self.close().and_then(|file| {
            file.sync_all().map_err(|e| file_error(&path, e))?;
            std::fs::rename(&temp, &path).map_err(|e| file_error(&path, e))
        });
        if result.is_err() {
            let _ = std::fs::remove_file(&temp);
        }
        result
    }
}

impl<W: Write + Send> SubmissionWriter<W> {
    /// Writes the submission into `writer`; `path` names it in errors.
    pub fn to_writer(writer: W, path: &Path, horizon: usize) -> Result<Self, MetricsError> {
        let writer = ArrowWriter::try_new(writer, submission_schema(), None)
            .map_err(|e| file_error(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            temp: None,
            horizon,
            writer: Some(writer),
            pending: Submission::default(),
            pending_rows: 0,
            tracks: 0,
        })
    }

    /// Validates and adds one scenario's predictions.
    pub fn write_scenario(
        &mut self,
        scenario_id: &str,
        scenario: &ScenarioPrediction,
    ) -> Result<(), MetricsError> {
        scenario
            .validate(scenario_id, self.horizon)
            .map_err(|e| file_error(&self.path, e))?;
        self.pending_rows += scenario
            .tracks
            .values()
            .map(|t| t.trajectories.len())
            .sum::<usize>();
        self.tracks += scenario.tracks.len();
        self.pending
            .scenarios
            .insert(scenario_id.to_string(), scenario.clone());
        if self.pending_rows >= ROWS_PER_GROUP {
            self.flush()?;
        }
        Ok(())
    }

    /// Tracks written so far.
    pub fn num_tracks(&self) -> usize {
        self.tracks
    }

    /// The writer underneath.
    pub fn get_ref(&self) -> &W {
        self.writer.as_ref().expect("the writer is open").inner()
    }

    fn flush(&mut self) -> Result<(), MetricsError> {
        if self.pending.scenarios.is_empty() {
            return Ok(());
        }
        let batch = to_record_batch(&std::mem::take(&mut self.pending))?;
        self.pending_rows = 0;
        let writer = self.writer.as_mut().expect("the writer is open");
        writer
            .write(&batch)
            .map_err(|e| file_error(&self.path, e))?;
        writer.flush().map_err(|e| file_error(&self.path, e))
    }

    /// Writes what is left and the file's footer; returns the writer.
    fn close(&mut self) -> Result<W, MetricsError> {
        self.flush()?;
        let writer = self.writer.take().expect("the writer is open");
        writer.into_inner().map_err(|e| file_error(&self.path, e))
    }

    /// Writes what is left and the footer, and gives the writer back (the caller
    /// completes the file, e.g. commits an atomic file).
    pub fn into_inner(mut self) -> Result<W, MetricsError> {
        self.close()
    }
}

impl<W: Write + Send> Drop for SubmissionWriter<W> {
    fn drop(&mut self) {
        if let Some(temp) = self.temp.take() {
            self.writer.take();
            let _ = std::fs::remove_file(&temp);
        }
    }
}

/// Validates and writes a parquet submission file (temp file + rename: a failure
/// leaves no partial file).
pub fn write_parquet(
    submission: &Submission,
    path: &Path,
    horizon: usize,
) -> Result<(), MetricsError> {
    submission
        .validate(horizon)
        .map_err(|e| file_error(path, e))?;
    let mut writer = SubmissionWriter::create(path, horizon)?;
    for (scenario_id, scenario) in &submission.scenarios {
        writer.write_scenario(scenario_id, scenario)?;
    }
    writer.finish()
}

thread_local! {
    /// Set while this thread runs the parquet reader, whose panics become errors.
    static IN_GUARDED_READ: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Reads and validates a parquet submission file. The parquet reader panics on some
/// corrupt files (found by the corruption tests); such a panic becomes an error
/// naming the file, with no panic message printed.
pub fn read_parquet(path: &Path, horizon: usize) -> Result<Submission, MetricsError> {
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
    let read = std::panic::catch_unwind(|| read_parquet_unguarded(path, horizon));
    IN_GUARDED_READ.with(|flag| flag.set(false));
    read.unwrap_or_else(|_| {
        Err(file_error(
            path,
            "not a readable parquet file: the reader failed on malformed data",
        ))
    })
}

fn read_parquet_unguarded(path: &Path, horizon: usize) -> Result<Submission, MetricsError> {
    let file = File::open(path).map_err(|e| file_error(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| file_error(path, format!("not a readable parquet file: {e}")))?;
    let reader = reader.build().map_err(|e| file_error(path, e))?;
    let mut submission = Submission::default();
    let context = path.display().to_string();
    for batch in reader {
        let batch = batch.map_err(|e| file_error(path, e))?;
        append_record_batch(&mut submission, &batch, &context)?;
    }
    submission
        .validate(horizon)
        .map_err(|e| file_error(path, e))?;
    Ok(submission)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> Submission {
        let mut s = Submission::default();
        let trajectory = |dx: f64| {
            (0..60)
                .map(|i| [i as f64 + dx, 0.5 * i as f64])
                .collect::<Vec<_>>()
        };
        s.insert(
            "scene-a",
            "17",
            TrackPrediction {
                trajectories: vec![trajectory(0.0), trajectory(1.0)],
                probabilities: vec![0.75, 0.25],
            },
        );
        s.insert(
            "scene-b",
            "3",
            TrackPrediction {
                trajectories: vec![trajectory(2.0)],
                probabilities: vec![1.0],
            },
        );
        s
    }

    #[test]
    fn parquet_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub.parquet");
        let s = example();
        write_parquet(&s, &path, 60).unwrap();
        assert_eq!(read_parquet(&path, 60).unwrap(), s);
    }

    #[test]
    fn invalid_submissions_rejected_without_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.parquet");
        let mut s = example();
        s.scenarios
            .get_mut("scene-a")
            .unwrap()
            .tracks
            .get_mut("17")
            .unwrap()
            .probabilities = vec![0.5, 0.2];
        let err = write_parquet(&s, &path, 60).unwrap_err().to_string();
        assert!(err.contains("sum to"), "{err}");
        assert!(!path.exists());
        let mut s = example();
        s.scenarios
            .get_mut("scene-b")
            .unwrap()
            .tracks
            .get_mut("3")
            .unwrap()
            .trajectories[0][5][0] = f64::NAN;
        assert!(write_parquet(&s, &path, 60)
            .unwrap_err()
            .to_string()
            .contains("NaN"));
        // A sum off by 5e-4 passed the old 1e-3 tolerance; av2's np.isclose rejects it.
        let mut s = example();
        s.scenarios
            .get_mut("scene-a")
            .unwrap()
            .tracks
            .get_mut("17")
            .unwrap()
            .probabilities = vec![0.75, 0.2505];
        let err = write_parquet(&s, &path, 60).unwrap_err().to_string();
        assert!(err.contains("np.isclose"), "{err}");
        // f32 rounding of a renormalised vector is within np.isclose.
        let mut s = example();
        s.scenarios
            .get_mut("scene-a")
            .unwrap()
            .tracks
            .get_mut("17")
            .unwrap()
            .probabilities = vec![f64::from(0.75f32 + 1e-7), 0.25];
        write_parquet(&s, &path, 60).unwrap();
        std::fs::remove_file(&path).unwrap();
        // Two tracks of one scenario with different probabilities: rejected on write
        // and on read (evaluate used to take the last one silently).
        let mut s = example();
        let other = TrackPrediction {
            trajectories: s.scenarios["scene-a"].tracks["17"].trajectories.clone(),
            probabilities: vec![0.5, 0.5],
        };
        s.insert("scene-a", "18", other);
        let err = write_parquet(&s, &path, 60).unwrap_err().to_string();
        assert!(err.contains("share one probability"), "{err}");
        assert!(!path.exists());
        let batch = to_record_batch(&s).unwrap();
        let file = File::create(&path).unwrap();
        let mut writer = ArrowWriter::try_new(file, batch.schema(), None).unwrap();
        writer.write(&batch).unwrap();
        writer.close().unwrap();
        let err = read_parquet(&path, 60).unwrap_err().to_string();
        assert!(err.contains("share one probability"), "{err}");
        std::fs::write(&path, b"not parquet").unwrap();
        assert!(read_parquet(&path, 60)
            .unwrap_err()
            .to_string()
            .contains("not a readable parquet"));
    }
}
