//! One side of the teleoperator per struct — everything a master or slave does each control
//! period, between the hardware (sensors in, command out) and the link (messages in and out).
//! The simulator and the real-time nodes drive exactly these, so they compute the same thing.

mod master;
mod slave;

pub use master::{MasterSide, MasterSideParams, MasterTick};
pub use slave::{SlaveSide, SlaveSideParams, SlaveTick};
