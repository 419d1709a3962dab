//! File input/output for the command line: tables in, atomic writes out (errors name the
//! file and are bad input, exit code 2).

use std::io::Write;
use std::path::Path;

use teleop_common::exit::{CliError, CliResult};
use teleop_common::table::{ColumnRef, Table};

/// Reads a whole text file, naming it in the error.
pub fn read_text(path: &Path) -> CliResult<String> {
    std::fs::read_to_string(path)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))
}

/// Reads and parses a numeric table (CSV with header, or whitespace-separated numbers).
pub fn read_table(path: &Path) -> CliResult<Table> {
    let text = read_text(path)?;
    Table::parse(&text).map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))
}

/// A column of a table, with the file named in the error.
pub fn column<'a>(table: &'a Table, col: &ColumnRef, path: &Path) -> CliResult<&'a [f64]> {
    table
        .column(col)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))
}

/// Writes `contents` to `path` atomically: a temporary file in the same directory, renamed
/// over the target only when complete, so a failure never leaves a half-written file.
pub fn write_atomic(path: &Path, contents: &[u8]) -> CliResult {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let fail = |e: std::io::Error| CliError::bad_input(format!("{}: {e}", path.display()));
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(fail)?;
    tmp.write_all(contents).map_err(fail)?;
    tmp.as_file().sync_all().map_err(fail)?;
    tmp.persist(path).map_err(|e| fail(e.error))?;
    Ok(())
}

/// Prints one JSON object on stdout.
pub fn print_json(value: &serde_json::Value) {
    println!("{}", serde_json::to_string(value).unwrap_or_default());
}
