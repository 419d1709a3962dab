//! The yardstick's thresholds: what it calls unstable, each with its reason (docs/metrics.md,
//! "The yardstick"), apart from the meters that apply them.

use serde::Serialize;

/// What the yardstick calls unstable (docs/metrics.md, "The yardstick").
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct YardstickLimits {
    /// Stage against the command in free space (µm): as `StabilityLimits::divergence_um`.
    pub command_error_free_um: f64,
    /// Command minus the slave's reference (µm): a stage this far off the operator's command is
    /// not under the operator's control.
    pub drift_um: f64,
    /// Contact force's sample-to-sample RMS in contact: at most the largest of this floor (N),
    /// `noise_factor` × the same figure of the load cell at rest, and the wall's stiffness × the
    /// stage's position-sensor noise (`position_noise_m`): a stage that vibrates against the
    /// wall by less than its own sensor's noise.
    pub chatter_floor_n: f64,
    pub chatter_noise_factor: f64,
    pub position_noise_m: f64,
    /// Contacts broken and re-made within an episode, per second of contact (make/break chatter).
    pub bounces_per_contact_s: f64,
    /// Master motion undone against the operator's intent and redone (rad of handle).
    pub master_oscillation_rad: f64,
    /// The last third of the run against the first: growth past this ratio, ending above this
    /// fraction of its limit (above the noise), is a run diverging slowly.
    pub growth_ratio: f64,
    pub growth_floor: f64,
    /// A run the caller sent safe on purpose (a fault test's stall): its disengagements are
    /// reported, not judged.
    pub allow_disengagement: bool,
}

impl Default for YardstickLimits {
    fn default() -> Self {
        YardstickLimits {
            command_error_free_um: 20.0,
            drift_um: 20.0,
            chatter_floor_n: 3e-4,
            chatter_noise_factor: 2.0,
            position_noise_m: 2e-9,
            bounces_per_contact_s: 1.0,
            master_oscillation_rad: 0.01,
            growth_ratio: 2.0,
            growth_floor: 0.25,
            allow_disengagement: false,
        }
    }
}
