//! The scenario reader on arrow-rs alone (no polars): what the Python wheel builds,
//! because polars is most of its cold build. The known columns of the file are read
//! as one arrow RecordBatch and exposed to the shared column rules as
//! [`RawColumn`]s, so both readers accept and reject the same files (checked by the
//! data crate's reader-parity tests on the real and synthetic scenes).

use std::fs::File;
use std::path::Path;

use arrow::array::{
    Array, ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, RecordBatchReader,
    StringArray,
};
use arrow::compute::{cast, concat_batches};
use arrow::datatypes::{DataType, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use super::columns::{ColumnSource, RawColumn};
use super::{guarded_read, is_known_column};
use crate::error::Result;

struct Table(RecordBatch);

impl ColumnSource for Table {
    fn height(&self) -> usize {
        self.0.num_rows()
    }

    fn has(&self, name: &str) -> bool {
        self.0.column_by_name(name).is_some()
    }

    fn raw(&self, name: &str) -> RawColumn {
        match self.0.column_by_name(name) {
            Some(column) => raw_column(column),
            None => RawColumn::Other("missing".into()),
        }
    }
}

fn raw_column(column: &ArrayRef) -> RawColumn {
    let dtype = column.data_type();
    // The column cast to `target`, downcast to its array type `A`.
    fn cast_as<A: Array + Clone + 'static>(column: &ArrayRef, target: &DataType) -> Option<A> {
        let values = cast(column, target).ok()?;
        values.as_any().downcast_ref::<A>().cloned()
    }
    let values = match dtype {
        DataType::Dictionary(_, value_type) => {
            return match cast(column, value_type) {
                Ok(values) => raw_column(&values),
                Err(_) => RawColumn::Other(dtype.to_string()),
            }
        }
        DataType::Boolean => column
            .as_any()
            .downcast_ref::<BooleanArray>()
            .map(|v| RawColumn::Bool(v.iter().collect())),
        t if t.is_integer() => cast_as::<Int64Array>(column, &DataType::Int64)
            .map(|v| RawColumn::Int(v.iter().collect())),
        t if t.is_floating() => cast_as::<Float64Array>(column, &DataType::Float64)
            .map(|v| RawColumn::Float(v.iter().collect())),
        t if t.is_numeric() => None,
        // Strings in every encoding (large, view, binary text, ...).
        _ => cast_as::<StringArray>(column, &DataType::Utf8)
            .map(|v| RawColumn::Str(v.iter().map(|s| s.map(str::to_owned)).collect())),
    };
    values.unwrap_or_else(|| RawColumn::Other(dtype.to_string()))
}

/// Reads the known columns of one scenario file and builds the [`Scenario`].
///
/// [`Scenario`]: crate::Scenario
pub(crate) fn load(path: &Path) -> Result<crate::Scenario> {
    let file = super::open_nonempty(path)?;
    let table = read_table(file, path)?;
    super::scenario_from_columns(&Table(table), path)
}

fn read_table(file: File, path: &Path) -> Result<RecordBatch> {
    // The parquet crate may panic on some malformed files; a panic must become an
    // error, as with polars.
    guarded_read(path, move || -> std::result::Result<RecordBatch, String> {
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| e.to_string())?;
        let known: Vec<usize> = builder
            .schema()
            .fields()
            .iter()
            .enumerate()
            .filter(|(_, field)| is_known_column(field.name()))
            .map(|(index, _)| index)
            .collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), known);
        let reader = builder
            .with_projection(mask)
            .build()
            .map_err(|e| e.to_string())?;
        let schema: SchemaRef = reader.schema();
        let batches = reader
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| e.to_string())?;
        concat_batches(&schema, &batches).map_err(|e| e.to_string())
    })
}
