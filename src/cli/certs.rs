//! `teleop certs`: a pair's certificate folder for the secure link — a CA, and a certificate
//! and key per role (master, slave, observer, router) signed by it (`teleop_link::security`).

use std::path::PathBuf;

use clap::Args;
use serde_json::json;
use teleop_common::exit::{CliError, CliResult};
use teleop_link::security;

use super::io::print_json;

#[derive(Debug, Args)]
pub struct CertsArgs {
    /// The pair's name (`[link] pair`): the certificates' common names are teleop-PAIR-ROLE,
    /// which the access-control rules match.
    #[arg(long)]
    pub pair: String,
    /// Folder to write ca.pem and ROLE-cert.pem / ROLE-key.pem into (created if needed).
    #[arg(long, value_name = "DIR")]
    pub output: PathBuf,
    /// A host name or IP address the nodes are reached at, written into every certificate
    /// (repeatable; needed only with `[link.security] verify_name = true`).
    #[arg(long = "host", default_values_t = ["localhost".to_string(), "127.0.0.1".to_string()])]
    pub hosts: Vec<String>,
    /// Validity in days.
    #[arg(long, default_value_t = 365, value_parser = clap::value_parser!(u32).range(1..=3650))]
    pub days: u32,
    /// Replace the certificates already in the folder.
    #[arg(long)]
    pub force: bool,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

pub fn certs_cmd(a: &CertsArgs) -> CliResult {
    let link = teleop_common::config::LinkParams {
        pair: a.pair.clone(),
        ..Default::default()
    };
    link.validate()
        .map_err(|e| CliError::bad_input(format!("--pair: {e}")))?;
    for h in &a.hosts {
        check_host(h)?;
    }
    let certs = security::generate(&a.pair, &a.hosts, a.days)
        .map_err(|e| CliError::bad_input(format!("--host: {e}")))?;
    let written = security::write(&a.output, &certs, a.force)?;
    if a.json {
        let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
        print_json(
            &json!({"pair": a.pair, "files": names, "days": a.days, "hosts": a.hosts,
            "common_names": security::ROLES.iter().map(|r| security::common_name(&a.pair, r)).collect::<Vec<_>>()}),
        );
    } else {
        outln!(
            "teleop certs: a CA and the master, slave, observer and router certificates of pair {:?} in {} (valid {} days)",
            a.pair,
            a.output.display(),
            a.days
        );
        for p in written {
            outln!("  {}", p.display());
        }
        outln!(
            "run the nodes with --secure {} and quic/HOST:PORT endpoints; copy the folder to both machines, or only ca.pem and the node's own ROLE-cert.pem/ROLE-key.pem",
            a.output.display()
        );
    }
    Ok(())
}

/// A `--host` a certificate can name: an IP address, or a DNS name (labels of letters, digits
/// and hyphens, 1–63 characters, not starting or ending with a hyphen; `*.` first allowed).
fn check_host(h: &str) -> CliResult {
    if h.parse::<std::net::IpAddr>().is_ok() {
        return Ok(());
    }
    let name = h.strip_prefix("*.").unwrap_or(h);
    let label_ok = |l: &str| {
        (1..=63).contains(&l.len())
            && l.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
            && !l.starts_with('-')
            && !l.ends_with('-')
    };
    if h.len() <= 253 && name.split('.').all(label_ok) {
        Ok(())
    } else {
        Err(CliError::bad_input(format!(
            "--host {h:?}: not an IP address or a DNS name (letters, digits, hyphens and dots)"
        )))
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn hosts_are_ip_addresses_or_dns_names() {
        for h in [
            "localhost",
            "10.0.0.2",
            "::1",
            "stage-1.lab.example",
            "*.lab.example",
        ] {
            assert!(super::check_host(h).is_ok(), "{h}");
        }
        for h in ["", "bad host!", "-x.lab", "a..b", "x_y.lab", "*"] {
            assert!(super::check_host(h).is_err(), "{h:?}");
        }
    }
}
