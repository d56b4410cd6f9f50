//! MAVLink 2 for PX4/ArduPilot through the `mavlink` crate (common dialect, no_std): the companion's
//! outgoing `SET_ATTITUDE_TARGET` (body rates + normalised thrust) and `HEARTBEAT`, and a byte-at-a-time
//! frame decoder for the state messages it reads (`ATTITUDE`, `LOCAL_POSITION_NED`, `ODOMETRY`, …).
//!
//! Frames: evpilot's body frame is FLU, MAVLink's is FRD, so roll rates pass unchanged and pitch and
//! yaw rates change sign. Thrust is normalised to [0, 1] by the platform's maximum collective thrust
//! (the top of [`ActionScaling`]'s thrust range), as PX4 expects with `type_mask` = `ATTITUDE_IGNORE`
//! (128); ArduCopter reads it as thrust only with `GUID_OPTIONS` bit 3 set.
//!
//! The decoder accepts MAVLink 2 frames (signed frames too; the signature is not checked here), checks
//! the CRC with the message's CRC_EXTRA and parses the payload; MAVLink 1 frames and garbage are
//! skipped and counted.

/// The common dialect's messages, as the decoder returns them.
pub use ::mavlink::dialects::common::MavMessage;
use ::mavlink::dialects::common::{
    AttitudeTargetTypemask, COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavModeFlag, MavState, MavType,
    SET_ATTITUDE_TARGET_DATA,
};
use ::mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

use crate::action::{ActionScaling, CtbrCommand};
use crate::failsafe::Setpoint;

/// MAVLink 2 start byte.
const STX_V2: u8 = 0xFD;
/// Header bytes after the start byte (without the 32-bit system-id extension).
const HEADER_LEN: usize = 9;
/// Incompatibility flag: the frame carries a 13-byte signature.
const IFLAG_SIGNED: u8 = 0x01;
/// Incompatibility flag: 32-bit system id (3 extra header bytes).
const IFLAG_SYSID32: u8 = 0x02;
/// Signature length.
const SIGNATURE_LEN: usize = 13;
/// Largest MAVLink 2 frame.
pub const MAX_FRAME_LEN: usize = 1 + HEADER_LEN + 3 + 255 + 2 + SIGNATURE_LEN;

/// Why a message could not be written or read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MavError {
    /// The output buffer is shorter than the frame.
    BufferTooSmall {
        /// Bytes the frame needs.
        needed: usize,
    },
    /// A command component, or the scaling's maximum thrust, was NaN, infinite or (thrust) not > 0.
    NonFinite,
    /// A received frame failed its CRC (or has a message id the common dialect lacks).
    BadCrc {
        /// Message id of the frame.
        message_id: u32,
    },
    /// A received frame's CRC passed but its payload did not parse.
    BadPayload {
        /// Message id of the frame.
        message_id: u32,
    },
}

impl core::fmt::Display for MavError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::BufferTooSmall { needed } => write!(f, "MAVLink frame needs {needed} bytes of buffer"),
            Self::NonFinite => f.write_str("MAVLink command holds a non-finite value"),
            Self::BadCrc { message_id } => write!(f, "MAVLink message {message_id}: bad CRC or unknown id"),
            Self::BadPayload { message_id } => write!(f, "MAVLink message {message_id}: payload does not parse"),
        }
    }
}

impl core::error::Error for MavError {}

/// The companion's MAVLink endpoint: its ids, the target's ids and the outgoing sequence number.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MavEndpoint {
    /// Our system id.
    pub system_id: u8,
    /// Our component id (e.g. 191, `MAV_COMP_ID_ONBOARD_COMPUTER`).
    pub component_id: u8,
    /// The flight controller's system id.
    pub target_system: u8,
    /// The flight controller's component id (1 = autopilot).
    pub target_component: u8,
    sequence: u8,
}

impl MavEndpoint {
    /// An endpoint with the given ids; the sequence starts at 0.
    pub fn new(system_id: u8, component_id: u8, target_system: u8, target_component: u8) -> Self {
        Self { system_id, component_id, target_system, target_component, sequence: 0 }
    }

    /// Writes any common-dialect `message` as a MAVLink 2 frame from this endpoint (next sequence
    /// number) into `out`; returns the frame length.
    pub fn write(&mut self, message: &MavMessage, out: &mut [u8]) -> Result<usize, MavError> {
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(header, message);
        let bytes = raw.raw_bytes();
        let dst = out.get_mut(..bytes.len()).ok_or(MavError::BufferTooSmall { needed: bytes.len() })?;
        dst.copy_from_slice(bytes);
        self.sequence = self.sequence.wrapping_add(1);
        Ok(bytes.len())
    }

    /// `SET_ATTITUDE_TARGET` (82) carrying the body rates of `cmd` (converted to FRD) and its thrust
    /// normalised by `scaling`'s maximum; `type_mask` = 128 (attitude ignored). Returns the frame length.
    pub fn set_attitude_target(
        &mut self,
        time_boot_ms: u32,
        cmd: &CtbrCommand,
        scaling: &ActionScaling,
        out: &mut [u8],
    ) -> Result<usize, MavError> {
        let r = cmd.rate_rad_s;
        if !(cmd.thrust_mps2.is_finite() && r.iter().all(|x| x.is_finite())) {
            return Err(MavError::NonFinite);
        }
        let max = scaling.thrust_mean_mps2 + scaling.thrust_half_range_mps2;
        if !(max > 0.0 && max.is_finite()) {
            return Err(MavError::NonFinite);
        }
        let msg = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: r[0],
            body_pitch_rate: -r[1],
            body_yaw_rate: -r[2],
            thrust: (cmd.thrust_mps2 / max).clamp(0.0, 1.0),
            target_system: self.target_system,
            target_component: self.target_component,
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        });
        self.write(&msg, out)
    }

    /// The frame of a failsafe setpoint: the policy's command as [`Self::set_attitude_target`]; a level
    /// attitude (roll = pitch = 0, yaw `yaw_ned_rad` held) at the setpoint's thrust with the body rates
    /// ignored (`type_mask` = 7); or `COMMAND_LONG` `MAV_CMD_COMPONENT_ARM_DISARM` (400) with param1 = 0
    /// to disarm. Returns the frame length.
    pub fn setpoint(
        &mut self,
        time_boot_ms: u32,
        setpoint: &Setpoint,
        yaw_ned_rad: f32,
        scaling: &ActionScaling,
        out: &mut [u8],
    ) -> Result<usize, MavError> {
        match *setpoint {
            Setpoint::Policy(cmd) => self.set_attitude_target(time_boot_ms, &cmd, scaling, out),
            Setpoint::Level { thrust_mps2 } => {
                let max = scaling.thrust_mean_mps2 + scaling.thrust_half_range_mps2;
                if !(thrust_mps2.is_finite() && yaw_ned_rad.is_finite() && max > 0.0 && max.is_finite()) {
                    return Err(MavError::NonFinite);
                }
                let half = 0.5 * yaw_ned_rad;
                let msg = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
                    time_boot_ms,
                    q: [libm::cosf(half), 0.0, 0.0, libm::sinf(half)],
                    body_roll_rate: 0.0,
                    body_pitch_rate: 0.0,
                    body_yaw_rate: 0.0,
                    thrust: (thrust_mps2 / max).clamp(0.0, 1.0),
                    target_system: self.target_system,
                    target_component: self.target_component,
                    type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                        | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                        | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
                });
                self.write(&msg, out)
            }
            Setpoint::Disarm => {
                let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                    param1: 0.0,
                    param2: 0.0,
                    param3: 0.0,
                    param4: 0.0,
                    param5: 0.0,
                    param6: 0.0,
                    param7: 0.0,
                    command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    target_system: self.target_system,
                    target_component: self.target_component,
                    confirmation: 0,
                });
                self.write(&msg, out)
            }
        }
    }

    /// `HEARTBEAT` (0) as an onboard controller (`MAV_TYPE_ONBOARD_CONTROLLER`, `MAV_AUTOPILOT_INVALID`),
    /// active. Send at 1 Hz from the control loop. Returns the frame length.
    pub fn heartbeat(&mut self, out: &mut [u8]) -> Result<usize, MavError> {
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        self.write(&msg, out)
    }
}

/// A decoded message with its sender.
#[derive(Clone, Debug, PartialEq)]
pub struct Received {
    /// Sender's system id.
    pub system_id: u32,
    /// Sender's component id.
    pub component_id: u8,
    /// The message.
    pub message: MavMessage,
}

/// Counters of what a [`MavDecoder`] has seen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MavStats {
    /// Frames decoded.
    pub frames: u32,
    /// Bytes skipped outside MAVLink 2 frames.
    pub garbage_bytes: u32,
    /// Frames dropped for a bad CRC, unknown id or unparsable payload.
    pub dropped: u32,
}

/// Streaming MAVLink 2 frame decoder (see the module docs).
#[derive(Clone)]
pub struct MavDecoder {
    buf: [u8; MAX_FRAME_LEN],
    len: usize,
    need: usize,
    stats: MavStats,
}

impl Default for MavDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl MavDecoder {
    /// An idle decoder.
    pub fn new() -> Self {
        Self { buf: [0; MAX_FRAME_LEN], len: 0, need: 0, stats: MavStats::default() }
    }

    /// What the decoder has seen.
    pub fn stats(&self) -> MavStats {
        self.stats
    }

    /// Feeds one byte; returns a message when `b` completes a frame, or an error when one was dropped.
    pub fn push(&mut self, b: u8) -> Option<Result<Received, MavError>> {
        if self.len == 0 {
            if b == STX_V2 {
                self.buf[0] = b;
                self.len = 1;
                self.need = 1 + HEADER_LEN;
            } else {
                self.stats.garbage_bytes = self.stats.garbage_bytes.saturating_add(1);
            }
            return None;
        }
        if let Some(slot) = self.buf.get_mut(self.len) {
            *slot = b;
        }
        self.len += 1;
        if self.len == 1 + HEADER_LEN {
            let (payload_len, iflags) = (usize::from(self.buf[1]), self.buf[2]);
            if iflags & !(IFLAG_SIGNED | IFLAG_SYSID32) != 0 {
                // Unknown incompatibility flags: not a frame we may parse.
                self.stats.garbage_bytes = self.stats.garbage_bytes.saturating_add(self.len as u32);
                self.len = 0;
                return None;
            }
            let extra = if iflags & IFLAG_SYSID32 != 0 { 3 } else { 0 };
            let sig = if iflags & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 };
            self.need = 1 + HEADER_LEN + extra + payload_len + 2 + sig;
        }
        if self.len < self.need {
            return None;
        }
        let frame_len = self.len;
        self.len = 0;
        Some(self.finish(frame_len))
    }

    fn finish(&mut self, frame_len: usize) -> Result<Received, MavError> {
        let mut raw = MAVLinkV2MessageRaw::new();
        if let (Some(dst), Some(src)) = (raw.as_mut_slice().get_mut(..frame_len), self.buf.get(..frame_len)) {
            dst.copy_from_slice(src);
        }
        let message_id = raw.message_id();
        if !raw.has_valid_crc::<MavMessage>() {
            self.stats.dropped = self.stats.dropped.saturating_add(1);
            return Err(MavError::BadCrc { message_id });
        }
        match MavMessage::parse(MavlinkVersion::V2, message_id, raw.payload()) {
            Ok(message) => {
                self.stats.frames = self.stats.frames.saturating_add(1);
                Ok(Received { system_id: raw.system_id(), component_id: raw.component_id(), message })
            }
            Err(_) => {
                self.stats.dropped = self.stats.dropped.saturating_add(1);
                Err(MavError::BadPayload { message_id })
            }
        }
    }
}

/// Vehicle state carried by the messages the companion reads, in evpilot's frames where they differ.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StateUpdate {
    /// `ATTITUDE` (30): Euler angles (rad, FRD/NED as sent) and body rates converted to FLU.
    Attitude {
        /// Flight-controller time, ms.
        time_boot_ms: u32,
        /// Roll, pitch, yaw as sent (NED convention), rad.
        rpy_ned_rad: [f32; 3],
        /// Body rates in evpilot's FLU body frame, rad/s.
        rate_flu_rad_s: [f32; 3],
    },
    /// `LOCAL_POSITION_NED` (32): position and velocity in the local NED frame.
    LocalPositionNed {
        /// Flight-controller time, ms.
        time_boot_ms: u32,
        /// Position, m, NED.
        pos_ned_m: [f32; 3],
        /// Velocity, m/s, NED.
        vel_ned_mps: [f32; 3],
    },
    /// `ODOMETRY` (331): pose, velocity (in the message's `child_frame_id`) and body rates (FLU).
    Odometry {
        /// Time, µs.
        time_usec: u64,
        /// Position, m, in the message's `frame_id` (NED for PX4).
        pos_m: [f32; 3],
        /// Attitude quaternion `[w, x, y, z]` as sent.
        q_wxyz: [f32; 4],
        /// Velocity, m/s, in the message's `child_frame_id`.
        vel_mps: [f32; 3],
        /// Body rates in evpilot's FLU body frame, rad/s.
        rate_flu_rad_s: [f32; 3],
    },
}

impl StateUpdate {
    /// The state carried by `message`, if it is one of the state messages.
    pub fn from_message(message: &MavMessage) -> Option<Self> {
        let flu = |r: f32, p: f32, y: f32| [r, -p, -y];
        match message {
            MavMessage::ATTITUDE(a) => Some(Self::Attitude {
                time_boot_ms: a.time_boot_ms,
                rpy_ned_rad: [a.roll, a.pitch, a.yaw],
                rate_flu_rad_s: flu(a.rollspeed, a.pitchspeed, a.yawspeed),
            }),
            MavMessage::LOCAL_POSITION_NED(p) => Some(Self::LocalPositionNed {
                time_boot_ms: p.time_boot_ms,
                pos_ned_m: [p.x, p.y, p.z],
                vel_ned_mps: [p.vx, p.vy, p.vz],
            }),
            MavMessage::ODOMETRY(o) => Some(Self::Odometry {
                time_usec: o.time_usec,
                pos_m: [o.x, o.y, o.z],
                q_wxyz: o.q,
                vel_mps: [o.vx, o.vy, o.vz],
                rate_flu_rad_s: flu(o.rollspeed, o.pitchspeed, o.yawspeed),
            }),
            _ => None,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::panic)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec::Vec;

    fn scaling() -> ActionScaling {
        ActionScaling::for_platform(0.752, 34.0, [6.0, 6.0, 2.0])
    }

    fn decode(bytes: &[u8]) -> Vec<Result<Received, MavError>> {
        let mut dec = MavDecoder::new();
        bytes.iter().filter_map(|&b| dec.push(b)).collect()
    }

    #[test]
    fn set_attitude_target_round_trips_with_frd_rates_and_normalised_thrust() {
        let mut ep = MavEndpoint::new(42, 191, 1, 1);
        let cmd = CtbrCommand { thrust_mps2: 0.25 * 34.0 / 0.752, rate_rad_s: [0.5, -1.0, 0.25] };
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = ep.set_attitude_target(1234, &cmd, &scaling(), &mut buf).unwrap();
        assert_eq!(buf[0], STX_V2);
        let got = decode(&buf[..n]);
        let Ok(Received { system_id: 42, component_id: 191, message: MavMessage::SET_ATTITUDE_TARGET(m) }) = &got[0]
        else {
            panic!("{got:?}");
        };
        assert_eq!((m.time_boot_ms, m.target_system, m.target_component), (1234, 1, 1));
        assert_eq!((m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate), (0.5, 1.0, -0.25));
        assert!((m.thrust - 0.25).abs() < 1e-6);
        assert_eq!(m.type_mask.bits(), 128);
    }

    #[test]
    fn failsafe_setpoints_become_level_attitude_and_disarm() {
        let mut ep = MavEndpoint::new(42, 191, 1, 1);
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = ep.setpoint(7, &Setpoint::Level { thrust_mps2: 8.5 }, 1.0, &scaling(), &mut buf).unwrap();
        let got = decode(&buf[..n]);
        let Ok(Received { message: MavMessage::SET_ATTITUDE_TARGET(m), .. }) = &got[0] else { panic!("{got:?}") };
        assert_eq!(m.type_mask.bits(), 7, "body rates ignored, attitude used");
        assert!((m.q[0] - 0.5f32.cos()).abs() < 1e-6 && (m.q[3] - 0.5f32.sin()).abs() < 1e-6);
        assert_eq!((m.q[1], m.q[2]), (0.0, 0.0), "level: no roll, no pitch");
        assert!((m.thrust - 8.5 * 0.752 / 34.0).abs() < 1e-5);
        let n = ep.setpoint(8, &Setpoint::Disarm, 0.0, &scaling(), &mut buf).unwrap();
        let got = decode(&buf[..n]);
        let Ok(Received { message: MavMessage::COMMAND_LONG(c), .. }) = &got[0] else { panic!("{got:?}") };
        assert_eq!((c.command as u32, c.param1), (400, 0.0));
    }

    #[test]
    fn sequence_increments_and_corruption_is_detected() {
        let mut ep = MavEndpoint::new(1, 191, 1, 1);
        let mut a = [0u8; MAX_FRAME_LEN];
        let mut b = [0u8; MAX_FRAME_LEN];
        let na = ep.heartbeat(&mut a).unwrap();
        let nb = ep.heartbeat(&mut b).unwrap();
        assert_eq!((a[4], b[4]), (0, 1));
        let mut stream = std::vec![0x00, 0x55, 0xFE];
        stream.extend_from_slice(&a[..na]);
        let mut bad = b[..nb].to_vec();
        bad[12] ^= 0x10;
        stream.extend_from_slice(&bad);
        stream.extend_from_slice(&a[..na]);
        let got = decode(&stream);
        assert_eq!(got.len(), 3);
        assert!(matches!(&got[0], Ok(Received { message: MavMessage::HEARTBEAT(_), .. })));
        assert_eq!(got[1], Err(MavError::BadCrc { message_id: 0 }));
        assert!(got[2].is_ok());
    }

    #[test]
    fn non_finite_commands_and_small_buffers_are_errors() {
        let mut ep = MavEndpoint::new(1, 191, 1, 1);
        let cmd = CtbrCommand { thrust_mps2: f32::NAN, rate_rad_s: [0.0; 3] };
        assert_eq!(ep.set_attitude_target(0, &cmd, &scaling(), &mut [0u8; 300]), Err(MavError::NonFinite));
        let cmd = CtbrCommand { thrust_mps2: 5.0, rate_rad_s: [0.0; 3] };
        assert!(matches!(
            ep.set_attitude_target(0, &cmd, &scaling(), &mut [0u8; 10]),
            Err(MavError::BufferTooSmall { .. })
        ));
    }
}
