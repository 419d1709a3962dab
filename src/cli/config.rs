//! Loading the TOML configuration for the command line.

use std::path::Path;

use teleop_common::config::Config;

use super::io::{read_text, CliError, CliResult};

/// Loads and validates a configuration file; the error names the file and the key.
pub fn load(path: &Path) -> CliResult<Config> {
    let text = read_text(path)?;
    Config::from_toml(&text).map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))
}

/// The configuration from `--config`, or the built-in defaults.
pub fn load_or_default(path: Option<&Path>) -> CliResult<Config> {
    match path {
        Some(p) => load(p),
        None => Ok(Config::default()),
    }
}
