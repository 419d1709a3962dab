//! The line a proxy prints once every listener is bound: its pid, seed and addresses.

use serde::{Deserialize, Serialize};

/// Prefix of the single start-up line printed on stdout by the CLI.
pub const READY_PREFIX: &str = "NETEM READY ";

/// Bound addresses, as printed after [`READY_PREFIX`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ready {
    pub pid: u32,
    pub seed: u64,
    /// `HOST:PORT` of the HTTP control API, if enabled.
    pub control: Option<String>,
    pub links: Vec<ReadyLink>,
}

/// One link in the READY line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReadyLink {
    pub name: String,
    pub proto: String,
    /// Actual listen endpoint, zenoh syntax (`tcp/127.0.0.1:40123`).
    pub listen: String,
    pub upstream: String,
}

impl Ready {
    /// `NETEM READY {json}` (one line).
    pub fn line(&self) -> String {
        let json = serde_json::to_string(self).unwrap_or_else(|_| "{}".into());
        format!("{READY_PREFIX}{json}")
    }

    /// Parses a READY line (for launchers and tests).
    pub fn parse_line(line: &str) -> Option<Ready> {
        serde_json::from_str(line.trim().strip_prefix(READY_PREFIX)?).ok()
    }
}
