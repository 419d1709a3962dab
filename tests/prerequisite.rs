//! What a test takes from its environment (network namespaces, python3, a TrueType font, the
//! real piezo record): where `TELEOP_REQUIRE` names the prerequisite (comma-separated, or
//! `all`), its absence fails the test; elsewhere the test is skipped with a `SKIPPED` line
//! written straight to the process's stderr, past the test harness's output capture, so
//! `cargo test` shows it. `.ci/run` sets `TELEOP_REQUIRE` for what it installs.
//!
//! Shared by the root package's integration tests and `teleop-common`'s (through `#[path]`).

use std::io::Write;

/// Whether `TELEOP_REQUIRE` names `what`.
pub fn required(what: &str) -> bool {
    std::env::var("TELEOP_REQUIRE")
        .unwrap_or_default()
        .split(',')
        .map(str::trim)
        .any(|w| w == what || w == "all")
}

/// Skips `test` for want of `what` (the caller returns next), or fails it if that
/// prerequisite is required here.
pub fn skip(what: &str, test: &str, reason: &str) {
    assert!(
        !required(what),
        "{test}: prerequisite `{what}` is required here (TELEOP_REQUIRE) but missing: {reason}"
    );
    let _ = writeln!(
        std::io::stderr().lock(),
        "SKIPPED {test}: {reason} (prerequisite `{what}`; TELEOP_REQUIRE={what} makes this a failure)"
    );
}
