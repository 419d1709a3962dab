//! Integration tests that run the real binaries as separate processes (`CARGO_BIN_EXE_*`).

mod hil;
mod hysteresis;
mod nodes;
mod sim;
mod util;
