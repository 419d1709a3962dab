//! How every binary of the project ends: one error type carrying its exit code (2: bad input a
//! user can fix — a file, value, flag or setting; 1: a run that started and failed), one
//! rendering of clap's argument errors as a single line, and the last line a failing command
//! prints. `teleop`, `master-node`, `slave-node` and `netem` all end through here.

use std::ffi::OsString;
use std::fmt::Display;

/// Exit code for bad input (files, values, flags).
pub const EXIT_BAD_INPUT: u8 = 2;
/// Exit code for a run that started but failed (a node crashed, a socket broke, …).
pub const EXIT_FAILURE: u8 = 1;

/// A command's failure: a one-line message and the process exit code.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CliError {
    pub message: String,
    pub code: u8,
}

pub type CliResult<T = ()> = Result<T, CliError>;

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

    /// The same failure with `context: ` in front of its message.
    pub fn context(self, context: impl Display) -> CliError {
        CliError {
            message: format!("{context}: {}", self.message),
            code: self.code,
        }
    }
}

impl Display for CliError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for CliError {}

/// Prints a line on stdout, for every binary in place of `println!`, which panics when the
/// write fails (`teleop stability | head -1`: "Broken pipe", exit 101). The error is dropped
/// instead and the command goes on to its own exit code: a reader that left wants no more,
/// and a command that supervises processes (`teleop demo`) must still stop them, which a
/// default SIGPIPE's kill would not let it do.
pub fn print_line(args: std::fmt::Arguments) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = out.write_fmt(args).and_then(|()| out.write_all(b"\n"));
}

/// An I/O error's message without the temporary file's name that `tempfile` appends
/// (`… at path "/dir/.tmpXXXX"`): the caller names the user's path instead.
pub fn io_message(e: &std::io::Error) -> String {
    let text = e.to_string();
    match text.rfind(" at path \"") {
        Some(i) => text[..i].to_string(),
        None => text,
    }
}

/// Parses `program`'s command line from `args` (the first is the program name). `--help` and
/// `--version` are printed as clap renders them (exit code 0; a missing subcommand prints the
/// help with code 2); any other argument error is printed as one line naming the flag, with
/// code 2. `Err` carries the exit code to return.
pub fn parse_args<T, I, A>(program: &str, args: I) -> Result<T, u8>
where
    T: clap::Parser,
    I: IntoIterator<Item = A>,
    A: Into<OsString> + Clone,
{
    use clap::error::ErrorKind;
    T::try_parse_from(args).map_err(|e| match e.kind() {
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
            let _ = e.print();
            0
        }
        ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            let _ = e.print();
            EXIT_BAD_INPUT
        }
        _ => {
            eprintln!("{program}: error: {} (see --help)", one_line(&e));
            EXIT_BAD_INPUT
        }
    })
}

/// clap's message without its usage block, tips and `error:` prefix, on one line.
fn one_line(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let lines: Vec<&str> = text
        .lines()
        .take_while(|l| !l.starts_with("Usage:"))
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("tip:") && !l.starts_with("For more"))
        .collect();
    let line = lines.join(" ");
    line.strip_prefix("error: ").unwrap_or(&line).to_string()
}

/// Prints a failure as `program: error: message` on stderr and returns its exit code (0 for
/// success).
pub fn report(program: &str, result: CliResult) -> u8 {
    match result {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("{program}: error: {}", e.message);
            e.code
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn io_messages_drop_the_temporary_files_name() {
        let e = std::io::Error::new(
            std::io::ErrorKind::NotFound,
            "No such file or directory (os error 2) at path \"/d/.tmpAbC123\"",
        );
        assert_eq!(io_message(&e), "No such file or directory (os error 2)");
        let plain = std::io::Error::from_raw_os_error(28);
        assert_eq!(io_message(&plain), plain.to_string());
    }

    #[derive(Debug, Parser)]
    struct Args {
        #[arg(long)]
        rate_hz: f64,
    }

    #[test]
    fn argument_errors_are_exit_code_2_and_help_is_0() {
        assert_eq!(
            parse_args::<Args, _, _>("t", ["t", "--rate-hz", "x"]).unwrap_err(),
            EXIT_BAD_INPUT
        );
        let e = Args::try_parse_from(["t", "--rate-hz", "x"]).unwrap_err();
        let line = one_line(&e);
        assert!(line.contains("--rate-hz") && !line.contains('\n'), "{line}");
        assert!(!line.starts_with("error:"), "{line}");
        assert_eq!(
            parse_args::<Args, _, _>("t", ["t", "--rate-hz", "5"])
                .unwrap()
                .rate_hz,
            5.0
        );
    }

    #[test]
    fn failures_keep_their_code_and_gain_context() {
        let e = CliError::bad_input("kf = -1").context("run.toml");
        assert_eq!((e.code, e.message.as_str()), (2, "run.toml: kf = -1"));
        assert_eq!(report("t", Err(CliError::failure("x"))), EXIT_FAILURE);
        assert_eq!(report("t", Ok(())), 0);
    }
}
