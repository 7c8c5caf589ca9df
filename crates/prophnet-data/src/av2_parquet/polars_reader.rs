//! The scenario reader on polars (the crate's default): the file's known columns as
//! a polars DataFrame, exposed to the shared column rules as [`RawColumn`]s. No
//! polars type leaves this file.

use std::fs::File;
use std::path::Path;

use polars::prelude::*;

use super::columns::{ColumnSource, RawColumn};
use super::{guarded_read, is_known_column};
use crate::error::Result;

struct Frame(DataFrame);

impl ColumnSource for Frame {
    fn height(&self) -> usize {
        self.0.height()
    }

    fn has(&self, name: &str) -> bool {
        self.0.column(name).is_ok()
    }

    fn raw(&self, name: &str) -> RawColumn {
        let Ok(column) = self.0.column(name) else {
            return RawColumn::Other("missing".into());
        };
        let dtype = column.dtype();
        let cast = |target: &DataType| column.cast(target).ok();
        let values = if dtype.is_bool() {
            column
                .bool()
                .ok()
                .map(|v| RawColumn::Bool(v.iter().collect()))
        } else if dtype.is_integer() {
            cast(&DataType::Int64)
                .and_then(|c| c.i64().ok().map(|v| RawColumn::Int(v.iter().collect())))
        } else if dtype.is_float() {
            cast(&DataType::Float64)
                .and_then(|c| c.f64().ok().map(|v| RawColumn::Float(v.iter().collect())))
        } else if dtype.is_numeric() {
            None
        } else {
            // Strings in any encoding polars has (categorical, binary text, ...).
            cast(&DataType::String).and_then(|c| {
                c.str()
                    .ok()
                    .map(|v| RawColumn::Str(v.iter().map(|s| s.map(str::to_owned)).collect()))
            })
        };
        values.unwrap_or_else(|| RawColumn::Other(dtype.to_string()))
    }
}

/// Reads the known columns of one scenario file and builds the [`Scenario`].
///
/// [`Scenario`]: crate::Scenario
pub(crate) fn load(path: &Path) -> Result<crate::Scenario> {
    let file = super::open_nonempty(path)?;
    let frame = read_frame(file, path)?;
    super::scenario_from_columns(&Frame(frame), path)
}

fn read_frame(file: File, path: &Path) -> Result<DataFrame> {
    // polars can panic on some malformed files; a panic here must become an error.
    // Parallelism is per scene (rayon) upstream; polars' own pool nested inside it
    // only adds stack depth, so read each file on the calling thread.
    guarded_read(path, move || -> PolarsResult<DataFrame> {
        let mut reader = ParquetReader::new(file);
        let schema = reader.schema()?;
        let known: Vec<String> = schema
            .iter_names()
            .map(|n| n.to_string())
            .filter(|n| is_known_column(n))
            .collect();
        reader
            .with_columns(Some(known))
            .read_parallel(ParallelStrategy::None)
            .finish()
    })
}
