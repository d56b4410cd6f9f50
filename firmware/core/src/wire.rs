//! The companion's UDP inputs, byte for byte, shared by the companion (reader) and the SIL harness
//! (writer). Layout in `docs/formats.md`.
//!
//! - **Events:** a datagram holds whole 16-byte records, little-endian
//!   `t_us: u64, x: u16, y: u16, kind: u8, 1 padding byte, count: u16`, where `kind` is 1 for ON
//!   events, 0 for OFF, and 2 for a *tick*: "the control window ending at `t_us` is complete" (`x`,
//!   `y`, `count` unused) — a lockstep simulator's clock — and 3 for *end*: the stream is over (the
//!   simulator's flight ended). `count` events happened at that pixel and
//!   time (0 reads as 1: a camera sends one record per event; a simulator may aggregate).
//! - **State:** a 60-byte datagram, little-endian, evpilot's frames: `t_us: u64`, `pos_world_m: f32×3`,
//!   `q_world_body: f32×4 (w, x, y, z)`, `vel_world_mps: f32×3`, `omega_body_rad_s: f32×3`.
//! - **Command:** a 20-byte datagram: `t_us: u64`, `cmd_world_mps: f32×3` (direction × target speed,
//!   world frame).

use crate::event_stack::Event;

/// Bytes per event record.
pub const EVENT_RECORD_LEN: usize = 16;
/// Bytes of a state datagram.
pub const STATE_DATAGRAM_LEN: usize = 60;
/// Bytes of a command datagram.
pub const COMMAND_DATAGRAM_LEN: usize = 20;

/// The bytes of a command datagram: sender time `t_us`, commanded velocity `cmd_world_mps`.
pub fn encode_command(t_us: u64, cmd_world_mps: [f32; 3]) -> [u8; COMMAND_DATAGRAM_LEN] {
    let mut out = [0u8; COMMAND_DATAGRAM_LEN];
    out[..8].copy_from_slice(&t_us.to_le_bytes());
    for (chunk, x) in out[8..].chunks_exact_mut(4).zip(cmd_world_mps) {
        chunk.copy_from_slice(&x.to_le_bytes());
    }
    out
}

/// The commanded velocity in a command datagram; `None` unless it is exactly
/// [`COMMAND_DATAGRAM_LEN`] bytes of finite values.
pub fn decode_command(bytes: &[u8]) -> Option<[f32; 3]> {
    if bytes.len() != COMMAND_DATAGRAM_LEN {
        return None;
    }
    let mut v = [0f32; 3];
    for (x, c) in v.iter_mut().zip(bytes[8..].chunks_exact(4)) {
        *x = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
    v.iter().all(|x| x.is_finite()).then_some(v)
}

/// One record of an event datagram.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventRecord {
    /// `count` (≥ 1) camera events at the same pixel, time and polarity.
    Event(Event, u16),
    /// The window ending at this time (µs) is complete.
    Tick(u64),
    /// The stream is over.
    End,
}

/// The bytes of `record`.
pub fn encode_event_record(record: &EventRecord) -> [u8; EVENT_RECORD_LEN] {
    let (t_us, x, y, kind, count) = match *record {
        EventRecord::Event(e, count) => (e.t_us, e.x, e.y, u8::from(e.positive), count.max(1)),
        EventRecord::Tick(t_us) => (t_us, u16::MAX, u16::MAX, 2, 0),
        EventRecord::End => (0, u16::MAX, u16::MAX, 3, 0),
    };
    let mut out = [0u8; EVENT_RECORD_LEN];
    out[..8].copy_from_slice(&t_us.to_le_bytes());
    out[8..10].copy_from_slice(&x.to_le_bytes());
    out[10..12].copy_from_slice(&y.to_le_bytes());
    out[12] = kind;
    out[14..16].copy_from_slice(&count.to_le_bytes());
    out
}

/// The record in `bytes` (at least [`EVENT_RECORD_LEN`] long), `None` for an unknown kind.
pub fn decode_event_record(bytes: &[u8]) -> Option<EventRecord> {
    let b = bytes.get(..EVENT_RECORD_LEN)?;
    let mut t = [0u8; 8];
    t.copy_from_slice(&b[..8]);
    let t_us = u64::from_le_bytes(t);
    let (x, y) = (u16::from_le_bytes([b[8], b[9]]), u16::from_le_bytes([b[10], b[11]]));
    match b[12] {
        0 | 1 => {
            let count = u16::from_le_bytes([b[14], b[15]]).max(1);
            Some(EventRecord::Event(Event { x, y, t_us, positive: b[12] == 1 }, count))
        }
        2 => Some(EventRecord::Tick(t_us)),
        3 => Some(EventRecord::End),
        _ => None,
    }
}

/// A vehicle state on the wire.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateDatagram {
    /// Sender time, µs.
    pub t_us: u64,
    /// Position, m, world frame (x forward, z up).
    pub pos_world_m: [f32; 3],
    /// Attitude body (FLU) → world, unit quaternion `[w, x, y, z]`.
    pub q_world_body: [f32; 4],
    /// Velocity, m/s, world frame.
    pub vel_world_mps: [f32; 3],
    /// Angular velocity, rad/s, body frame.
    pub omega_body_rad_s: [f32; 3],
}

impl StateDatagram {
    /// The datagram's bytes.
    pub fn encode(&self) -> [u8; STATE_DATAGRAM_LEN] {
        let mut out = [0u8; STATE_DATAGRAM_LEN];
        out[..8].copy_from_slice(&self.t_us.to_le_bytes());
        let values =
            self.pos_world_m.iter().chain(&self.q_world_body).chain(&self.vel_world_mps).chain(&self.omega_body_rad_s);
        for (chunk, x) in out[8..].chunks_exact_mut(4).zip(values) {
            chunk.copy_from_slice(&x.to_le_bytes());
        }
        out
    }

    /// Parses a datagram; `None` unless it is exactly [`STATE_DATAGRAM_LEN`] bytes.
    pub fn decode(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != STATE_DATAGRAM_LEN {
            return None;
        }
        let mut t = [0u8; 8];
        t.copy_from_slice(&bytes[..8]);
        let mut f = [0f32; 13];
        for (v, c) in f.iter_mut().zip(bytes[8..].chunks_exact(4)) {
            *v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        Some(Self {
            t_us: u64::from_le_bytes(t),
            pos_world_m: [f[0], f[1], f[2]],
            q_world_body: [f[3], f[4], f[5], f[6]],
            vel_world_mps: [f[7], f[8], f[9]],
            omega_body_rad_s: [f[10], f[11], f[12]],
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_with_a_fixed_layout() {
        let e = EventRecord::Event(Event { x: 3, y: 513, t_us: 0x0102_0304_0506, positive: true }, 1);
        let b = encode_event_record(&e);
        assert_eq!(b, [6, 5, 4, 3, 2, 1, 0, 0, 3, 0, 1, 2, 1, 0, 1, 0]);
        assert_eq!(decode_event_record(&b), Some(e));
        let mut one = b;
        one[14] = 0;
        assert_eq!(decode_event_record(&one), Some(e), "count 0 reads as one event");
        let many = EventRecord::Event(Event { x: 3, y: 513, t_us: 9, positive: false }, 300);
        assert_eq!(decode_event_record(&encode_event_record(&many)), Some(many));
        for r in [EventRecord::Tick(20_000), EventRecord::End] {
            assert_eq!(decode_event_record(&encode_event_record(&r)), Some(r));
        }
        let mut bad = b;
        bad[12] = 7;
        assert_eq!(decode_event_record(&bad), None);
        assert_eq!(decode_event_record(&b[..15]), None);
    }

    #[test]
    fn command_datagrams_round_trip_and_reject_non_finite_values() {
        let b = encode_command(7, [6.0, -1.0, 0.0]);
        assert_eq!(&b[8..12], &6.0f32.to_le_bytes());
        assert_eq!(decode_command(&b), Some([6.0, -1.0, 0.0]));
        assert_eq!(decode_command(&encode_command(7, [f32::NAN, 0.0, 0.0])), None);
        assert_eq!(decode_command(&b[..19]), None);
    }

    #[test]
    fn state_datagrams_round_trip() {
        let s = StateDatagram {
            t_us: 42,
            pos_world_m: [1.0, 2.0, 3.0],
            q_world_body: [1.0, 0.0, 0.0, 0.0],
            vel_world_mps: [4.0, 5.0, 6.0],
            omega_body_rad_s: [7.0, 8.0, 9.0],
        };
        let b = s.encode();
        assert_eq!(&b[8..12], &1.0f32.to_le_bytes());
        assert_eq!(StateDatagram::decode(&b), Some(s));
        assert_eq!(StateDatagram::decode(&b[..59]), None);
    }
}
