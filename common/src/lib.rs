//! Models, controllers, stability analysis and wire protocol for delayed bilateral piezo
//! micro-teleoperation. Everything here is pure and deterministic (no clocks, no sockets), so
//! the same code runs in the simulator and in the real-time nodes.
//!
//! Map: [`hysteresis`] (modified Prandtl–Ishlinskii model, inverse, identification),
//! [`plant`] (simulated stage, master device, environment, operator), [`signals`] and
//! [`records`] (test inputs and open-loop records), [`table`] (numeric tables in text form),
//! [`nnls`] (constrained least squares), [`config`] (the one TOML configuration),
//! [`controller`] (master impedance and slave SMBIC laws), [`engage`] (engage state machine),
//! [`teleop`] (one side's per-period work), [`driver`] (hardware interface, simulated drivers),
//! [`protocol`] (wire messages), [`stability`] (Llewellyn analysis), [`sim`] (simulator),
//! [`metrics`] and [`recording`].
#![forbid(unsafe_code)]

pub mod config;
pub mod controller;
pub mod delay;
pub mod driver;
pub mod engage;
pub mod filters;
pub mod hysteresis;
pub mod metrics;
pub mod nnls;
pub mod plant;
pub mod protocol;
pub mod recording;
pub mod records;
pub mod rig;
pub mod signals;
pub mod sim;
pub mod stability;
pub mod table;
pub mod teleop;
