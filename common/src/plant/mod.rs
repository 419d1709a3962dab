//! Simulated hardware: the plants the controllers drive when no real rig is attached.

pub mod environment;
mod linear_step;
pub mod master_device;
pub mod operator;
pub mod piezo_stage;
pub mod preisach;

pub use environment::{Cantilever, ContactLaw, EnvironmentParams};
pub use master_device::{HandSpring, MasterDevice, MasterDeviceParams};
pub use operator::{Operator, OperatorParams, Scenario, StiffContactParams};
pub use piezo_stage::{
    BoucWen, BoucWenParams, HysteresisFamily, PiezoStage, PiezoStageParams, StageHysteresis,
    StageVariant, VariantHysteresis,
};
pub use preisach::{Preisach, PreisachParams};
