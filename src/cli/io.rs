//! File input/output for the command line: tables in, atomic writes out, and the error type
//! that maps bad input to exit code 2.

use std::fmt::Display;
use std::io::Write;
use std::path::Path;

use teleop_common::table::{ColumnRef, Table};

/// A command-line failure: a one-line message and the process exit code.
#[derive(Debug)]
pub struct CliError {
    pub message: String,
    pub code: u8,
}

/// Exit code for bad input (files, values, flags).
pub const EXIT_BAD_INPUT: u8 = 2;
/// Exit code for a run that started but failed (a node crashed, a socket broke, …).
pub const EXIT_FAILURE: u8 = 1;

impl CliError {
    pub fn bad_input(message: impl Display) -> CliError {
        CliError {
            message: message.to_string(),
            code: EXIT_BAD_INPUT,
        }
    }
    pub fn failure(message: impl Display) -> CliError {
        CliError {
            message: message.to_string(),
            code: EXIT_FAILURE,
        }
    }
}

pub type CliResult<T = ()> = Result<T, CliError>;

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

/// Prints `--help`/`--version` as clap renders them; any other argument error as one line
/// (clap's own first line, without the usage block) with exit code 2.
pub fn exit_on_clap_error(e: clap::Error) -> std::process::ExitCode {
    use clap::error::ErrorKind;
    match e.kind() {
        ErrorKind::DisplayHelp
        | ErrorKind::DisplayVersion
        | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            let _ = e.print();
            if e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
                std::process::ExitCode::from(EXIT_BAD_INPUT)
            } else {
                std::process::ExitCode::SUCCESS
            }
        }
        _ => {
            let text = e.render().to_string();
            let message: Vec<&str> = text
                .lines()
                .take_while(|l| !l.starts_with("Usage:"))
                .map(str::trim)
                .filter(|l| {
                    !l.is_empty()
                        && !l.starts_with("tip:")
                        && !l.starts_with("For more information")
                })
                .collect();
            let message = message.join(" ");
            let message = message.strip_prefix("error: ").unwrap_or(&message);
            eprintln!("teleop: error: {message} (see --help)");
            std::process::ExitCode::from(EXIT_BAD_INPUT)
        }
    }
}
