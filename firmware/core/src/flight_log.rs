//! The flight log: one fixed-size little-endian record per control period — input summary, action,
//! command, what was sent, failsafe state and timing — written by the companion on the aircraft and by
//! the SIL harness, read by `evpilot log`. Layout in `docs/formats.md`.
//!
//! A log file is a [`LogHeader`] ([`HEADER_LEN`] bytes) followed by records of [`RECORD_LEN`] bytes.
//! Records are self-contained, so a log cut short by a crash loses at most its last partial record.

use crate::failsafe::{FailsafeState, Fault};

/// File magic.
pub const MAGIC: [u8; 8] = *b"EVPLOG\0\0";
/// Format version this code writes and reads.
pub const VERSION: u32 = 1;
/// Header length, bytes.
pub const HEADER_LEN: usize = 32;
/// Record length, bytes.
pub const RECORD_LEN: usize = 132;
/// Number of RC channel values a record holds.
pub const LOG_RC_CHANNELS: usize = 8;

/// What is wrong with log bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogError {
    /// Fewer bytes than a header or a record.
    Length,
    /// Not an evpilot flight log.
    Magic,
    /// A format version or record length this code does not read.
    Version(u32),
    /// A field holds a value outside its range.
    Field,
}

impl core::fmt::Display for LogError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Length => f.write_str("flight log truncated"),
            Self::Magic => f.write_str("not an evpilot flight log (bad magic)"),
            Self::Version(v) => write!(f, "flight log version {v} is not supported (this build reads {VERSION})"),
            Self::Field => f.write_str("flight log record holds an out-of-range field"),
        }
    }
}

impl core::error::Error for LogError {}

/// The file header: which model flew, at which rate, over which protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LogHeader {
    /// CRC-32 (ISO-HDLC) of the whole weight-blob file that flew, 0 for a float policy.
    pub blob_crc: u32,
    /// Control rate, Hz.
    pub control_hz: u16,
    /// Protocol to the flight controller.
    pub protocol: Protocol,
    /// Unix time the flight started, s (0 when unknown, e.g. in simulation).
    pub start_unix_s: u64,
}

/// Protocol the commands went out in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    /// Nothing was sent (dry run).
    None,
    /// MSP `SET_RAW_RC` to Betaflight.
    Msp,
    /// MAVLink `SET_ATTITUDE_TARGET` to PX4/ArduPilot.
    Mavlink,
}

/// What went out this period.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SetpointKind {
    /// The policy's command.
    Policy,
    /// The failsafe's level attitude.
    Level,
    /// Disarm.
    Disarm,
}

/// Record flag: the period overran its deadline.
pub const FLAG_DEADLINE_MISSED: u8 = 1;
/// Record flag: the flight-controller link was up.
pub const FLAG_LINK_UP: u8 = 2;
/// Record flag: a vehicle state was known.
pub const FLAG_STATE_VALID: u8 = 4;
/// Record flag: the command was written to the link (not a dry run, no write error).
pub const FLAG_SENT: u8 = 8;
/// Record flag: the policy step failed (non-finite input or output); the failsafe's setpoint went out.
pub const FLAG_POLICY_ERROR: u8 = 16;

/// One control period.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogRecord {
    /// Time since the flight started, ms.
    pub t_ms: u32,
    /// Control step index.
    pub step: u32,
    /// Events accumulated into this period's stack.
    pub events: u32,
    /// Events that fell outside the frame or the window.
    pub events_rejected: u32,
    /// Age of the newest event input, ms (`u16::MAX`: never or older).
    pub events_age_ms: u16,
    /// Age of the newest state input, ms (`u16::MAX`: never or older).
    pub state_age_ms: u16,
    /// Failsafe state after this period.
    pub failsafe: FailsafeState,
    /// Fault active this period.
    pub fault: Option<Fault>,
    /// What went out.
    pub setpoint: SetpointKind,
    /// `FLAG_*` bits.
    pub flags: u8,
    /// Position, m, world frame (x forward along the command, z up).
    pub pos_world_m: [f32; 3],
    /// Velocity, m/s, world frame.
    pub vel_world_mps: [f32; 3],
    /// Roll, pitch, yaw of body (FLU) in world, rad.
    pub rpy_rad: [f32; 3],
    /// Commanded velocity, m/s, world frame.
    pub cmd_world_mps: [f32; 3],
    /// The policy's action in [-1, 1]⁴ (NaN when the step failed).
    pub action: [f32; 4],
    /// Collective thrust sent, m/s² (mass-normalised).
    pub thrust_mps2: f32,
    /// Body rates sent, rad/s, FLU (zero for level and disarm).
    pub rate_rad_s: [f32; 3],
    /// RC channel values sent over MSP, µs (zero over MAVLink).
    pub rc_us: [u16; LOG_RC_CHANNELS],
    /// Time of the policy step, µs.
    pub policy_us: u32,
    /// Time of the whole period's work (inputs, policy, failsafe, send, log), µs.
    pub work_us: u32,
    /// How late the period started against its schedule, µs.
    pub late_us: u32,
}

struct Writer<'a> {
    out: &'a mut [u8],
    at: usize,
}

impl Writer<'_> {
    fn bytes(&mut self, b: &[u8]) {
        if let Some(dst) = self.out.get_mut(self.at..self.at + b.len()) {
            dst.copy_from_slice(b);
        }
        self.at += b.len();
    }
    fn f32s(&mut self, v: &[f32]) {
        for x in v {
            self.bytes(&x.to_le_bytes());
        }
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut b = [0u8; N];
        if let Some(src) = self.bytes.get(self.at..self.at + N) {
            b.copy_from_slice(src);
        }
        self.at += N;
        b
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn f32s<const N: usize>(&mut self) -> [f32; N] {
        let mut v = [0f32; N];
        for x in &mut v {
            *x = f32::from_le_bytes(self.take());
        }
        v
    }
}

fn protocol_code(p: Protocol) -> u16 {
    match p {
        Protocol::None => 0,
        Protocol::Msp => 1,
        Protocol::Mavlink => 2,
    }
}

fn state_code(s: FailsafeState) -> u8 {
    match s {
        FailsafeState::Nominal => 0,
        FailsafeState::Level => 1,
        FailsafeState::Descend => 2,
        FailsafeState::Disarmed => 3,
    }
}

fn fault_code(f: Option<Fault>) -> u8 {
    match f {
        None => 0,
        Some(Fault::LinkLost) => 1,
        Some(Fault::NonFinite) => 2,
        Some(Fault::StaleEvents) => 3,
        Some(Fault::StaleState) => 4,
    }
}

fn setpoint_code(s: SetpointKind) -> u8 {
    match s {
        SetpointKind::Policy => 0,
        SetpointKind::Level => 1,
        SetpointKind::Disarm => 2,
    }
}

impl LogHeader {
    /// The header's bytes.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut out = [0u8; HEADER_LEN];
        let mut w = Writer { out: &mut out, at: 0 };
        w.bytes(&MAGIC);
        w.bytes(&VERSION.to_le_bytes());
        w.bytes(&(RECORD_LEN as u32).to_le_bytes());
        w.bytes(&self.blob_crc.to_le_bytes());
        w.bytes(&self.control_hz.to_le_bytes());
        w.bytes(&protocol_code(self.protocol).to_le_bytes());
        w.bytes(&self.start_unix_s.to_le_bytes());
        out
    }

    /// Parses the first [`HEADER_LEN`] bytes of a log.
    pub fn decode(bytes: &[u8]) -> Result<Self, LogError> {
        if bytes.len() < HEADER_LEN {
            return Err(LogError::Length);
        }
        let mut r = Reader { bytes, at: 0 };
        if r.take::<8>() != MAGIC {
            return Err(LogError::Magic);
        }
        let version = r.u32();
        if version != VERSION || r.u32() != RECORD_LEN as u32 {
            return Err(LogError::Version(version));
        }
        let blob_crc = r.u32();
        let control_hz = r.u16();
        let protocol = match r.u16() {
            0 => Protocol::None,
            1 => Protocol::Msp,
            2 => Protocol::Mavlink,
            _ => return Err(LogError::Field),
        };
        Ok(Self { blob_crc, control_hz, protocol, start_unix_s: u64::from_le_bytes(r.take()) })
    }
}

impl LogRecord {
    /// The record's bytes.
    pub fn encode(&self) -> [u8; RECORD_LEN] {
        let mut out = [0u8; RECORD_LEN];
        let mut w = Writer { out: &mut out, at: 0 };
        for v in [self.t_ms, self.step, self.events, self.events_rejected] {
            w.bytes(&v.to_le_bytes());
        }
        w.bytes(&self.events_age_ms.to_le_bytes());
        w.bytes(&self.state_age_ms.to_le_bytes());
        w.bytes(&[state_code(self.failsafe), fault_code(self.fault), setpoint_code(self.setpoint), self.flags]);
        w.f32s(&self.pos_world_m);
        w.f32s(&self.vel_world_mps);
        w.f32s(&self.rpy_rad);
        w.f32s(&self.cmd_world_mps);
        w.f32s(&self.action);
        w.f32s(&[self.thrust_mps2]);
        w.f32s(&self.rate_rad_s);
        for us in self.rc_us {
            w.bytes(&us.to_le_bytes());
        }
        for v in [self.policy_us, self.work_us, self.late_us] {
            w.bytes(&v.to_le_bytes());
        }
        out
    }

    /// Parses one record of [`RECORD_LEN`] bytes.
    pub fn decode(bytes: &[u8]) -> Result<Self, LogError> {
        if bytes.len() < RECORD_LEN {
            return Err(LogError::Length);
        }
        let mut r = Reader { bytes, at: 0 };
        let (t_ms, step, events, events_rejected) = (r.u32(), r.u32(), r.u32(), r.u32());
        let (events_age_ms, state_age_ms) = (r.u16(), r.u16());
        let failsafe = match r.u8() {
            0 => FailsafeState::Nominal,
            1 => FailsafeState::Level,
            2 => FailsafeState::Descend,
            3 => FailsafeState::Disarmed,
            _ => return Err(LogError::Field),
        };
        let fault = match r.u8() {
            0 => None,
            1 => Some(Fault::LinkLost),
            2 => Some(Fault::NonFinite),
            3 => Some(Fault::StaleEvents),
            4 => Some(Fault::StaleState),
            _ => return Err(LogError::Field),
        };
        let setpoint = match r.u8() {
            0 => SetpointKind::Policy,
            1 => SetpointKind::Level,
            2 => SetpointKind::Disarm,
            _ => return Err(LogError::Field),
        };
        let flags = r.u8();
        let (pos_world_m, vel_world_mps, rpy_rad, cmd_world_mps) = (r.f32s(), r.f32s(), r.f32s(), r.f32s());
        let action = r.f32s();
        let [thrust_mps2] = r.f32s();
        let rate_rad_s = r.f32s();
        let mut rc_us = [0u16; LOG_RC_CHANNELS];
        for us in &mut rc_us {
            *us = r.u16();
        }
        let (policy_us, work_us, late_us) = (r.u32(), r.u32(), r.u32());
        Ok(Self {
            t_ms,
            step,
            events,
            events_rejected,
            events_age_ms,
            state_age_ms,
            failsafe,
            fault,
            setpoint,
            flags,
            pos_world_m,
            vel_world_mps,
            rpy_rad,
            cmd_world_mps,
            action,
            thrust_mps2,
            rate_rad_s,
            rc_us,
            policy_us,
            work_us,
            late_us,
        })
    }
}

/// Records of a whole log file's bytes (after the header); a trailing partial record is ignored.
pub fn records(bytes: &[u8]) -> impl Iterator<Item = Result<LogRecord, LogError>> + '_ {
    bytes.get(HEADER_LEN..).unwrap_or(&[]).chunks_exact(RECORD_LEN).map(LogRecord::decode)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::panic)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec::Vec;

    fn record() -> LogRecord {
        LogRecord {
            t_ms: 1234,
            step: 61,
            events: 5012,
            events_rejected: 7,
            events_age_ms: 3,
            state_age_ms: u16::MAX,
            failsafe: FailsafeState::Level,
            fault: Some(Fault::StaleState),
            setpoint: SetpointKind::Level,
            flags: FLAG_LINK_UP | FLAG_SENT,
            pos_world_m: [1.0, -2.0, 3.5],
            vel_world_mps: [7.0, 0.25, -0.5],
            rpy_rad: [0.1, -0.2, 0.3],
            cmd_world_mps: [8.0, 0.0, 0.0],
            action: [0.5, -0.25, f32::NAN, 1.0],
            thrust_mps2: 9.81,
            rate_rad_s: [0.0; 3],
            rc_us: [1500, 1500, 1450, 1500, 2000, 2000, 1000, 1000],
            policy_us: 1800,
            work_us: 2100,
            late_us: 40,
        }
    }

    #[test]
    fn records_and_headers_round_trip() {
        let h =
            LogHeader { blob_crc: 0xDEAD_BEEF, control_hz: 50, protocol: Protocol::Msp, start_unix_s: 1_800_000_000 };
        assert_eq!(LogHeader::decode(&h.encode()), Ok(h));
        let r = record();
        let back = LogRecord::decode(&r.encode()).unwrap();
        assert!(back.action[2].is_nan());
        let zero_nan = |a: [f32; 4]| a.map(|x| if x.is_nan() { 0.0 } else { x });
        assert_eq!(LogRecord { action: zero_nan(back.action), ..back }, LogRecord { action: zero_nan(r.action), ..r });
    }

    #[test]
    fn the_layout_is_fixed() {
        let bytes = record().encode();
        assert_eq!(&bytes[0..4], &1234u32.to_le_bytes());
        assert_eq!(&bytes[20..24], &[1, 4, 1, FLAG_LINK_UP | FLAG_SENT]);
        assert_eq!(&bytes[88..92], &9.81f32.to_le_bytes());
        assert_eq!(&bytes[104..106], &1500u16.to_le_bytes());
        assert_eq!(&bytes[128..132], &40u32.to_le_bytes());
    }

    #[test]
    fn bad_bytes_are_errors_and_partial_records_are_dropped() {
        let h = LogHeader { blob_crc: 1, control_hz: 50, protocol: Protocol::None, start_unix_s: 0 }.encode();
        assert_eq!(LogHeader::decode(&h[..10]), Err(LogError::Length));
        let mut bad = h;
        bad[0] = b'X';
        assert_eq!(LogHeader::decode(&bad), Err(LogError::Magic));
        let mut bad = h;
        bad[8] = 9;
        assert_eq!(LogHeader::decode(&bad), Err(LogError::Version(9)));
        let mut rec = record().encode();
        rec[20] = 17;
        assert_eq!(LogRecord::decode(&rec), Err(LogError::Field));
        let mut file = Vec::from(&h[..]);
        file.extend_from_slice(&record().encode());
        file.extend_from_slice(&record().encode()[..50]);
        assert_eq!(records(&file).count(), 1);
    }
}
