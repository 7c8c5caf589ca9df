//! The one set of column rules both scenario readers share: a reader exposes its
//! columns as [`RawColumn`]s (booleans, integers, floats, strings, or a type it has
//! no value form for), and the typed getters here decide what a column may be —
//! timestamps as floats or integers, flags as booleans or 0/1, whole-number floats as
//! integers — with the same error, naming the file and the column, for either reader.

use std::path::Path;

use crate::error::{DataError, Result};

/// A column's values in the reader-independent form.
pub(crate) enum RawColumn {
    Bool(Vec<Option<bool>>),
    Int(Vec<Option<i64>>),
    Float(Vec<Option<f64>>),
    Str(Vec<Option<String>>),
    /// A type without a value form here (a list, binary that is not text, ...),
    /// described by the reader's name for it.
    Other(String),
}

impl RawColumn {
    fn type_name(&self) -> String {
        match self {
            RawColumn::Bool(_) => "a bool".into(),
            RawColumn::Int(_) => "an integer".into(),
            RawColumn::Float(_) => "a float".into(),
            RawColumn::Str(_) => "a string".into(),
            RawColumn::Other(name) => name.clone(),
        }
    }
}

/// One scenario file's table, as a reader exposes it. Columns are converted only
/// when asked for.
pub(crate) trait ColumnSource {
    fn height(&self) -> usize;
    fn has(&self, name: &str) -> bool;
    /// The column `name` (which [`ColumnSource::has`]).
    fn raw(&self, name: &str) -> RawColumn;
}

fn column(source: &dyn ColumnSource, path: &Path, name: &str) -> Result<RawColumn> {
    if !source.has(name) {
        return Err(DataError::Column {
            path: path.to_path_buf(),
            column: name.to_string(),
            message: "missing".to_string(),
        });
    }
    Ok(source.raw(name))
}

fn dtype_error(path: &Path, name: &str, expected: &str, found: &RawColumn) -> DataError {
    DataError::Column {
        path: path.to_path_buf(),
        column: name.to_string(),
        message: format!("expected {expected}, found {}", found.type_name()),
    }
}

/// Checks that every column named is present (the error names the first missing).
pub(crate) fn require(source: &dyn ColumnSource, path: &Path, names: &[&str]) -> Result<()> {
    match names.iter().find(|name| !source.has(name)) {
        Some(name) => column(source, path, name).map(|_| ()),
        None => Ok(()),
    }
}

/// Float or integer columns (timestamps are float in the dataset, int elsewhere).
pub(crate) fn f64_values(
    source: &dyn ColumnSource,
    path: &Path,
    name: &str,
) -> Result<Vec<Option<f64>>> {
    match column(source, path, name)? {
        RawColumn::Float(values) => Ok(values),
        RawColumn::Int(values) => Ok(values.into_iter().map(|v| v.map(|x| x as f64)).collect()),
        other => Err(dtype_error(path, name, "a number", &other)),
    }
}

/// Integer columns; floats are accepted when every value is a whole number.
pub(crate) fn i64_values(
    source: &dyn ColumnSource,
    path: &Path,
    name: &str,
) -> Result<Vec<Option<i64>>> {
    match column(source, path, name)? {
        RawColumn::Int(values) => Ok(values),
        RawColumn::Float(values) => values
            .into_iter()
            .enumerate()
            .map(|(row, v)| match v {
                Some(x) if x.fract() == 0.0 && x.abs() < 9.0e15 => Ok(Some(x as i64)),
                Some(x) => Err(DataError::Column {
                    path: path.to_path_buf(),
                    column: name.to_string(),
                    message: format!("expected a whole number, found {x} in row {row}"),
                }),
                None => Ok(None),
            })
            .collect(),
        other => Err(dtype_error(path, name, "an integer", &other)),
    }
}

/// String columns (each reader turns every string encoding — large, view,
/// dictionary, categorical — into [`RawColumn::Str`]).
pub(crate) fn str_values(
    source: &dyn ColumnSource,
    path: &Path,
    name: &str,
) -> Result<Vec<Option<String>>> {
    match column(source, path, name)? {
        RawColumn::Str(values) => Ok(values),
        other => Err(dtype_error(path, name, "a string", &other)),
    }
}

/// Boolean columns; some writers store flags as 0/1 integers.
pub(crate) fn bool_values(
    source: &dyn ColumnSource,
    path: &Path,
    name: &str,
) -> Result<Vec<Option<bool>>> {
    match column(source, path, name)? {
        RawColumn::Bool(values) => Ok(values),
        RawColumn::Int(values) => Ok(values.into_iter().map(|v| v.map(|x| x != 0)).collect()),
        other => Err(dtype_error(path, name, "a bool", &other)),
    }
}

/// The first non-null value of an optional column (`None` when the column is absent).
pub(crate) fn first_present<T>(
    source: &dyn ColumnSource,
    name: &str,
    read: impl Fn() -> Result<Vec<Option<T>>>,
) -> Result<Option<T>> {
    if !source.has(name) {
        return Ok(None);
    }
    Ok(read()?.into_iter().flatten().next())
}
