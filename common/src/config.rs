//! The one configuration of the system, composed of the parts' own parameter sections: each
//! part (plant, controller, engage, driver, stability, identification) owns its parameter
//! struct and its `validate`; this module only places them in the file's sections, checks what
//! spans sections, and hands each part the parameters it uses. Loaded from TOML
//! (`config/teleop.toml` is the documented default, and a test checks that it equals
//! `Config::default()`); every table and key is optional and falls back to the default.
//! Unknown keys are errors, so a typo is caught.
//!
//! Units: SI (m, kg, N, s, rad) unless a key's suffix says otherwise (`_um`, `_hz`, `_v`).

use serde::{Deserialize, Serialize};

use crate::calibration::CalibrationParams;
use crate::checks::{self, in_section};
use crate::controller::{
    MasterControlParams, MasterImpedance, MasterModel, SlaveControlParams, SlaveImpedance,
    SlaveNominal,
};
use crate::driver::{DriverParams, SimMasterParams, SimSlaveParams};
use crate::engage::EngageParams;
use crate::plant::{
    EnvironmentParams, MasterDeviceParams, OperatorParams, PiezoStageParams, Scenario,
    StiffContactParams,
};
use crate::side::{MasterSideParams, SlaveSideParams};
use crate::stability::{
    self, AdaptiveDamping, AnalysisParams, DampingTable, StabilizerKind, StabilizerParams, TwoPort,
};
use crate::stage_identification::IdentificationParams;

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
    pub calibration: CalibrationParams,
    pub analysis: AnalysisParams,
    pub stiff_contact: StiffContactParams,
    pub stabilizer: StabilizerParams,
}

/// Master side: the (simulated) device of eq (1), the controller's nominal model of it, its
/// desired impedance (24), its loop and its hardware driver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterConfig {
    pub device: MasterDeviceParams,
    pub nominal: MasterModel,
    pub impedance: MasterImpedance,
    pub control: MasterControlParams,
    pub driver: DriverParams,
}

impl Default for MasterConfig {
    fn default() -> Self {
        MasterConfig {
            device: MasterDeviceParams::default(),
            nominal: MasterModel::default(),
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

/// Slave side: the (simulated) stage, the controller's nominal model, desired impedance,
/// gains and hardware driver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveConfig {
    pub stage: PiezoStageParams,
    pub nominal: SlaveNominal,
    pub impedance: SlaveImpedance,
    pub control: SlaveControlParams,
    pub driver: DriverParams,
}

/// Scaling and delays of eqs (22)–(23).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TeleopParams {
    /// Position scale `k_p`: 180° of master rotation = 100 µm, i.e. 100/π µm/rad.
    pub kp_um_per_rad: f64,
    /// Force scale `k_f` (N at the master per N at the slave).
    pub kf: f64,
    /// Master → slave delay `T1` (s), 0 … 60 as `--delay`.
    pub t1_s: f64,
    /// Slave → master delay `T2` (s), 0 … 60.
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

impl TeleopParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[("kp_um_per_rad", self.kp_um_per_rad)])?;
        checks::non_negative(&[("kf", self.kf)])?;
        checks::delays(&[("t1_s", self.t1_s), ("t2_s", self.t2_s)])?;
        checks::finite(&[("slave_offset_um", self.slave_offset_um)])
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
    /// Zenoh routers (`teleop router`, `zenohd`) to go through: when given, a node runs in
    /// Zenoh client mode, connects to these only and listens on nothing (its `*_listen` and
    /// `*_connect` lists are not used). Many pairs can share a router; each is kept apart by
    /// its key space (`<namespace>/<pair>/…`).
    pub router: Vec<String>,
    /// State messages per second in each direction (the slave's 10 kHz loop publishes every
    /// `slave.control.rate_hz / exchange_rate_hz` ticks).
    pub exchange_rate_hz: f64,
    /// Zenoh link handshake timeouts (ms); 0: from the design delay ([`Config::link`]). A lost
    /// handshake message costs one timeout before the next attempt, so it should not be longer
    /// than the few round trips the handshake needs.
    pub open_timeout_ms: u64,
    /// Control-loop timing: the thread's timer slack (ns), how long before each deadline the loop
    /// stops sleeping and spins (µs), and the SCHED_FIFO priority to ask for (0: do not).
    pub timer_slack_ns: u64,
    pub master_spin_us: u64,
    pub slave_spin_us: u64,
    pub rt_priority: i32,
    /// Lock the node's memory (`mlockall(MCL_CURRENT | MCL_FUTURE)`) before its loop starts, so
    /// no page of it is ever paged out and faulted back in mid-tick; needs root or
    /// `CAP_IPC_LOCK` (or a large enough `ulimit -l`). A refusal is reported, not an error.
    pub lock_memory: bool,
    /// The publisher thread spins this long either side of the next message's due time
    /// (µs; 0: it parks and the loop wakes it), so the hand-off adds no thread wake-up.
    pub publisher_spin_us: u64,
    /// A node started with `--shared-host` (the loopback demo's, tests on one machine) caps
    /// its loop's and its publisher's spin at this (µs): the pair's processes share the cores.
    pub shared_host_spin_cap_us: u64,
    pub security: SecurityParams,
}

/// The secure link: QUIC (TLS 1.3) with mutual authentication, and access control from the
/// certificates (`teleop certs`; `teleop_link::security`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SecurityParams {
    /// The pair's folder from `teleop certs` (`ca.pem`, `ROLE-cert.pem`, `ROLE-key.pem`);
    /// empty: the link is plain TCP/UDP. With it, endpoints are quic/HOST:PORT.
    pub dir: String,
    /// Check that the certificate a node connects to names the host it dialled (the
    /// certificates must then carry that name: `teleop certs --host`).
    pub verify_name: bool,
    /// Zenoh access control from the certificates' common names, deny by default.
    pub access_control: bool,
}

impl Default for SecurityParams {
    fn default() -> Self {
        SecurityParams {
            dir: String::new(),
            verify_name: false,
            access_control: true,
        }
    }
}

impl SecurityParams {
    pub fn enabled(&self) -> bool {
        !self.dir.is_empty()
    }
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
            router: vec![],
            exchange_rate_hz: 1000.0,
            open_timeout_ms: 0,
            timer_slack_ns: 1,
            master_spin_us: 60,
            slave_spin_us: 60,
            rt_priority: 0,
            lock_memory: false,
            publisher_spin_us: 50,
            shared_host_spin_cap_us: 20,
            security: SecurityParams::default(),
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
                    "{k} = {v:?}: use letters, digits, '-', '_' or '.' (it becomes a key expression chunk)"
                ));
            }
        }
        if !(self.exchange_rate_hz.is_finite() && self.exchange_rate_hz > 0.0) {
            return Err(format!(
                "exchange_rate_hz = {}: must be positive",
                self.exchange_rate_hz
            ));
        }
        for (k, list) in [
            ("master_listen", &self.master_listen),
            ("master_connect", &self.master_connect),
            ("slave_listen", &self.slave_listen),
            ("slave_connect", &self.slave_connect),
            ("router", &self.router),
        ] {
            for e in list {
                check_endpoint(e).map_err(|m| format!("{k}: {m}"))?;
            }
        }
        for (k, v) in [
            ("master_spin_us", self.master_spin_us),
            ("slave_spin_us", self.slave_spin_us),
            ("publisher_spin_us", self.publisher_spin_us),
            ("shared_host_spin_cap_us", self.shared_host_spin_cap_us),
        ] {
            if v > 10_000 {
                return Err(format!("{k} = {v}: at most 10000"));
            }
        }
        if !(0..=99).contains(&self.rt_priority) {
            return Err(format!("rt_priority = {}: 0 (off) … 99", self.rt_priority));
        }
        Ok(())
    }

    /// `--shared-host`: every spin at most `shared_host_spin_cap_us`.
    pub fn cap_spins_for_a_shared_host(&mut self) {
        let cap = self.shared_host_spin_cap_us;
        for spin in [
            &mut self.master_spin_us,
            &mut self.slave_spin_us,
            &mut self.publisher_spin_us,
        ] {
            *spin = (*spin).min(cap);
        }
    }

    /// `<namespace>/<pair>/<leaf>`.
    pub fn key(&self, leaf: &str) -> String {
        format!("{}/{}/{}", self.namespace, self.pair, leaf)
    }
}

/// A Zenoh endpoint `proto/host:port` with a protocol this build carries.
pub fn check_endpoint(e: &str) -> Result<(), String> {
    let (proto, addr) = e.split_once('/').ok_or_else(|| {
        format!(
            "{e:?} is not an endpoint (expected tcp/HOST:PORT, udp/HOST:PORT or quic/HOST:PORT)"
        )
    })?;
    if proto == "tls" {
        return Err(format!(
            "{e:?}: the secure link is QUIC (TLS 1.3 inside): use quic/HOST:PORT with --secure (zenoh 1.10's tls link is unsound under concurrent traffic, eclipse-zenoh/zenoh#2557)"
        ));
    }
    if !matches!(proto, "tcp" | "udp" | "quic") {
        return Err(format!(
            "{e:?}: protocol {proto:?} is not built in (tcp, udp or quic)"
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

impl Config {
    /// The configuration as TOML (every section, defaults included): what a recording attaches
    /// so the run can be repeated with `--config`.
    pub fn to_toml(&self) -> Result<String, String> {
        toml::to_string(self).map_err(|e| e.to_string())
    }

    /// Parses a TOML configuration. Errors carry the TOML parser's line and key.
    pub fn from_toml(text: &str) -> Result<Config, String> {
        let cfg: Config = toml::from_str(text).map_err(|e| e.to_string().replace('\n', " "))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks each section through its part's own `validate`, then what spans sections.
    pub fn validate(&self) -> Result<(), String> {
        let (m, s) = (&self.master, &self.slave);
        in_section("master.device", m.device.validate())?;
        in_section("master.nominal", m.nominal.validate())?;
        in_section("master.impedance", m.impedance.validate())?;
        in_section("master.control", m.control.validate())?;
        in_section("slave.stage", s.stage.validate())?;
        in_section("slave.nominal", s.nominal.validate())?;
        in_section("slave.impedance", s.impedance.validate())?;
        in_section("slave.control", s.control.validate())?;
        // Here, not in the slave's section: the same bound as the master's loop.
        in_section(
            "slave.control",
            checks::control_rate("rate_hz", s.control.rate_hz),
        )?;
        in_section("environment", self.environment.validate())?;
        in_section("operator", self.operator.validate())?;
        in_section("teleop", self.teleop.validate())?;
        in_section("engage", self.engage.validate())?;
        in_section("link", self.link.validate())?;
        in_section("identification", self.identification.validate())?;
        in_section("calibration", self.calibration.validate())?;
        in_section("analysis", self.analysis.validate())?;
        in_section("stiff_contact", self.stiff_contact.validate())?;
        in_section("stabilizer", self.stabilizer.validate())?;
        in_section("slave.driver", s.driver.validate(1.0 / s.control.rate_hz))?;
        in_section("master.driver", m.driver.validate(1.0 / m.control.rate_hz))?;
        let div = s.control.rate_hz / self.link.exchange_rate_hz;
        if div < 1.0 - 1e-9 || (div - div.round()).abs() > 1e-9 {
            return Err(format!(
                "link.exchange_rate_hz = {} must divide slave.control.rate_hz = {}",
                self.link.exchange_rate_hz, s.control.rate_hz
            ));
        }
        // Each side's stream is live while its newest message is younger than the timeout.
        if 1.0 / self.link.exchange_rate_hz >= self.engage.stale_timeout_s {
            return Err(format!(
                "link.exchange_rate_hz = {}: a message every {} s, not within engage.stale_timeout_s = {} s: the link would count as stale between two messages",
                crate::checks::shown(self.link.exchange_rate_hz),
                crate::checks::shown(1.0 / self.link.exchange_rate_hz),
                crate::checks::shown(self.engage.stale_timeout_s)
            ));
        }
        if s.control.rate_hz < m.control.rate_hz {
            return Err(format!(
                "slave.control.rate_hz = {} is below master.control.rate_hz = {}: the slave loop must be the faster one",
                s.control.rate_hz, m.control.rate_hz
            ));
        }
        Ok(())
    }

    /// `k_p` in SI (m/rad).
    /// The configuration the simulated plants of `scenario` run with: `stiff-contact` replaces
    /// the wall's stiffness, the hand's impedance and the hold by `[stiff_contact]`'s; the controllers'
    /// parameters are the same for every scenario.
    pub fn for_scenario(&self, scenario: Scenario) -> Config {
        let mut cfg = self.clone();
        if scenario == Scenario::StiffContact {
            let s = &self.stiff_contact;
            cfg.environment.stiffness_n_per_m = s.environment_stiffness_n_per_m;
            cfg.operator.stiffness_n_per_m = s.operator_stiffness_n_per_m;
            cfg.operator.damping_n_s_per_m = s.operator_damping_n_s_per_m;
            cfg.operator.hold_s = s.hold_s;
        }
        cfg
    }

    pub fn kp_m_per_rad(&self) -> f64 {
        self.teleop.kp_um_per_rad * 1e-6
    }

    /// The band of the Llewellyn analysis (rad/s): up to the slave loop's Nyquist frequency
    /// unless configured.
    pub fn analysis_band(&self) -> (f64, f64) {
        self.analysis.band(self.slave.control.rate_hz)
    }

    /// The delayed two-port of the configured desired impedances, scaling and delays.
    /// The link's parameters with the handshake timeout resolved: with `open_timeout_ms = 0`,
    /// 1 s plus six design round trips (T1 + T2), enough for the TLS and Zenoh handshakes
    /// through the delay; at 20 % loss a handshake fails more often than not, and each failure
    /// waits this long before the next attempt.
    pub fn link(&self) -> LinkParams {
        let mut p = self.link.clone();
        if p.open_timeout_ms == 0 {
            let rtt_s = self.teleop.t1_s + self.teleop.t2_s;
            p.open_timeout_ms = (1000.0 + 6000.0 * rtt_s).round() as u64;
        }
        p
    }

    pub fn two_port(&self) -> TwoPort {
        let (mi, si) = (&self.master.impedance, &self.slave.impedance);
        TwoPort {
            jm: mi.inertia_kg_m2,
            bm: mi.damping_n_m_s_per_rad,
            km: mi.stiffness_n_m_per_rad,
            lm: self.master.nominal.lever_arm_m,
            ms: si.mass_kg,
            bs: si.damping_n_s_per_m,
            ks: si.stiffness_n_per_m,
            kp: self.kp_m_per_rad(),
            kf: self.teleop.kf,
            t1: self.teleop.t1_s,
            t2: self.teleop.t2_s,
        }
    }

    /// The master controller's model of its device: `[master.nominal]` (not the simulated
    /// device, `[master.device]`, which is off it by documented amounts; `teleop calibrate
    /// --role master` identifies it on a rig).
    pub fn master_model(&self) -> MasterModel {
        self.master.nominal
    }

    /// `[master.nominal]` set to the simulated device's own figures: the controller that knows
    /// its device exactly (the reference of `force_rendering_error_n`).
    pub fn with_exact_master_model(&self) -> Config {
        let mut cfg = self.clone();
        let d = &self.master.device;
        cfg.master.nominal = MasterModel {
            inertia_kg_m2: d.inertia_kg_m2,
            damping_n_m_s_per_rad: d.damping_n_m_s_per_rad,
            stiffness_n_m_per_rad: d.stiffness_n_m_per_rad,
            lever_arm_m: d.lever_arm_m,
        };
        cfg
    }

    /// The parameters both nodes of a pair must share, in `pair::SHARED_PARAM_NAMES` order.
    pub fn shared_params(&self) -> crate::pair::SharedParams {
        crate::pair::SharedParams {
            values: [
                self.teleop.kf,
                self.teleop.kp_um_per_rad,
                self.teleop.slave_offset_um,
                self.master.nominal.lever_arm_m,
                self.master.impedance.inertia_kg_m2,
                self.master.impedance.stiffness_n_m_per_rad,
                self.stabilizer.tdpa.window_s,
            ],
        }
    }

    pub fn master_side(&self) -> MasterSideParams {
        let mut impedance = self.master.impedance.clone();
        if self.stabilizer.kind == StabilizerKind::Tdpa {
            // Under tdpa the master renders the low fixed damping; its passivity controller
            // adds what the channel's energy books require.
            impedance.damping_n_m_s_per_rad = self.stabilizer.tdpa.damping_n_m_s_per_rad;
        }
        let adaptive = self.adaptive_damping();
        MasterSideParams {
            model: self.master_model(),
            impedance,
            kf: self.teleop.kf,
            velocity_filter_hz: self.master.control.velocity_filter_hz,
            force_fade_s: self.master.control.force_fade_s,
            delay_limit_s: self.delay_limit_s(adaptive.as_ref()),
            adaptive,
            stabilizer: self.stabilizer.kind,
            tdpa: self.stabilizer.tdpa.clone(),
            max_slave_force_n: self.engage.max_slave_force_n,
            torque_limit_n_m: self.master.device.torque_limit_n_m,
            shared: self.shared_params(),
        }
    }

    /// The largest round trip the master's stabiliser is proven for, where the delay guard
    /// fades force feedback out: the fixed design's Llewellyn limit, the adaptive table's end;
    /// `None` (no limit) for `tdpa`, whose passivity holds at any delay, and with
    /// `[stabilizer] delay_guard = false`.
    pub fn delay_limit_s(&self, adaptive: Option<&AdaptiveDamping>) -> Option<f64> {
        if !self.stabilizer.delay_guard || self.stabilizer.kind == StabilizerKind::Tdpa {
            return None;
        }
        match adaptive {
            Some(a) => Some(a.rtt_max_s()),
            None => {
                let (lo, hi) = self.analysis_band();
                stability::analyze(&self.two_port(), lo, hi, self.analysis.points_per_decade)
                    .max_total_delay_s
            }
        }
    }

    /// The `adaptive` stabiliser with its table designed (Llewellyn's smallest `b̄m` for every
    /// round trip of the grid, on the analysis band), when `[stabilizer] kind` asks for it.
    pub fn adaptive_damping(&self) -> Option<AdaptiveDamping> {
        let s = &self.stabilizer;
        (s.kind == StabilizerKind::Adaptive).then(|| {
            let table = DampingTable::new(
                &self.two_port(),
                self.analysis_band(),
                self.analysis.points_per_decade,
                s.rtt_max_s,
                s.rtt_step_s,
            );
            AdaptiveDamping::new(s, table, self.master.impedance.damping_n_m_s_per_rad)
        })
    }

    pub fn slave_side(&self) -> SlaveSideParams {
        SlaveSideParams {
            nominal: self.slave.nominal.clone(),
            impedance: self.slave.impedance.clone(),
            control: self.slave.control.clone(),
            engage: self.engage.clone(),
            kp_um_per_rad: self.teleop.kp_um_per_rad,
            slave_offset_um: self.teleop.slave_offset_um,
            kf: self.teleop.kf,
            master_impedance: self.master.impedance.clone(),
            master_lever_arm_m: self.master.nominal.lever_arm_m,
            tdpa: self.stabilizer.tdpa.clone(),
            shared: self.shared_params(),
        }
    }

    /// The simulated master hardware (device, operator, task).
    pub fn sim_master(&self) -> SimMasterParams {
        SimMasterParams {
            device: self.master.device.clone(),
            operator: self.operator.clone(),
            contact_position_um: self.environment.contact_position_um,
            kp_um_per_rad: self.teleop.kp_um_per_rad,
            slave_offset_um: self.teleop.slave_offset_um,
        }
    }

    /// The simulated slave hardware (stage, environment).
    pub fn sim_slave(&self) -> SimSlaveParams {
        SimSlaveParams {
            stage: self.slave.stage.clone(),
            environment: self.environment.clone(),
        }
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn a_shared_host_caps_every_spin_and_only_lowers() {
        let mut l = LinkParams::default();
        l.cap_spins_for_a_shared_host();
        let cap = l.shared_host_spin_cap_us;
        assert_eq!(
            (l.master_spin_us, l.slave_spin_us, l.publisher_spin_us),
            (cap, cap, cap)
        );
        let mut low = LinkParams {
            slave_spin_us: 5,
            ..LinkParams::default()
        };
        low.cap_spins_for_a_shared_host();
        assert_eq!(low.slave_spin_us, 5);
    }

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
        // 1e-300 Hz and a 1e-300 s sub-step ran without end.
        let e = Config::from_toml("[master.control]\nrate_hz = 1e-300\n").unwrap_err();
        assert!(
            e.contains("master.control.rate_hz = 1e-300: must be within"),
            "{e}"
        );
        let e = Config::from_toml("[slave.control]\nrate_hz = 1e9\n").unwrap_err();
        assert!(
            e.contains("slave.control.rate_hz = 1e9: must be within"),
            "{e}"
        );
        // 1e-300 Hz divided the slave's rate (1e304 ticks) and was never sent.
        let e = Config::from_toml("[link]\nexchange_rate_hz = 1e-300\n").unwrap_err();
        assert!(
            e.contains("link.exchange_rate_hz = 1e-300") && e.contains("stale"),
            "{e}"
        );
        let e = Config::from_toml("[link]\nexchange_rate_hz = 4\n").unwrap_err();
        assert!(e.contains("engage.stale_timeout_s = 0.25"), "{e}");
        let e = Config::from_toml("[slave.stage]\nsubstep_s = 1e-300\n").unwrap_err();
        assert!(
            e.contains("slave.stage.substep_s = 1e-300: at least"),
            "{e}"
        );
        // Values that passed and failed only once a run or a rig used them.
        for (text, needle) in [
            (
                "[slave.stage]\nvoltage_min_v = -inf",
                "slave.stage.voltage_min_v = -inf",
            ),
            (
                "[slave.stage]\nvoltage_max_v = inf",
                "slave.stage.voltage_max_v = inf",
            ),
            (
                "[slave.stage]\nvoltage_max_v = 1e-300",
                "must span at least 1 V",
            ),
            (
                "[slave.stage]\ndamping_n_s_per_m = 1e300",
                "slave.stage.damping_n_s_per_m",
            ),
            (
                "[slave.stage]\ndamping_n_s_per_m = 1e6",
                "integration diverges",
            ),
            (
                "[slave.stage]\nsensor_noise_um = 1e300",
                "slave.stage.sensor_noise_um",
            ),
            (
                "[slave.stage]\nsensor_noise_um = 1e5",
                "slave.stage.sensor_noise_um",
            ),
            (
                "[slave.stage.preisach]\ntravel_um = 1e300",
                "slave.stage.preisach.travel_um",
            ),
            (
                "[slave.stage.bouc_wen]\ngain_um_per_v = 1e9",
                "slave.stage.bouc_wen.gain_um_per_v",
            ),
            (
                "[identification]\nrecord_s = 1e-300",
                "identification.record_s = 1e-300: at least 0.16 s",
            ),
            (
                "[identification]\nn_play = 9223372036854775807",
                "identification.n_play = 9223372036854775807",
            ),
            (
                "[identification]\nn_dead_zone = 501",
                "identification.n_dead_zone = 501: must be within 1 … 500",
            ),
            (
                "[calibration]\nrequired_gain_high = nan",
                "calibration.required_gain_high = NaN",
            ),
        ] {
            let e = Config::from_toml(text).unwrap_err();
            assert!(e.contains(needle), "{text}: {e}");
        }
        // The delay lines hold what is in flight: 1e6 s exhausted the memory.
        let e = Config::from_toml("[teleop]\nt1_s = 1e6\n").unwrap_err();
        assert!(
            e.contains("teleop.t1_s = 1000000: delays must be within 0 … 60 s"),
            "{e}"
        );
        let e = Config::from_toml("[teleop]\nkff = 1\n").unwrap_err();
        assert!(e.contains("kff"), "{e}");
        let e = Config::from_toml("[teleop]\nkf = \"x\"\n").unwrap_err();
        assert!(e.contains("line 2"), "{e}");
        assert!(Config::from_toml("").is_ok());
        // Found by the config fuzz target: a NaN in the family that is not selected.
        let e = Config::from_toml("[slave.stage.bouc_wen]\nalpha = nan\n").unwrap_err();
        assert!(e.contains("bouc_wen.alpha"), "{e}");
    }
}
