//! Models, controllers, stability analysis and wire protocol for delayed bilateral piezo
//! micro-teleoperation. Everything here is pure and deterministic (no clocks, no sockets), so
//! the same code runs in the simulator and in the real-time nodes.
//!
//! Map, lowest layer first (a module imports only those above it in this list; see
//! ARCHITECTURE.md):
//!
//! - pure building blocks: [`checks`] (parameter range checks), [`filters`], [`nnls`]
//!   (constrained least squares), [`signals`] (test inputs), [`table`] (numeric tables in text
//!   form), [`histogram`] (quantiles), [`delay`] (delay lines), [`pair`] (the parameters both
//!   sides of a pair must share);
//! - the parts, each owning its parameters: [`hysteresis`] (modified Prandtl–Ishlinskii model,
//!   inverse, identification), [`controller`] (master impedance and slave SMBIC laws),
//!   [`engage`] (engage state machine, force fade), [`stability`] (Llewellyn analysis),
//!   [`plant`] (simulated stage, master device, environment, operator);
//! - the wire: [`protocol`] (master ↔ slave messages), [`hil_packet`] (node ↔ rig packets);
//! - one side's period: [`driver`] (hardware traits; the `sim` drivers), [`side`] (what a
//!   master or slave does each period, between driver and link);
//! - composition: [`config`] (the one TOML file, made of the parts' sections),
//!   [`stage_records`] and [`stage_identification`] (the simulated stage's open-loop records
//!   and the model identified on them), [`recording`] and [`metrics`] (run recordings and their
//!   figures), [`sim`] (the simulator), [`exit`] (how every binary reports an error).
#![forbid(unsafe_code)]

pub mod calibration;
pub mod checks;
pub mod config;
pub mod controller;
pub mod delay;
pub mod driver;
pub mod engage;
pub mod exit;
pub mod filters;
pub mod hil_packet;
pub mod histogram;
pub mod hysteresis;
pub mod metrics;
pub mod nnls;
pub mod pair;
pub mod plant;
pub mod protocol;
pub mod recording;
pub mod side;
pub mod signals;
pub mod sim;
pub mod stability;
pub mod stage_identification;
pub mod stage_records;
pub mod table;
