//! The one configuration of the system: plants, environment, operator, desired impedances,
//! gains, scaling, delays, rates and noise. Loaded from TOML (`config/teleop.toml` is the
//! documented default, and a test checks that it equals `Config::default()`); every table and
//! key is optional and falls back to the default. Unknown keys are errors, so a typo is caught.
//!
//! Units: SI (m, kg, N, s, rad) unless a key's suffix says otherwise (`_um`, `_hz`, `_v`).

use serde::{Deserialize, Serialize};

use crate::engage::EngageParams;
use crate::plant::PiezoStageParams;

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub master: MasterConfig,
    pub slave: SlaveConfig,
    pub environment: EnvironmentParams,
    pub operator: OperatorParams,
    pub teleop: TeleopParams,
    pub engage: EngageParams,
    pub link: LinkParams,
    pub identification: IdentificationParams,
    pub analysis: AnalysisParams,
}

/// Master side: the device of eq (1), its desired impedance (24) and its loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterConfig {
    pub device: MasterDeviceParams,
    pub impedance: MasterImpedance,
    pub control: MasterControlParams,
    pub driver: DriverParams,
}

impl Default for MasterConfig {
    fn default() -> Self {
        MasterConfig {
            device: MasterDeviceParams::default(),
            impedance: MasterImpedance::default(),
            control: MasterControlParams::default(),
            // The master's period is 1 ms: a rig on another port, with a longer answer budget.
            driver: DriverParams {
                peer: "127.0.0.1:9101".into(),
                reply_budget_us: 600,
                max_missed_periods: 20,
                ..DriverParams::default()
            },
        }
    }
}

/// The 1-DOF DC-motor master of eq (1): `j θ̈ + b θ̇ + k θ = u + L F_h`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterDeviceParams {
    /// Rotor + handle inertia `j_m` (kg·m²).
    pub inertia_kg_m2: f64,
    /// Viscous friction `b_m` (N·m·s/rad).
    pub damping_n_m_s_per_rad: f64,
    /// Return-spring stiffness `k_m` (N·m/rad).
    pub stiffness_n_m_per_rad: f64,
    /// Lever arm `L_m` between the handle force and the shaft (m).
    pub lever_arm_m: f64,
    /// Encoder counts per revolution (after quadrature).
    pub encoder_counts_per_rev: f64,
    /// Handle load-cell noise, standard deviation (N).
    pub force_noise_n: f64,
    /// Motor torque limit (N·m).
    pub torque_limit_n_m: f64,
}

impl Default for MasterDeviceParams {
    fn default() -> Self {
        MasterDeviceParams {
            inertia_kg_m2: 2.0e-4,
            damping_n_m_s_per_rad: 1.0e-3,
            stiffness_n_m_per_rad: 0.01,
            lever_arm_m: 0.1,
            encoder_counts_per_rev: 1048576.0,
            force_noise_n: 0.002,
            torque_limit_n_m: 5.0,
        }
    }
}

/// Desired master impedance (24): `J̄ θ̈ + b̄ θ̇ + k̄ θ = L (F_h − k_f F_e^d)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterImpedance {
    pub inertia_kg_m2: f64,
    pub damping_n_m_s_per_rad: f64,
    pub stiffness_n_m_per_rad: f64,
}

impl Default for MasterImpedance {
    fn default() -> Self {
        MasterImpedance {
            inertia_kg_m2: 0.002,
            damping_n_m_s_per_rad: 0.7,
            stiffness_n_m_per_rad: 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterControlParams {
    /// Control loop rate (Hz).
    pub rate_hz: f64,
    /// Cut-off of the encoder velocity filter (Hz).
    pub velocity_filter_hz: f64,
    /// Time over which force feedback fades out when the slave stream goes stale (s).
    pub force_fade_s: f64,
}

impl Default for MasterControlParams {
    fn default() -> Self {
        MasterControlParams {
            rate_hz: 1000.0,
            velocity_filter_hz: 200.0,
            force_fade_s: 0.2,
        }
    }
}

/// Slave side: the stage, the controller's nominal model, desired impedance and gains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveConfig {
    pub stage: PiezoStageParams,
    pub nominal: SlaveNominal,
    pub impedance: SlaveImpedance,
    pub control: SlaveControlParams,
    pub driver: DriverParams,
}

/// Which hardware driver a node uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    /// The built-in simulated plant, in lockstep with the node's loop.
    Sim,
    /// An external rig or plant process over UDP (PROTOCOL.md, "Hardware-in-the-loop").
    Udp,
}

/// A node's hardware driver and, for `udp`, how it reaches the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriverParams {
    pub kind: DriverKind,
    /// The rig's address (`udp`).
    pub peer: String,
    /// Local address the driver binds (`udp`).
    pub bind: String,
    /// How long, inside each control period, the node waits for the rig's answer (µs).
    pub reply_budget_us: u64,
    /// For how many periods without an answer the last good reading is reused before the node
    /// goes to its safe state.
    pub max_missed_periods: u32,
}

impl Default for DriverParams {
    fn default() -> Self {
        DriverParams {
            kind: DriverKind::Sim,
            peer: "127.0.0.1:9100".into(),
            bind: "0.0.0.0:0".into(),
            reply_budget_us: 60,
            max_missed_periods: 100,
        }
    }
}

impl DriverParams {
    /// `period_s`: the node's control period, which the reply budget must fit in.
    pub fn validate(&self, key: &str, period_s: f64) -> Result<(), String> {
        for (k, v) in [("peer", &self.peer), ("bind", &self.bind)] {
            if v.parse::<std::net::SocketAddr>().is_err() {
                return Err(format!("{key}.{k} = {v:?}: expected IP:PORT"));
            }
        }
        if self.reply_budget_us == 0 || self.reply_budget_us as f64 * 1e-6 >= period_s {
            return Err(format!(
                "{key}.reply_budget_us = {}: must be positive and shorter than the control period ({:.0} us)",
                self.reply_budget_us,
                period_s * 1e6
            ));
        }
        if self.max_missed_periods == 0 {
            return Err(format!("{key}.max_missed_periods must be at least 1"));
        }
        Ok(())
    }
}

/// The controller's nominal model of the stage (eq 6): what it believes `m_s, b_s, k_s` are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveNominal {
    pub mass_kg: f64,
    pub damping_n_s_per_m: f64,
    pub stiffness_n_per_m: f64,
}

impl Default for SlaveNominal {
    fn default() -> Self {
        // Off the simulated stage (0.06 kg, 37 N·s/m, 2.5e5 N/m): P_est absorbs the difference.
        // The mass is taken at half the true one on purpose: the perturbation estimate closes a
        // time-delay-control loop whose gain is m̂/m, and with the one period of sensor age the
        // udp driver adds, m̂/m ≈ 0.8 limit-cycles while 0.5 keeps a wide margin.
        SlaveNominal {
            mass_kg: 0.03,
            damping_n_s_per_m: 30.0,
            stiffness_n_per_m: 2.2e5,
        }
    }
}

/// Desired slave impedance (26): `m̄ ẍ̃ + b̄ ẋ̃ + k̄ x̃ = −F_e`, `x̃ = x_s − k_p θ_m^d`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveImpedance {
    pub mass_kg: f64,
    pub damping_n_s_per_m: f64,
    pub stiffness_n_per_m: f64,
}

impl Default for SlaveImpedance {
    fn default() -> Self {
        SlaveImpedance {
            mass_kg: 0.005,
            damping_n_s_per_m: 15.0,
            stiffness_n_per_m: 200.0,
        }
    }
}

/// How the sliding-mode term switches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Switching {
    /// Boundary layer `sat(S/φ)` (chattering-free, eq 45).
    Sat,
    /// The discontinuous `sgn(S)` of eq (37) (chatters; kept for the ablation).
    Sgn,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveControlParams {
    /// Control loop rate (Hz). Below ~5 kHz the loop cannot hold the stage (NOTES §6).
    pub rate_hz: f64,
    /// Switching gain `γ` (N).
    pub gamma_n: f64,
    /// Sliding-surface gain `λ` (N·s/m).
    pub lambda_n_s_per_m: f64,
    /// Boundary-layer thickness `φ` (m/s; `S` has units of velocity).
    pub boundary_layer_m_s: f64,
    pub switching: Switching,
    /// Cut-off of the low-pass on the perturbation estimate (Hz).
    pub perturbation_filter_hz: f64,
    /// Cut-off of the velocity estimate from the strain gauge (Hz).
    pub velocity_filter_hz: f64,
    /// Cut-off of the acceleration estimate (Hz).
    pub acceleration_filter_hz: f64,
    /// Use the inverse-PI feedforward (off: a linear inverse `x/gain`; ablation).
    pub feedforward: bool,
    /// Use the perturbation estimate `P_est` (off: ablation).
    pub perturbation_estimation: bool,
    /// Voltage slew limit in the safe state (V/s).
    pub safe_slew_v_per_s: f64,
}

impl Default for SlaveControlParams {
    fn default() -> Self {
        SlaveControlParams {
            rate_hz: 10_000.0,
            gamma_n: 0.05,
            lambda_n_s_per_m: 10.0,
            boundary_layer_m_s: 0.002,
            switching: Switching::Sat,
            perturbation_filter_hz: 300.0,
            velocity_filter_hz: 1000.0,
            acceleration_filter_hz: 500.0,
            feedforward: true,
            perturbation_estimation: true,
            safe_slew_v_per_s: 200.0,
        }
    }
}

/// The paper's cantilever on a rigid wall: a unilateral spring–damper, measured by a load cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvironmentParams {
    /// Stage position where contact begins (µm).
    pub contact_position_um: f64,
    /// Cantilever stiffness (N/m; "low stiffness" next to the 0.25 N/µm stage).
    pub stiffness_n_per_m: f64,
    pub damping_n_s_per_m: f64,
    /// Load-cell noise, standard deviation (N).
    pub force_noise_n: f64,
}

impl Default for EnvironmentParams {
    fn default() -> Self {
        EnvironmentParams {
            contact_position_um: 50.0,
            stiffness_n_per_m: 300.0,
            damping_n_s_per_m: 0.05,
            force_noise_n: 1.0e-4,
        }
    }
}

/// The simulated operator: a passive hand impedance pulling the handle toward an intended
/// trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OperatorParams {
    /// Hand stiffness at the handle (N/m).
    pub stiffness_n_per_m: f64,
    /// Hand damping at the handle (N·s/m).
    pub damping_n_s_per_m: f64,
    /// Intended slave position at home (µm, through the scaling).
    pub home_um: f64,
    /// How far past the wall the operator intends to push in the contact task (µm).
    pub push_um: f64,
    /// Duration of one move of the contact task (s).
    pub move_s: f64,
    /// Hold time in contact (s).
    pub hold_s: f64,
    /// Rest time at home between repetitions (s).
    pub rest_s: f64,
    /// Amplitude of the free-motion reference (µm, peak, around home + amplitude).
    pub free_amplitude_um: f64,
    /// The operator holds home this long before starting the task (s), so the slave can align.
    pub start_delay_s: f64,
}

impl Default for OperatorParams {
    fn default() -> Self {
        OperatorParams {
            stiffness_n_per_m: 400.0,
            damping_n_s_per_m: 20.0,
            home_um: 20.0,
            push_um: 20.0,
            move_s: 4.0,
            hold_s: 3.0,
            rest_s: 1.0,
            free_amplitude_um: 20.0,
            start_delay_s: 3.0,
        }
    }
}

/// Scaling and delays of eqs (22)–(23).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TeleopParams {
    /// Position scale `k_p`: 180° of master rotation = 100 µm, i.e. 100/π µm/rad.
    pub kp_um_per_rad: f64,
    /// Force scale `k_f` (N at the master per N at the slave).
    pub kf: f64,
    /// Master → slave delay `T1` (s).
    pub t1_s: f64,
    /// Slave → master delay `T2` (s).
    pub t2_s: f64,
    /// Slave position commanded at master angle 0 (µm): the origin of the scaled workspace.
    pub slave_offset_um: f64,
}

impl Default for TeleopParams {
    fn default() -> Self {
        TeleopParams {
            kp_um_per_rad: 100.0 / std::f64::consts::PI,
            kf: 100.0,
            t1_s: 0.8,
            t2_s: 0.7,
            slave_offset_um: 0.0,
        }
    }
}

/// The network link between the nodes (Zenoh) and the real-time loops that feed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkParams {
    /// Key expressions are `<namespace>/<pair>/…`.
    pub namespace: String,
    /// Name of this master–slave pair (several pairs can share a Zenoh network).
    pub pair: String,
    /// Optional Zenoh JSON5 configuration file passed through (mode, TLS, authentication, …);
    /// the endpoints and scouting settings here are applied on top of it unless it sets them.
    pub zenoh_config: String,
    /// Zenoh endpoints each node listens on / connects to (flags override these).
    pub master_listen: Vec<String>,
    pub master_connect: Vec<String>,
    pub slave_listen: Vec<String>,
    pub slave_connect: Vec<String>,
    /// State messages per second in each direction (the slave's 10 kHz loop publishes every
    /// `slave.control.rate_hz / exchange_rate_hz` ticks).
    pub exchange_rate_hz: f64,
    /// Zenoh link handshake timeouts (ms): a link through a long delay needs several round trips.
    pub open_timeout_ms: u64,
    /// Control-loop timing: the thread's timer slack (ns), how long before each deadline the loop
    /// stops sleeping and spins (µs), and the SCHED_FIFO priority to ask for (0: do not).
    pub timer_slack_ns: u64,
    pub spin_us: u64,
    pub rt_priority: i32,
}

impl Default for LinkParams {
    fn default() -> Self {
        LinkParams {
            namespace: "teleop".into(),
            pair: "pair1".into(),
            zenoh_config: String::new(),
            master_listen: vec![],
            master_connect: vec!["tcp/127.0.0.1:7447".into()],
            slave_listen: vec!["tcp/0.0.0.0:7447".into()],
            slave_connect: vec![],
            exchange_rate_hz: 1000.0,
            open_timeout_ms: 30_000,
            timer_slack_ns: 1,
            spin_us: 20,
            rt_priority: 0,
        }
    }
}

impl LinkParams {
    pub fn validate(&self) -> Result<(), String> {
        for (k, v) in [("namespace", &self.namespace), ("pair", &self.pair)] {
            let ok = !v.is_empty()
                && v.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
            if !ok {
                return Err(format!(
                    "link.{k} = {v:?}: use letters, digits, '-', '_' or '.' (it becomes a key expression chunk)"
                ));
            }
        }
        if !(self.exchange_rate_hz.is_finite() && self.exchange_rate_hz > 0.0) {
            return Err(format!(
                "link.exchange_rate_hz = {}: must be positive",
                self.exchange_rate_hz
            ));
        }
        for (k, list) in [
            ("master_listen", &self.master_listen),
            ("master_connect", &self.master_connect),
            ("slave_listen", &self.slave_listen),
            ("slave_connect", &self.slave_connect),
        ] {
            for e in list {
                check_endpoint(e).map_err(|m| format!("link.{k}: {m}"))?;
            }
        }
        if self.spin_us > 10_000 {
            return Err(format!("link.spin_us = {}: at most 10000", self.spin_us));
        }
        if !(0..=99).contains(&self.rt_priority) {
            return Err(format!(
                "link.rt_priority = {}: 0 (off) … 99",
                self.rt_priority
            ));
        }
        Ok(())
    }

    /// `<namespace>/<pair>/<leaf>`.
    pub fn key(&self, leaf: &str) -> String {
        format!("{}/{}/{}", self.namespace, self.pair, leaf)
    }
}

/// A Zenoh endpoint `proto/host:port` with a protocol this build carries.
pub fn check_endpoint(e: &str) -> Result<(), String> {
    let (proto, addr) = e.split_once('/').ok_or_else(|| {
        format!("{e:?} is not an endpoint (expected tcp/HOST:PORT or udp/HOST:PORT)")
    })?;
    if !matches!(proto, "tcp" | "udp") {
        return Err(format!(
            "{e:?}: protocol {proto:?} is not built in (tcp or udp)"
        ));
    }
    let addr = addr.split(['?', '#']).next().unwrap_or("");
    let (host, port) = addr
        .rsplit_once(':')
        .ok_or_else(|| format!("{e:?}: expected HOST:PORT after {proto}/"))?;
    if host.is_empty() || port.parse::<u16>().is_err() {
        return Err(format!("{e:?}: bad host or port"));
    }
    Ok(())
}

/// How the slave obtains its hysteresis model at start-up when no model file is given.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentificationParams {
    pub n_play: usize,
    pub n_dead_zone: usize,
    /// Length of the identification sawtooth record (s).
    pub record_s: f64,
    pub seed: u64,
}

impl Default for IdentificationParams {
    fn default() -> Self {
        IdentificationParams {
            n_play: 25,
            n_dead_zone: 15,
            record_s: 10.0,
            seed: 1,
        }
    }
}

/// Frequency band of the Llewellyn analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisParams {
    /// Lower end of the band (rad/s).
    pub omega_min_rad_s: f64,
    /// Upper end (rad/s); 0 means the Nyquist frequency of the slave loop, π·rate.
    pub omega_max_rad_s: f64,
    /// Grid points per decade.
    pub points_per_decade: usize,
}

impl Default for AnalysisParams {
    fn default() -> Self {
        AnalysisParams {
            omega_min_rad_s: 1e-3,
            omega_max_rad_s: 0.0,
            points_per_decade: 2000,
        }
    }
}

impl Config {
    /// Parses a TOML configuration. Errors carry the TOML parser's line and key.
    pub fn from_toml(text: &str) -> Result<Config, String> {
        let cfg: Config = toml::from_str(text).map_err(|e| e.to_string().replace('\n', " "))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks values a parser cannot: signs, ranges, consistency.
    pub fn validate(&self) -> Result<(), String> {
        let m = &self.master;
        let s = &self.slave;
        let positive = [
            ("master.device.inertia_kg_m2", m.device.inertia_kg_m2),
            ("master.device.lever_arm_m", m.device.lever_arm_m),
            (
                "master.device.encoder_counts_per_rev",
                m.device.encoder_counts_per_rev,
            ),
            ("master.device.torque_limit_n_m", m.device.torque_limit_n_m),
            ("master.impedance.inertia_kg_m2", m.impedance.inertia_kg_m2),
            ("master.control.rate_hz", m.control.rate_hz),
            (
                "master.control.velocity_filter_hz",
                m.control.velocity_filter_hz,
            ),
            ("slave.nominal.mass_kg", s.nominal.mass_kg),
            (
                "slave.nominal.stiffness_n_per_m",
                s.nominal.stiffness_n_per_m,
            ),
            ("slave.impedance.mass_kg", s.impedance.mass_kg),
            ("slave.control.rate_hz", s.control.rate_hz),
            (
                "slave.control.boundary_layer_m_s",
                s.control.boundary_layer_m_s,
            ),
            (
                "slave.control.perturbation_filter_hz",
                s.control.perturbation_filter_hz,
            ),
            (
                "slave.control.velocity_filter_hz",
                s.control.velocity_filter_hz,
            ),
            (
                "slave.control.acceleration_filter_hz",
                s.control.acceleration_filter_hz,
            ),
            (
                "slave.control.safe_slew_v_per_s",
                s.control.safe_slew_v_per_s,
            ),
            ("teleop.kp_um_per_rad", self.teleop.kp_um_per_rad),
            ("identification.record_s", self.identification.record_s),
            ("analysis.omega_min_rad_s", self.analysis.omega_min_rad_s),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{k} = {v}: must be a positive number"));
            }
        }
        let non_negative = [
            (
                "master.device.damping_n_m_s_per_rad",
                m.device.damping_n_m_s_per_rad,
            ),
            (
                "master.device.stiffness_n_m_per_rad",
                m.device.stiffness_n_m_per_rad,
            ),
            ("master.device.force_noise_n", m.device.force_noise_n),
            (
                "master.impedance.damping_n_m_s_per_rad",
                m.impedance.damping_n_m_s_per_rad,
            ),
            (
                "master.impedance.stiffness_n_m_per_rad",
                m.impedance.stiffness_n_m_per_rad,
            ),
            ("master.control.force_fade_s", m.control.force_fade_s),
            (
                "slave.nominal.damping_n_s_per_m",
                s.nominal.damping_n_s_per_m,
            ),
            (
                "slave.impedance.damping_n_s_per_m",
                s.impedance.damping_n_s_per_m,
            ),
            (
                "slave.impedance.stiffness_n_per_m",
                s.impedance.stiffness_n_per_m,
            ),
            ("slave.control.gamma_n", s.control.gamma_n),
            ("slave.control.lambda_n_s_per_m", s.control.lambda_n_s_per_m),
            (
                "environment.stiffness_n_per_m",
                self.environment.stiffness_n_per_m,
            ),
            (
                "environment.damping_n_s_per_m",
                self.environment.damping_n_s_per_m,
            ),
            ("environment.force_noise_n", self.environment.force_noise_n),
            (
                "operator.stiffness_n_per_m",
                self.operator.stiffness_n_per_m,
            ),
            (
                "operator.damping_n_s_per_m",
                self.operator.damping_n_s_per_m,
            ),
            ("operator.push_um", self.operator.push_um),
            ("operator.hold_s", self.operator.hold_s),
            ("operator.rest_s", self.operator.rest_s),
            (
                "operator.free_amplitude_um",
                self.operator.free_amplitude_um,
            ),
            ("operator.start_delay_s", self.operator.start_delay_s),
            ("teleop.kf", self.teleop.kf),
            ("teleop.t1_s", self.teleop.t1_s),
            ("teleop.t2_s", self.teleop.t2_s),
            ("analysis.omega_max_rad_s", self.analysis.omega_max_rad_s),
        ];
        for (k, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{k} = {v}: must be a non-negative number"));
            }
        }
        for (k, v) in [
            (
                "environment.contact_position_um",
                self.environment.contact_position_um,
            ),
            ("operator.home_um", self.operator.home_um),
            ("teleop.slave_offset_um", self.teleop.slave_offset_um),
        ] {
            if !v.is_finite() {
                return Err(format!("{k} = {v}: must be a finite number"));
            }
        }
        if !(self.operator.move_s.is_finite() && self.operator.move_s > 0.0) {
            return Err(format!(
                "operator.move_s = {}: must be positive",
                self.operator.move_s
            ));
        }
        s.stage.validate().map_err(|e| format!("slave.stage.{e}"))?;
        self.engage.validate().map_err(|e| format!("engage.{e}"))?;
        self.link.validate()?;
        s.driver.validate("slave.driver", 1.0 / s.control.rate_hz)?;
        m.driver
            .validate("master.driver", 1.0 / m.control.rate_hz)?;
        let div = s.control.rate_hz / self.link.exchange_rate_hz;
        if div < 1.0 - 1e-9 || (div - div.round()).abs() > 1e-9 {
            return Err(format!(
                "link.exchange_rate_hz = {} must divide slave.control.rate_hz = {}",
                self.link.exchange_rate_hz, s.control.rate_hz
            ));
        }
        if s.control.rate_hz < m.control.rate_hz {
            return Err(format!(
                "slave.control.rate_hz = {} is below master.control.rate_hz = {}: the slave loop must be the faster one",
                s.control.rate_hz, m.control.rate_hz
            ));
        }
        if self.identification.n_play == 0 || self.identification.n_dead_zone == 0 {
            return Err("identification.n_play and n_dead_zone must be at least 1".into());
        }
        if self.analysis.points_per_decade < 10 {
            return Err("analysis.points_per_decade must be at least 10".into());
        }
        Ok(())
    }

    /// `k_p` in SI (m/rad).
    pub fn kp_m_per_rad(&self) -> f64 {
        self.teleop.kp_um_per_rad * 1e-6
    }

    /// The top of the Llewellyn band: configured, or the slave loop's Nyquist frequency.
    pub fn omega_max_rad_s(&self) -> f64 {
        if self.analysis.omega_max_rad_s > 0.0 {
            self.analysis.omega_max_rad_s
        } else {
            std::f64::consts::PI * self.slave.control.rate_hz
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped, commented configuration is exactly the built-in default.
    #[test]
    fn shipped_config_file_equals_the_defaults() {
        let text = include_str!("../../config/teleop.toml");
        let parsed = Config::from_toml(text).unwrap();
        assert_eq!(parsed, Config::default());
    }

    #[test]
    fn bad_values_are_named() {
        let e = Config::from_toml("[teleop]\nkf = -1\n").unwrap_err();
        assert!(e.contains("teleop.kf"), "{e}");
        let e = Config::from_toml("[slave.control]\nrate_hz = 100\n").unwrap_err();
        assert!(e.contains("slave.control.rate_hz"), "{e}");
        let e = Config::from_toml("[teleop]\nkff = 1\n").unwrap_err();
        assert!(e.contains("kff"), "{e}");
        let e = Config::from_toml("[teleop]\nkf = \"x\"\n").unwrap_err();
        assert!(e.contains("line 2"), "{e}");
        assert!(Config::from_toml("").is_ok());
    }
}
