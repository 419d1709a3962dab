//! The `teleop` command line: one module per group of subcommands.

pub mod analyze;
pub mod calibrate;
pub mod certs;
pub mod demo;
pub mod estop;
pub mod hysteresis;
pub mod io;
pub mod plant;
pub mod router;
pub mod sim;
pub mod stability;
pub mod view;
