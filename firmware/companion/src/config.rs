//! `companion.toml`: the platform, the deployed model's inputs, the event and state sources, the
//! flight-controller link, the failsafe and the log. Every section rejects unknown fields; [`load`]
//! validates ranges and names the offending field.

use std::path::{Path, PathBuf};

use evpilot_core::ActionScaling;
use evpilot_core::event_stack::EventStackSpec;
use evpilot_core::failsafe::FailsafeConfig;
use evpilot_core::rc::{ActualRates, Channel, RcMapper, ThrottleMap};
use serde::Deserialize;

use crate::CompanionError;

/// The whole configuration.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompanionConfig {
    /// The airframe: mass, thrust and the policy's rate limits (the action scaling).
    pub platform: PlatformConfig,
    /// What the deployed model reads besides events.
    #[serde(default)]
    pub model: ModelConfig,
    /// Control loop.
    #[serde(default)]
    pub control: ControlConfig,
    /// Event source and stack.
    pub events: EventsConfig,
    /// Vehicle-state source.
    pub state: StateConfig,
    /// Flight-controller link.
    pub fc: FcConfig,
    /// Failsafe thresholds.
    #[serde(default)]
    pub failsafe: FailsafeSection,
    /// Flight log.
    #[serde(default)]
    pub log: LogConfig,
}

/// The airframe (`[platform]`), as in the simulator's `[quad]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlatformConfig {
    /// Take-off mass, kg.
    pub mass_kg: f32,
    /// Sum of the four motors' maximum thrust, N.
    pub thrust_max_total_n: f32,
    /// Body-rate limits of the policy's action, rad/s (paper: [6, 6, 2]).
    pub rate_max_rad_s: [f32; 3],
    /// Gravity, m/s².
    #[serde(default = "gravity")]
    pub gravity_mps2: f32,
}

fn gravity() -> f32 {
    9.81
}

/// Which state values the deployed action decoder reads (`[model]`), as the trainer's
/// `student.state` (the paper's ablation levels).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateInputs {
    /// Command and previous action only.
    None,
    /// + height and attitude.
    NoVelocities,
    /// + height, attitude and angular velocity.
    NoLinearVelocity,
    /// + height, attitude and linear velocity.
    NoAngularVelocity,
    /// + height, attitude, linear and angular velocity.
    #[default]
    Full,
}

impl StateInputs {
    /// Number of state values after command (3) and previous action (4).
    pub fn len(self) -> usize {
        match self {
            Self::None => 0,
            Self::NoVelocities => 10,
            Self::NoLinearVelocity | Self::NoAngularVelocity => 13,
            Self::Full => 16,
        }
    }

    /// Whether no state values are read.
    pub fn is_empty(self) -> bool {
        self.len() == 0
    }
}

/// `[model]`.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// State values of the vector input; must match the blob's vector length.
    #[serde(default)]
    pub state_inputs: StateInputs,
}

/// `[control]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Control rate, Hz (paper: 50).
    pub rate_hz: u16,
    /// Commanded velocity in the world frame (x forward, z up), m/s: direction × target speed.
    pub command_world_mps: [f32; 3],
    /// What paces the loop.
    pub clock: Clock,
    /// Local address for command datagrams (`evpilot_core::wire`): each replaces the commanded
    /// velocity; `command_world_mps` holds until the first.
    pub command_bind: Option<String>,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self { rate_hz: 50, command_world_mps: [8.0, 0.0, 0.0], clock: Clock::Wall, command_bind: None }
    }
}

/// What paces the control loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// The monotonic clock, at `rate_hz` (flight).
    Wall,
    /// The tick records of a UDP event source (a simulator in lockstep, e.g. `evpilot sil --process`).
    Lockstep,
}

/// Where events come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventSourceKind {
    /// Replay of an AEDAT4 recording (`path`), paced in real time.
    Aedat4,
    /// Datagrams of 16-byte events on `bind` (`docs/formats.md`).
    Udp,
    /// A USB event camera (`serial`, or the first found), through `neuromorphic-drivers`; needs a
    /// binary built with `--features live-camera`.
    Live,
}

/// `[events]`: the source and the event stack it fills (the trainer's camera settings).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventsConfig {
    /// The source.
    pub source: EventSourceKind,
    /// `aedat4`: the recording.
    pub path: Option<PathBuf>,
    /// `aedat4`: start again at the end instead of going stale.
    #[serde(default)]
    pub repeat: bool,
    /// `udp`: local address to bind, e.g. `0.0.0.0:7000`.
    pub bind: Option<String>,
    /// `live`: the camera's serial number (default: the first camera found).
    pub serial: Option<String>,
    /// Sensor width, px.
    pub sensor_width: u16,
    /// Sensor height, px.
    pub sensor_height: u16,
    /// Integer downsampling of event coordinates (paper: 3).
    #[serde(default = "three")]
    pub downsample: u16,
    /// Temporal bins per polarity within one control period.
    pub bins: u16,
}

fn three() -> u16 {
    3
}

/// Where the vehicle state comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateSourceKind {
    /// `ATTITUDE` + `LOCAL_POSITION_NED`, or `ODOMETRY`, from the MAVLink flight controller on the
    /// `[fc]` link.
    Mavlink,
    /// 60-byte state datagrams from an external positioning system on `bind` (`docs/formats.md`).
    Udp,
}

/// `[state]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateConfig {
    /// The source.
    pub source: StateSourceKind,
    /// `udp`: local address to bind.
    pub bind: Option<String>,
}

/// The wire to the flight controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransportKind {
    /// A serial port (UART, USB CDC, a PTY) at `port`, `baud`.
    Serial,
    /// UDP from `bind` to `remote` (e.g. MAVLink to a SITL or a router).
    Udp,
}

fn baud() -> u32 {
    115_200
}

/// Protocol to the flight controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProtocolConfig {
    /// MSP `SET_RAW_RC` to Betaflight.
    Msp,
    /// MAVLink 2 `SET_ATTITUDE_TARGET` to PX4/ArduPilot.
    Mavlink,
}

/// `[fc]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FcConfig {
    /// The protocol.
    pub protocol: ProtocolConfig,
    /// The wire.
    pub transport: TransportKind,
    /// `serial`: device path, e.g. `/dev/ttyTHS1`.
    pub port: Option<String>,
    /// `serial`: baud rate.
    #[serde(default = "baud")]
    pub baud: u32,
    /// `udp`: local address to bind.
    pub bind: Option<String>,
    /// `udp`: the flight controller's address.
    pub remote: Option<String>,
    /// No reply from the flight controller for this long is a lost link, ms (MSP: the `SET_RAW_RC`
    /// acknowledgements; MAVLink: any frame of its, heartbeats and state streams).
    #[serde(default = "link_timeout")]
    pub link_timeout_ms: u32,
    /// MSP: protocol version, 1 or 2.
    #[serde(default = "one")]
    pub msp_version: u8,
    /// MSP: raw channel order, e.g. `["roll", "pitch", "throttle", "yaw", "arm", "angle", "unused", "unused"]`.
    #[serde(default = "aetr")]
    pub channel_order: [ChannelName; 8],
    /// MSP: Betaflight ACTUAL rates center sensitivity, °/s per axis (set equal to `rates_max_deg_s`
    /// with expo 0 for a linear stick → rate map).
    #[serde(default = "rates_max")]
    pub rates_center_deg_s: [f32; 3],
    /// MSP: ACTUAL rates max rate, °/s.
    #[serde(default = "rates_max")]
    pub rates_max_deg_s: [f32; 3],
    /// MSP: ACTUAL rates expo.
    #[serde(default)]
    pub rates_expo: [f32; 3],
    /// MSP: throttle at zero thrust, µs.
    #[serde(default = "min_us")]
    pub throttle_min_us: u16,
    /// MSP: throttle at full thrust, µs.
    #[serde(default = "max_us")]
    pub throttle_max_us: u16,
    /// MSP: thrust curvature (0 linear in throttle, 1 quadratic).
    #[serde(default)]
    pub throttle_quadratic: f32,
    /// MAVLink: our system id.
    #[serde(default = "one")]
    pub system_id: u8,
    /// MAVLink: our component id (191 = onboard computer).
    #[serde(default = "onboard")]
    pub component_id: u8,
    /// MAVLink: the flight controller's system id.
    #[serde(default = "one")]
    pub target_system: u8,
    /// MAVLink: the flight controller's component id.
    #[serde(default = "one")]
    pub target_component: u8,
}

fn link_timeout() -> u32 {
    500
}
fn one() -> u8 {
    1
}
fn onboard() -> u8 {
    191
}
fn rates_max() -> [f32; 3] {
    [670.0; 3]
}
fn min_us() -> u16 {
    1050
}
fn max_us() -> u16 {
    2000
}
fn aetr() -> [ChannelName; 8] {
    use ChannelName::*;
    [Roll, Pitch, Throttle, Yaw, Arm, Angle, Unused, Unused]
}

/// A channel's function in `channel_order`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChannelName {
    /// Roll stick.
    Roll,
    /// Pitch stick.
    Pitch,
    /// Throttle.
    Throttle,
    /// Yaw stick.
    Yaw,
    /// Arm switch.
    Arm,
    /// Angle-mode switch.
    Angle,
    /// Held low.
    Unused,
}

impl From<ChannelName> for Channel {
    fn from(c: ChannelName) -> Self {
        match c {
            ChannelName::Roll => Channel::Roll,
            ChannelName::Pitch => Channel::Pitch,
            ChannelName::Throttle => Channel::Throttle,
            ChannelName::Yaw => Channel::Yaw,
            ChannelName::Arm => Channel::Arm,
            ChannelName::Angle => Channel::Angle,
            ChannelName::Unused => Channel::Unused,
        }
    }
}

/// `[failsafe]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailsafeSection {
    /// Event input older than this is a fault, ms (default 3 control periods).
    pub stale_events_ms: u32,
    /// State input older than this is a fault, ms.
    pub stale_state_ms: u32,
    /// Fault-free time before the policy flies again, ms.
    pub recover_ms: u32,
    /// Time level at hover thrust before descending, ms.
    pub level_hold_ms: u32,
    /// Time descending before disarming, ms.
    pub descend_ms: u32,
    /// Descent thrust as a fraction of hover thrust.
    pub descend_fraction: f32,
}

impl Default for FailsafeSection {
    fn default() -> Self {
        let d = FailsafeConfig::default();
        Self {
            stale_events_ms: d.stale_events_ms,
            stale_state_ms: d.stale_state_ms,
            recover_ms: d.recover_ms,
            level_hold_ms: d.level_hold_ms,
            descend_ms: d.descend_ms,
            descend_fraction: 0.9,
        }
    }
}

/// `[log]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Flight-log path; `{time}` is replaced by the start time (Unix seconds).
    pub path: PathBuf,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self { path: PathBuf::from("flight-{time}.evlog") }
    }
}

fn bad(field: &str, allowed: &str) -> CompanionError {
    CompanionError::Config { field: field.to_string(), allowed: allowed.to_string() }
}

impl CompanionConfig {
    /// Parses and validates TOML text.
    pub fn from_toml_str(text: &str) -> Result<Self, CompanionError> {
        let cfg: Self = toml::from_str(text).map_err(|e| CompanionError::Toml(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<(), CompanionError> {
        let p = &self.platform;
        let positive = |x: f32| x.is_finite() && x > 0.0;
        if !positive(p.mass_kg) {
            return Err(bad("platform.mass_kg", "> 0"));
        }
        if !(p.thrust_max_total_n.is_finite() && p.thrust_max_total_n > p.mass_kg * p.gravity_mps2) {
            return Err(bad("platform.thrust_max_total_n", "> mass_kg · gravity_mps2 (it must hover)"));
        }
        if !positive(p.gravity_mps2) {
            return Err(bad("platform.gravity_mps2", "> 0"));
        }
        if !p.rate_max_rad_s.iter().all(|&r| positive(r)) {
            return Err(bad("platform.rate_max_rad_s", "> 0 on every axis"));
        }
        if !(1..=1000).contains(&self.control.rate_hz) {
            return Err(bad("control.rate_hz", "1..=1000"));
        }
        if !self.control.command_world_mps.iter().all(|x| x.is_finite()) {
            return Err(bad("control.command_world_mps", "finite values"));
        }
        self.event_spec().validate().map_err(|e| bad("events", &format!("a valid event stack ({e:?})")))?;
        if self.events.bins == 0 {
            return Err(bad("events.bins", ">= 1"));
        }
        let f = &self.fc;
        if !matches!(f.msp_version, 1 | 2) {
            return Err(bad("fc.msp_version", "1 or 2"));
        }
        if f.link_timeout_ms == 0 {
            return Err(bad("fc.link_timeout_ms", ">= 1"));
        }
        if !(f.throttle_min_us >= 1000 && f.throttle_min_us < f.throttle_max_us && f.throttle_max_us <= 2000) {
            return Err(bad("fc.throttle_min_us/throttle_max_us", "1000 <= min < max <= 2000"));
        }
        if !(0.0..=1.0).contains(&f.throttle_quadratic) {
            return Err(bad("fc.throttle_quadratic", "0..=1"));
        }
        for axis in 0..3 {
            let (c, m, e) = (f.rates_center_deg_s[axis], f.rates_max_deg_s[axis], f.rates_expo[axis]);
            if !(positive(c) && positive(m) && c <= m) {
                return Err(bad("fc.rates_center_deg_s/rates_max_deg_s", "0 < center <= max"));
            }
            if !(0.0..=1.0).contains(&e) {
                return Err(bad("fc.rates_expo", "0..=1"));
            }
        }
        if self.state.source == StateSourceKind::Mavlink && self.fc.protocol != ProtocolConfig::Mavlink {
            return Err(bad("state.source", "\"udp\" when fc.protocol is \"msp\" (Betaflight sends no MAVLink state)"));
        }
        let e = &self.events;
        if self.control.clock == Clock::Lockstep && e.source != EventSourceKind::Udp {
            return Err(bad("control.clock", "\"wall\" unless events.source is \"udp\" (ticks come with the events)"));
        }
        match e.source {
            EventSourceKind::Aedat4 if e.path.is_none() => return Err(bad("events.path", "a recording's path")),
            EventSourceKind::Udp if e.bind.is_none() => return Err(bad("events.bind", "an address to bind")),
            _ => {}
        }
        if self.state.source == StateSourceKind::Udp && self.state.bind.is_none() {
            return Err(bad("state.bind", "an address to bind"));
        }
        match f.transport {
            TransportKind::Serial if f.port.is_none() => return Err(bad("fc.port", "a serial device path")),
            TransportKind::Udp if f.bind.is_none() || f.remote.is_none() => {
                return Err(bad("fc.bind/fc.remote", "local and remote addresses"));
            }
            _ => {}
        }
        let s = &self.failsafe;
        if s.stale_events_ms == 0 || s.stale_state_ms == 0 {
            return Err(bad("failsafe.stale_events_ms/stale_state_ms", ">= 1"));
        }
        if !(0.0..=1.0).contains(&s.descend_fraction) {
            return Err(bad("failsafe.descend_fraction", "0..=1"));
        }
        Ok(())
    }

    /// The action scaling of the platform (the trainer's definition, from `evpilot-core`).
    pub fn scaling(&self) -> ActionScaling {
        let p = &self.platform;
        ActionScaling::for_platform(p.mass_kg, p.thrust_max_total_n, p.rate_max_rad_s)
    }

    /// Control period, µs.
    pub fn period_us(&self) -> u32 {
        (1_000_000 / u32::from(self.control.rate_hz)).max(1)
    }

    /// The event stack the policy reads: one control period per stack.
    pub fn event_spec(&self) -> EventStackSpec {
        let e = &self.events;
        EventStackSpec {
            sensor_width: e.sensor_width,
            sensor_height: e.sensor_height,
            downsample: e.downsample,
            bins: e.bins,
            window_us: self.period_us(),
        }
    }

    /// The failsafe thresholds.
    pub fn failsafe(&self) -> FailsafeConfig {
        let s = &self.failsafe;
        FailsafeConfig {
            stale_events_ms: s.stale_events_ms,
            stale_state_ms: s.stale_state_ms,
            recover_ms: s.recover_ms,
            level_hold_ms: s.level_hold_ms,
            descend_ms: s.descend_ms,
        }
    }

    /// Hover thrust, m/s² (mass-normalised: gravity).
    pub fn hover_thrust_mps2(&self) -> f32 {
        self.platform.gravity_mps2
    }

    /// The MSP channel mapper.
    pub fn rc_mapper(&self) -> RcMapper {
        let f = &self.fc;
        let rates =
            ActualRates { center_deg_s: f.rates_center_deg_s, max_deg_s: f.rates_max_deg_s, expo: f.rates_expo };
        let throttle = ThrottleMap {
            mass_kg: self.platform.mass_kg,
            thrust_max_total_n: self.platform.thrust_max_total_n,
            quadratic: f.throttle_quadratic,
            min_us: f.throttle_min_us,
            max_us: f.throttle_max_us,
        };
        let mut m = RcMapper::aetr(rates, throttle);
        m.order = f.channel_order.map(Channel::from);
        m
    }
}

/// Reads and validates `path`.
pub fn load(path: &Path) -> Result<CompanionConfig, CompanionError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CompanionError::Io { what: format!("reading {}", path.display()), source: e })?;
    CompanionConfig::from_toml_str(&text)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A complete configuration for the tests of this crate.
    pub(crate) const EXAMPLE: &str = r#"
[platform]
mass_kg = 0.752
thrust_max_total_n = 34.0
rate_max_rad_s = [6.0, 6.0, 2.0]

[events]
source = "aedat4"
path = "flight.aedat4"
sensor_width = 48
sensor_height = 36
bins = 2

[state]
source = "udp"
bind = "127.0.0.1:0"

[fc]
protocol = "msp"
transport = "serial"
port = "/dev/null"
"#;

    #[test]
    fn the_example_parses_with_the_papers_defaults() {
        let cfg = CompanionConfig::from_toml_str(EXAMPLE).unwrap();
        assert_eq!(cfg.control.rate_hz, 50);
        assert_eq!(cfg.period_us(), 20_000);
        let spec = cfg.event_spec();
        assert_eq!((spec.width(), spec.height(), spec.channels()), (16, 12, 4));
        assert_eq!(cfg.rc_mapper().order[4], Channel::Arm);
        assert_eq!(cfg.model.state_inputs.len(), 16);
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            ("mass_kg = 0.752", "mass_kg = -1.0", "platform.mass_kg"),
            ("thrust_max_total_n = 34.0", "thrust_max_total_n = 5.0", "platform.thrust_max_total_n"),
            ("bins = 2", "bins = 0", "events"),
            ("protocol = \"msp\"", "protocol = \"msp\"\nmsp_version = 3", "fc.msp_version"),
            ("source = \"udp\"\nbind = \"127.0.0.1:0\"", "source = \"mavlink\"", "state.source"),
        ];
        for (from, to, field) in cases {
            let err = CompanionConfig::from_toml_str(&EXAMPLE.replace(from, to)).unwrap_err().to_string();
            assert!(err.contains(field), "{to}: {err}");
        }
        let err = CompanionConfig::from_toml_str(&format!("{EXAMPLE}\n[log]\npaht = \"x\"\n")).unwrap_err();
        assert!(err.to_string().contains("paht"), "{err}");
    }
}
