//! File input/output for the command line: tables in, atomic writes out (errors name the
//! file and are bad input, exit code 2).

use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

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

/// A temporary file beside an output's target, renamed over it by [`Staged::commit`] only
/// when complete, so a failure never leaves a half-written file or loses the old one. An
/// existing file keeps its permissions (a new one gets the umask's, as `File::create` does),
/// and a symbolic link is followed: the file it points to is replaced, not the link. A device
/// or a FIFO is written straight into.
pub struct Staged {
    place: Place,
    shown: PathBuf,
}

/// Where the new contents go.
enum Place {
    /// A temporary file, renamed over `target` when complete.
    Temp {
        tmp: tempfile::NamedTempFile,
        target: PathBuf,
    },
    /// The target itself: a device or a FIFO (`/dev/null`, `/dev/stdout`), which a rename would
    /// replace with a regular file, and which holds no old contents to keep.
    Itself(PathBuf),
}

impl Staged {
    /// Stages a new version of `path`; `suffix` ends the temporary file's name (an encoder
    /// that goes by the extension needs it).
    pub fn new(path: &Path, suffix: &str) -> CliResult<Staged> {
        let fail = |e| io_error(path, e);
        let target = teleop_link::output_path::write_target(path);
        let existing = std::fs::metadata(&target).ok();
        if existing
            .as_ref()
            .is_some_and(|m| !m.is_file() && !m.is_dir())
        {
            return Ok(Staged {
                place: Place::Itself(target),
                shown: path.to_path_buf(),
            });
        }
        let dir = match target.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let tmp = tempfile::Builder::new()
            .suffix(suffix)
            .permissions(std::fs::Permissions::from_mode(0o666))
            .tempfile_in(dir)
            .map_err(fail)?;
        if let Some(m) = existing {
            tmp.as_file()
                .set_permissions(m.permissions())
                .map_err(fail)?;
        }
        Ok(Staged {
            place: Place::Temp { tmp, target },
            shown: path.to_path_buf(),
        })
    }

    /// Where to write the new contents.
    pub fn path(&self) -> &Path {
        match &self.place {
            Place::Temp { tmp, .. } => tmp.path(),
            Place::Itself(target) => target,
        }
    }

    /// Writes all of `contents`.
    fn write_all(&mut self, contents: &[u8]) -> CliResult {
        let fail = |e| io_error(&self.shown, e);
        match &mut self.place {
            Place::Temp { tmp, .. } => tmp.write_all(contents).map_err(fail),
            Place::Itself(target) => std::fs::OpenOptions::new()
                .write(true)
                .open(&*target)
                .and_then(|mut f| f.write_all(contents))
                .map_err(fail),
        }
    }

    /// Syncs the new contents and renames them over the target.
    pub fn commit(self) -> CliResult {
        let Place::Temp { tmp, target } = self.place else {
            return Ok(());
        };
        let shown = self.shown;
        tmp.as_file().sync_all().map_err(|e| io_error(&shown, e))?;
        tmp.persist(&target)
            .map_err(|e| io_error(&shown, e.error))?;
        Ok(())
    }
}

/// `path: error`, bad input, without the temporary file's name that tempfile's messages carry.
fn io_error(path: &Path, e: std::io::Error) -> CliError {
    let why = teleop_common::exit::io_message(&e);
    CliError::bad_input(format!("{}: {why}", path.display()))
}

/// Writes `contents` to `path` atomically (see [`Staged`]).
pub fn write_atomic(path: &Path, contents: &[u8]) -> CliResult {
    let mut staged = Staged::new(path, "")?;
    staged.write_all(contents)?;
    staged.commit()
}

/// The checks of outputs against inputs and each other, shared with the nodes' flags.
pub use teleop_link::node::{refuse_output_over_input, refuse_shared_outputs};

/// A flag's number of seconds, checked: positive, finite and at most `max_s`.
pub fn seconds(flag: &str, s: f64, max_s: f64) -> CliResult<std::time::Duration> {
    if !(s.is_finite() && s > 0.0 && s <= max_s) {
        // As typed, near enough: 1e300, not its 301 digits.
        let shown = if s.abs() >= 1e9 {
            format!("{s:e}")
        } else {
            s.to_string()
        };
        return Err(CliError::bad_input(format!(
            "{flag} {shown}: must be a positive number of seconds up to {max_s}"
        )));
    }
    Ok(std::time::Duration::from_secs_f64(s))
}

/// The longest `--duration` of a service (s): the nodes' bound.
pub use teleop_link::node::DURATION_MAX_S as SERVICE_MAX_S;

/// Prints one JSON object on stdout.
pub fn print_json(value: &serde_json::Value) {
    outln!("{}", serde_json::to_string(value).unwrap_or_default());
}
