//! The vehicle state the policy reads: assembled from MAVLink state messages of the flight
//! controller (NED/FRD, converted), or taken whole from an external positioning system's UDP
//! datagrams. A state is as fresh as its stalest part.
//!
//! UDP state datagrams are `evpilot_core::wire::StateDatagram`s.

use std::net::UdpSocket;

use evpilot_core::mav::StateUpdate;
use evpilot_core::wire::{STATE_DATAGRAM_LEN, StateDatagram};

use crate::vehicle::{Mat3, VehicleState, flip, flip_rotation, rotate, rotation_of_euler, rotation_of_quaternion};
use crate::{CompanionError, io_error};

/// The latest state and when each part arrived (companion clock, µs).
#[derive(Clone, Copy, Debug, Default)]
pub struct StateTracker {
    attitude: Option<(Mat3, [f32; 3], u64)>,
    motion: Option<([f32; 3], [f32; 3], u64)>,
}

impl StateTracker {
    /// Takes in one MAVLink state message received at `now_us`.
    pub fn apply_mavlink(&mut self, update: &StateUpdate, now_us: u64) {
        match *update {
            StateUpdate::Attitude { rpy_ned_rad, rate_flu_rad_s, .. } => {
                let r = flip_rotation(&rotation_of_euler(rpy_ned_rad));
                self.attitude = Some((r, rate_flu_rad_s, now_us));
            }
            StateUpdate::LocalPositionNed { pos_ned_m, vel_ned_mps, .. } => {
                self.motion = Some((flip(pos_ned_m), flip(vel_ned_mps), now_us));
            }
            StateUpdate::Odometry { pos_m, q_wxyz, vel_mps, rate_flu_rad_s, .. } => {
                // PX4: pose in local NED, velocity in body FRD.
                let r = flip_rotation(&rotation_of_quaternion(q_wxyz));
                self.attitude = Some((r, rate_flu_rad_s, now_us));
                self.motion = Some((flip(pos_m), rotate(&r, flip(vel_mps)), now_us));
            }
        }
    }

    /// Takes in a whole state received at `now_us`.
    pub fn set(&mut self, v: &VehicleState, now_us: u64) {
        self.attitude = Some((v.r_world_body, v.omega_body_rad_s, now_us));
        self.motion = Some((v.pos_world_m, v.vel_world_mps, now_us));
    }

    /// The state, once attitude and motion are both known.
    pub fn state(&self) -> Option<VehicleState> {
        let ((r_world_body, omega_body_rad_s, _), (pos_world_m, vel_world_mps, _)) = (self.attitude?, self.motion?);
        let v = VehicleState { pos_world_m, vel_world_mps, r_world_body, omega_body_rad_s };
        let finite = pos_world_m.iter().chain(&vel_world_mps).chain(&omega_body_rad_s).all(|x| x.is_finite())
            && r_world_body.iter().flatten().all(|x| x.is_finite());
        finite.then_some(v)
    }

    /// Arrival time of the stalest part of the state, µs.
    pub fn updated_us(&self) -> Option<u64> {
        Some(self.attitude?.2.min(self.motion?.2))
    }
}

/// The datagram of `v` at sender time `t_us`, attitude as the quaternion `q_wxyz`.
pub fn encode_datagram(t_us: u64, v: &VehicleState, q_wxyz: [f32; 4]) -> [u8; STATE_DATAGRAM_LEN] {
    StateDatagram {
        t_us,
        pos_world_m: v.pos_world_m,
        q_world_body: q_wxyz,
        vel_world_mps: v.vel_world_mps,
        omega_body_rad_s: v.omega_body_rad_s,
    }
    .encode()
}

/// The state in a datagram, if it has the right length.
pub fn decode_datagram(bytes: &[u8]) -> Option<VehicleState> {
    let d = StateDatagram::decode(bytes)?;
    Some(VehicleState {
        pos_world_m: d.pos_world_m,
        r_world_body: rotation_of_quaternion(d.q_world_body),
        vel_world_mps: d.vel_world_mps,
        omega_body_rad_s: d.omega_body_rad_s,
    })
}

/// A bound, non-blocking UDP state source.
pub struct UdpState {
    socket: UdpSocket,
    /// Datagrams of the wrong length.
    pub malformed: u64,
}

impl UdpState {
    /// Binds `addr`.
    pub fn bind(addr: &str) -> Result<Self, CompanionError> {
        let socket = UdpSocket::bind(addr).map_err(io_error(format!("binding the state socket {addr}")))?;
        socket.set_nonblocking(true).map_err(io_error("state socket"))?;
        Ok(Self { socket, malformed: 0 })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<std::net::SocketAddr, CompanionError> {
        self.socket.local_addr().map_err(io_error("state socket"))
    }

    /// Applies every datagram waiting to `tracker`.
    pub fn poll(&mut self, tracker: &mut StateTracker, now_us: u64) -> Result<(), CompanionError> {
        let mut buf = [0u8; 256];
        loop {
            match self.socket.recv(&mut buf) {
                Ok(n) => match decode_datagram(&buf[..n]) {
                    Some(v) => tracker.set(&v, now_us),
                    None => self.malformed += 1,
                },
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) => return Err(io_error("receiving state")(e)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mavlink_parts_make_a_world_frame_state() {
        let mut t = StateTracker::default();
        assert!(t.state().is_none());
        t.apply_mavlink(
            &StateUpdate::Attitude { time_boot_ms: 0, rpy_ned_rad: [0.0, 0.0, 0.5], rate_flu_rad_s: [0.1, 0.2, 0.3] },
            1_000,
        );
        assert!(t.state().is_none(), "no position yet");
        t.apply_mavlink(
            &StateUpdate::LocalPositionNed {
                time_boot_ms: 0,
                pos_ned_m: [1.0, 2.0, -3.0],
                vel_ned_mps: [4.0, 0.0, 1.0],
            },
            2_000,
        );
        let v = t.state().unwrap();
        assert_eq!(v.pos_world_m, [1.0, -2.0, 3.0], "3 m up");
        assert_eq!(v.vel_world_mps, [4.0, 0.0, -1.0], "descending at 1 m/s");
        assert!((v.yaw_ned_rad() - 0.5).abs() < 1e-6);
        assert_eq!(t.updated_us(), Some(1_000), "as fresh as the stalest part");
        // Odometry: yawed 90° (facing east), flying forward at 2 m/s in the body frame.
        let h = std::f32::consts::FRAC_PI_4;
        t.apply_mavlink(
            &StateUpdate::Odometry {
                time_usec: 0,
                pos_m: [0.0; 3],
                q_wxyz: [h.cos(), 0.0, 0.0, h.sin()],
                vel_mps: [2.0, 0.0, 0.0],
                rate_flu_rad_s: [0.0; 3],
            },
            3_000,
        );
        let v = t.state().unwrap();
        assert!((v.vel_world_mps[0]).abs() < 1e-6 && (v.vel_world_mps[1] + 2.0).abs() < 1e-6, "{v:?}");
        assert_eq!(t.updated_us(), Some(3_000));
    }

    #[test]
    fn datagrams_round_trip() {
        let h = 0.3f32;
        let q = [h.cos(), 0.0, h.sin(), 0.0];
        let v = VehicleState {
            pos_world_m: [1.0, 2.0, 3.0],
            vel_world_mps: [4.0, 5.0, 6.0],
            r_world_body: rotation_of_quaternion(q),
            omega_body_rad_s: [7.0, 8.0, 9.0],
        };
        let back = decode_datagram(&encode_datagram(42, &v, q)).unwrap();
        assert_eq!(back, v);
        assert!(decode_datagram(&[0u8; 59]).is_none());
    }
}
