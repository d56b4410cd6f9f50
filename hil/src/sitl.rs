//! The Betaflight SITL protocol (`src/platform/SIMULATOR/sitl.c`, `target/SITL/target.h`): UDP
//! datagrams between a physics simulator and the SITL flight controller on loopback, and the frame
//! conventions that turn our state into them. [`crate::sitl_bridge`] is the physics side, the
//! simulated flight controller of [`crate::sitl_fc`] the other.
//!
//! - `fdm_packet` (simulator → FC, UDP 9003): 18 little-endian `f64`: timestamp s; gyro rad/s ×3;
//!   accelerometer m/s² ×3; attitude quaternion w, x, y, z; velocity m/s ×3; position ×3; pressure Pa.
//! - `servo_packet` (FC → simulator, UDP 9002): 4 × `f32` motor outputs in [0, 1].
//! - `rc_packet` (→ FC, UDP 9004): `f64` timestamp s + 16 × `u16` channels, µs.
//!
//! Conventions (ours: body FLU — x forward, y left, z up; world x, y, z with z up, read as north,
//! west, up):
//! - gyro: body rates in FRD (x forward, y right, z down): `(ωx, −ωy, −ωz)` of our FLU rates.
//!   Betaflight negates y and z when it reads them, which gives its own frame, FLU (roll right, pitch
//!   nose down and yaw nose left positive; its yaw stick is negated). Builds with the Gazebo bridge
//!   (`ENABLE_GAZEBO_BRIDGE`) do not negate z: [`GyroYaw::GazeboBridge`] sends `+ωz` there instead.
//! - accelerometer: the specific force (what an IMU reads: acceleration minus gravity) in FRD, m/s²;
//!   at rest `(0, 0, −g)`. Betaflight negates all three axes and scales 1 g to 256.
//! - quaternion: our body → world rotation, w first (Betaflight's SITL sets its attitude from it
//!   directly: FLU body, north-west-up earth).
//! - velocity: east, north, up, m/s; position: [`PositionField`]; pressure: the standard atmosphere
//!   at the altitude.
//! - motors: Betaflight's quad-X order (1 rear right, 2 front right, 3 rear left, 4 front left),
//!   mapped onto our rotors by position ([`MotorOrder`]); an output `u` commands rotor speed
//!   `ω_min + u · (ω_max − ω_min)`.

use evpilot_sim::dynamics::{QuadModel, QuadState};
use evpilot_sim::math::{Quat, Vec3};

/// Bytes of an `fdm_packet`.
pub const FDM_PACKET_LEN: usize = 18 * 8;
/// Bytes of a `servo_packet`.
pub const SERVO_PACKET_LEN: usize = 4 * 4;
/// Bytes of an `rc_packet`.
pub const RC_PACKET_LEN: usize = 8 + 16 * 2;
/// Betaflight SITL's UDP ports: motor outputs out, state in, RC in.
pub const PORT_SERVO: u16 = 9002;
/// See [`PORT_SERVO`].
pub const PORT_STATE: u16 = 9003;
/// See [`PORT_SERVO`].
pub const PORT_RC: u16 = 9004;

/// Standard gravity of Betaflight's accelerometer scale, m/s².
const G_STD_MPS2: f64 = 9.80665;

/// The simulator's state as the SITL reads it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FdmPacket {
    /// Simulation time, s.
    pub timestamp_s: f64,
    /// Gyro, rad/s (see the module docs for the axes).
    pub gyro_rad_s: [f64; 3],
    /// Accelerometer, m/s².
    pub accel_mps2: [f64; 3],
    /// Attitude, w, x, y, z.
    pub quat_wxyz: [f64; 4],
    /// Velocity, m/s.
    pub velocity_mps: [f64; 3],
    /// Position ([`PositionField`]).
    pub position: [f64; 3],
    /// Static pressure, Pa.
    pub pressure_pa: f64,
}

impl FdmPacket {
    /// The datagram.
    pub fn to_bytes(&self) -> [u8; FDM_PACKET_LEN] {
        let mut out = [0u8; FDM_PACKET_LEN];
        let values = std::iter::once(self.timestamp_s)
            .chain(self.gyro_rad_s)
            .chain(self.accel_mps2)
            .chain(self.quat_wxyz)
            .chain(self.velocity_mps)
            .chain(self.position)
            .chain(std::iter::once(self.pressure_pa));
        for (chunk, v) in out.chunks_exact_mut(8).zip(values) {
            chunk.copy_from_slice(&v.to_le_bytes());
        }
        out
    }

    /// Parses a datagram; `None` unless it is exactly [`FDM_PACKET_LEN`] bytes.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != FDM_PACKET_LEN {
            return None;
        }
        let mut v = [0.0f64; 18];
        for (x, chunk) in v.iter_mut().zip(bytes.chunks_exact(8)) {
            *x = f64::from_le_bytes(chunk.try_into().ok()?);
        }
        Some(Self {
            timestamp_s: v[0],
            gyro_rad_s: [v[1], v[2], v[3]],
            accel_mps2: [v[4], v[5], v[6]],
            quat_wxyz: [v[7], v[8], v[9], v[10]],
            velocity_mps: [v[11], v[12], v[13]],
            position: [v[14], v[15], v[16]],
            pressure_pa: v[17],
        })
    }
}

/// The FC's motor outputs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ServoPacket {
    /// Outputs in [0, 1], Betaflight's motor order.
    pub motor: [f32; 4],
}

impl ServoPacket {
    /// The datagram.
    pub fn to_bytes(&self) -> [u8; SERVO_PACKET_LEN] {
        let mut out = [0u8; SERVO_PACKET_LEN];
        for (chunk, m) in out.chunks_exact_mut(4).zip(self.motor) {
            chunk.copy_from_slice(&m.to_le_bytes());
        }
        out
    }

    /// Parses a datagram; `None` unless it is exactly [`SERVO_PACKET_LEN`] bytes.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != SERVO_PACKET_LEN {
            return None;
        }
        let mut motor = [0.0f32; 4];
        for (m, chunk) in motor.iter_mut().zip(bytes.chunks_exact(4)) {
            *m = f32::from_le_bytes(chunk.try_into().ok()?);
        }
        Some(Self { motor })
    }
}

/// RC channels for the SITL.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RcPacket {
    /// Time, s.
    pub timestamp_s: f64,
    /// Channels, µs (unused ones at 1000 or whatever the receiver should see).
    pub channels_us: [u16; 16],
}

impl RcPacket {
    /// The datagram.
    pub fn to_bytes(&self) -> [u8; RC_PACKET_LEN] {
        let mut out = [0u8; RC_PACKET_LEN];
        out[..8].copy_from_slice(&self.timestamp_s.to_le_bytes());
        for (chunk, c) in out[8..].chunks_exact_mut(2).zip(self.channels_us) {
            chunk.copy_from_slice(&c.to_le_bytes());
        }
        out
    }

    /// Parses a datagram; `None` unless it is exactly [`RC_PACKET_LEN`] bytes.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != RC_PACKET_LEN {
            return None;
        }
        let timestamp_s = f64::from_le_bytes(bytes[..8].try_into().ok()?);
        let mut channels_us = [0u16; 16];
        for (c, chunk) in channels_us.iter_mut().zip(bytes[8..].chunks_exact(2)) {
            *c = u16::from_le_bytes([chunk[0], chunk[1]]);
        }
        Some(Self { timestamp_s, channels_us })
    }
}

/// How the SITL build reads the gyro's yaw axis.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GyroYaw {
    /// Betaflight's default (`-z`): FRD yaw rate.
    #[default]
    Legacy,
    /// Builds with `ENABLE_GAZEBO_BRIDGE` (`+z`): the FRD yaw rate negated.
    GazeboBridge,
}

/// What the position field holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PositionField {
    /// North, east, down from the start, m (the SITL without virtual GPS).
    NedMetres,
    /// Longitude, latitude (degrees) and altitude (m) about an origin (virtual GPS builds, the
    /// default with `USE_GPS`): flat-earth offsets of the world position.
    Geodetic {
        /// Latitude of the world origin, degrees.
        lat_deg: f64,
        /// Longitude of the world origin, degrees.
        lon_deg: f64,
        /// Altitude of the world origin (ground), m.
        alt_m: f64,
    },
}

/// The conventions of one SITL build (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Conventions {
    /// The gyro's yaw axis.
    pub gyro_yaw: GyroYaw,
    /// The position field.
    pub position: PositionField,
}

impl Default for Conventions {
    /// Betaflight's default build: legacy yaw, virtual GPS at 47.3977° N, 8.5456° E, 488 m.
    fn default() -> Self {
        Self {
            gyro_yaw: GyroYaw::Legacy,
            position: PositionField::Geodetic { lat_deg: 47.3977, lon_deg: 8.5456, alt_m: 488.0 },
        }
    }
}

/// Mean earth radius of the flat-earth position offsets, m.
const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// International standard atmosphere: static pressure at `altitude_m`, Pa.
pub fn isa_pressure_pa(altitude_m: f64) -> f64 {
    101_325.0 * (1.0 - 2.25577e-5 * altitude_m).powf(5.25588)
}

impl Conventions {
    /// The packet of `state` at `timestamp_s` with world acceleration `accel_world_mps2` (for the
    /// accelerometer) under gravity `gravity_mps2`; `start_world_m` is the NED origin.
    pub fn fdm(
        &self,
        state: &QuadState<f64>,
        accel_world_mps2: Vec3<f64>,
        gravity_mps2: f64,
        start_world_m: Vec3<f64>,
        timestamp_s: f64,
    ) -> FdmPacket {
        let w = state.omega_body_rad_s;
        let yaw = match self.gyro_yaw {
            GyroYaw::Legacy => -w.z,
            GyroYaw::GazeboBridge => w.z,
        };
        let specific_force = state.att_world_body.rotate_inv(accel_world_mps2 + Vec3::new(0.0, 0.0, gravity_mps2));
        let q = state.att_world_body;
        let (p, v) = (state.pos_world_m, state.vel_world_mps);
        let position = match self.position {
            PositionField::NedMetres => {
                let d = p - start_world_m;
                [d.x, -d.y, -d.z]
            }
            PositionField::Geodetic { lat_deg, lon_deg, alt_m } => {
                let north_deg = (p.x / EARTH_RADIUS_M).to_degrees();
                let east_deg = (-p.y / (EARTH_RADIUS_M * lat_deg.to_radians().cos())).to_degrees();
                [lon_deg + east_deg, lat_deg + north_deg, alt_m + p.z]
            }
        };
        let altitude_m = match self.position {
            PositionField::Geodetic { alt_m, .. } => alt_m + p.z,
            PositionField::NedMetres => p.z,
        };
        FdmPacket {
            timestamp_s,
            gyro_rad_s: [w.x, -w.y, yaw],
            accel_mps2: [specific_force.x, -specific_force.y, -specific_force.z],
            quat_wxyz: [q.w, q.x, q.y, q.z],
            velocity_mps: [-v.y, v.x, v.z],
            position,
            pressure_pa: isa_pressure_pa(altitude_m),
        }
    }

    /// Body rates (FLU, rad/s) and attitude as a flight controller reads them from `pkt`.
    pub fn rates_and_attitude(&self, pkt: &FdmPacket) -> (Vec3<f64>, Quat<f64>) {
        let [x, y, z] = pkt.gyro_rad_s;
        let yaw = match self.gyro_yaw {
            GyroYaw::Legacy => -z,
            GyroYaw::GazeboBridge => z,
        };
        let [qw, qx, qy, qz] = pkt.quat_wxyz;
        (Vec3::new(x, -y, yaw), Quat::new(qw, qx, qy, qz))
    }

    /// The accelerometer reading in g, as Betaflight scales it (its axes: the packet's negated).
    pub fn accel_g(pkt: &FdmPacket) -> [f64; 3] {
        pkt.accel_mps2.map(|a| -a / G_STD_MPS2)
    }
}

/// Which of our rotors each Betaflight motor drives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MotorOrder {
    /// `rotor[k]`: our rotor index of Betaflight motor `k + 1`.
    pub rotor: [usize; 4],
    /// Whether every rotor spins opposite to Betaflight's default (props in: motor 1 clockwise); the
    /// SITL then needs `set yaw_motors_reversed = ON`.
    pub reversed: bool,
}

impl MotorOrder {
    /// The order of `model`'s quad-X layout; an error names what does not fit.
    pub fn of(model: &QuadModel) -> Result<Self, String> {
        let (xy, cw) = model.rotor_layout();
        // Betaflight motors 1–4: rear right, front right, rear left, front left; 1 and 4 clockwise.
        let quadrants = [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)];
        let mut rotor = [0usize; 4];
        for (k, (sx, sy)) in quadrants.into_iter().enumerate() {
            let found = (0..4).filter(|&i| xy[i][0].signum() == sx && xy[i][1].signum() == sy).collect::<Vec<_>>();
            match found[..] {
                [i] => rotor[k] = i,
                _ => return Err(format!("rotor layout {xy:?} is not a quad X with one rotor per quadrant")),
            }
        }
        let spins = rotor.map(|i| cw[i] > 0.0);
        let reversed = match spins {
            [true, false, false, true] => false,
            [false, true, true, false] => true,
            _ => return Err(format!("rotor spins {cw:?} do not alternate as a quad X's")),
        };
        Ok(Self { rotor, reversed })
    }

    /// Our rotors' speed setpoints, rad/s, of the outputs `servo` (each clamped to [0, 1]) for rotors
    /// spanning `omega_range_rad_s`.
    pub fn rotor_setpoints(&self, servo: &ServoPacket, (lo, hi): (f64, f64)) -> [f64; 4] {
        let mut omega = [lo; 4];
        for (k, &u) in servo.motor.iter().enumerate() {
            let u = if u.is_finite() { f64::from(u).clamp(0.0, 1.0) } else { 0.0 };
            omega[self.rotor[k]] = lo + u * (hi - lo);
        }
        omega
    }

    /// The outputs that command our rotor setpoints `omega_rad_s` (the inverse of
    /// [`MotorOrder::rotor_setpoints`]).
    pub fn servo_of(&self, omega_rad_s: [f64; 4], (lo, hi): (f64, f64)) -> ServoPacket {
        ServoPacket { motor: self.rotor.map(|i| ((omega_rad_s[i] - lo) / (hi - lo)).clamp(0.0, 1.0) as f32) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_sim::{EnvModel, SimConfig};

    #[test]
    fn packets_have_betaflights_sizes_and_round_trip() {
        let fdm = FdmPacket {
            timestamp_s: 1.5,
            gyro_rad_s: [0.1, -0.2, 0.3],
            accel_mps2: [0.0, 0.5, -9.8],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            velocity_mps: [1.0, 2.0, 3.0],
            position: [8.5, 47.4, 490.0],
            pressure_pa: 95_000.0,
        };
        let bytes = fdm.to_bytes();
        assert_eq!(bytes.len(), 144);
        // The accelerometer's z is the 7th double (offset 48): a C struct of 18 doubles, no padding.
        assert_eq!(f64::from_le_bytes(bytes[48..56].try_into().unwrap()), -9.8);
        assert_eq!(FdmPacket::from_bytes(&bytes), Some(fdm));
        assert_eq!(FdmPacket::from_bytes(&bytes[..143]), None);
        let servo = ServoPacket { motor: [0.0, 0.25, 0.5, 1.0] };
        assert_eq!(servo.to_bytes()[4..8], 0.25f32.to_le_bytes());
        assert_eq!(ServoPacket::from_bytes(&servo.to_bytes()), Some(servo));
        let mut channels_us = [1000u16; 16];
        channels_us[2] = 1234;
        let rc = RcPacket { timestamp_s: 2.0, channels_us };
        let rb = rc.to_bytes();
        assert_eq!((rb.len(), u16::from_le_bytes([rb[12], rb[13]])), (40, 1234));
        assert_eq!(RcPacket::from_bytes(&rb), Some(rc));
    }

    #[test]
    fn a_hovering_vehicle_reads_one_g_up_and_its_rates_in_betaflights_axes() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let mut s = model.quad.hover_state([10.0, 20.0, 2.0], 0.0);
        // Rolling right (FLU +x), pitching nose down (FLU +y), yawing left (FLU +z).
        s.omega_body_rad_s = Vec3::new(0.1, 0.2, 0.3);
        let conv = Conventions::default();
        let pkt = conv.fdm(&s, Vec3::default(), 9.81, Vec3::new(10.0, 20.0, 2.0), 0.0);
        // Betaflight negates the packet's y and z: its roll right, pitch down and yaw left are positive.
        assert_eq!(pkt.gyro_rad_s, [0.1, -0.2, -0.3]);
        let bf = [pkt.gyro_rad_s[0], -pkt.gyro_rad_s[1], -pkt.gyro_rad_s[2]];
        assert_eq!(bf, [0.1, 0.2, 0.3]);
        // At rest the IMU reads 1 g up: FRD (0, 0, −g); Betaflight's z (negated, in g) is +1.
        assert_eq!(pkt.accel_mps2, [0.0, 0.0, -9.81]);
        assert!((Conventions::accel_g(&pkt)[2] - 9.81 / 9.80665).abs() < 1e-12);
        assert_eq!(conv.rates_and_attitude(&pkt), (s.omega_body_rad_s, s.att_world_body));
        let ned = Conventions { position: PositionField::NedMetres, ..conv };
        let moved = QuadState { pos_world_m: Vec3::new(11.0, 22.0, 5.0), ..s };
        // 1 m along world x (north), 2 m along y (west), 3 m up.
        assert_eq!(ned.fdm(&moved, Vec3::default(), 9.81, Vec3::new(10.0, 20.0, 2.0), 0.0).position, [1.0, -2.0, -3.0]);
        let gazebo = Conventions { gyro_yaw: GyroYaw::GazeboBridge, ..conv };
        assert_eq!(gazebo.fdm(&s, Vec3::default(), 9.81, Vec3::default(), 0.0).gyro_rad_s[2], 0.3);
        assert!((isa_pressure_pa(0.0) - 101_325.0).abs() < 1e-9 && isa_pressure_pa(1000.0) < 90_000.0);
    }

    #[test]
    fn betaflight_motors_map_onto_the_platforms_rotors() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let order = MotorOrder::of(&model.quad).unwrap();
        // Our rotors: 0 front right, 1 rear left, 2 front left, 3 rear right; Betaflight's 1–4 are
        // rear right, front right, rear left, front left, with props in (motor 1 clockwise).
        assert_eq!(order, MotorOrder { rotor: [3, 0, 1, 2], reversed: false });
        let range = model.quad.omega_range_rad_s();
        let omega = [range.0 + 100.0, range.0 + 200.0, range.1, range.0];
        let servo = order.servo_of(omega, range);
        assert_eq!(servo.motor[0], 0.0, "Betaflight motor 1 is our rotor 3, at its minimum");
        let back = order.rotor_setpoints(&servo, range);
        for (a, b) in back.iter().zip(omega) {
            assert!((a - b).abs() < 1e-3, "{back:?} vs {omega:?}");
        }
        let nan = ServoPacket { motor: [f32::NAN, 2.0, -1.0, 0.5] };
        let w = order.rotor_setpoints(&nan, range);
        assert_eq!((w[3], w[0], w[1]), (range.0, range.1, range.0), "outputs clamped, NaN as off");
    }
}
