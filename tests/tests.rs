//! Integration tests that run the real binaries as separate processes (`CARGO_BIN_EXE_*`).

mod analyze;
mod architecture;
mod cli_flags;
mod doc_commands;
mod docs;
mod faults;
mod hil;
mod hysteresis;
mod netem;
mod nodes;
mod observe;
mod prerequisite;
mod recording;
mod router;
mod security;
mod sim;
mod util;
mod view;
