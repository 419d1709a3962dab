//! The control laws of the paper (§5), as plain structs with an explicit time step and no
//! clock, I/O or allocation per step, returning the contribution of each term so tests and
//! plots can see inside. The same code runs in the simulator and in the real-time nodes.

pub mod compensator;
mod incremental_pi;
pub mod margins;
pub mod master;
pub mod reference;
pub mod slave;

pub use compensator::{Compensator, FeedforwardModel};
pub use master::{
    MasterControlParams, MasterController, MasterImpedance, MasterInputs, MasterModel,
    MasterNominal, MasterOutput,
};
pub use reference::{master_acceleration_rad_s2, ReferenceHold, SlaveReference};
pub use slave::{
    SlaveControlParams, SlaveController, SlaveImpedance, SlaveInputs, SlaveNominal, SlaveOutput,
    Switching,
};
