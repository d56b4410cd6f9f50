//! A simulated PX4-style flight controller in offboard mode on the receiving end of MAVLink 2.
//!
//! - **RX:** `evpilot-core`'s MAVLink decoder; only frames from the companion's system id count.
//!   `SET_ATTITUDE_TARGET` with the attitude ignored (`type_mask` 128) is a body-rate setpoint (FRD,
//!   converted to FLU) with thrust normalised by `thrust_max_mps2`; with the body rates ignored
//!   (`type_mask` 7) it is an attitude setpoint (NED quaternion). `COMMAND_LONG`
//!   `MAV_CMD_COMPONENT_ARM_DISARM` with param1 = 0 disarms (latched).
//! - **Offboard loss (PX4's `COM_OF_LOSS_T`):** no setpoint for `offboard_loss_ms` and the FC lands:
//!   level attitude at `land_thrust_mps2` (latched, as PX4's land failsafe).
//! - **Attitude setpoints:** body rates that turn the thrust axis onto the setpoint's (proportional,
//!   `level_gain_per_s`); yaw is held.
//! - **Rate controller and mixer:** every dynamics substep, [`crate::rate_pid`] turns the period's
//!   rate setpoint and the gyro into rotor speeds (gains in [`MavFcConfig::pid`]); with the motors off,
//!   its integral is cleared.

use evpilot_core::mav::{MavDecoder, MavMessage, MavStats};
use evpilot_sim::dynamics::{Ctbr, QuadModel, QuadState};
use evpilot_sim::math::{Quat, Vec3};

use crate::rate_pid::{InnerLoop, MOTORS_OFF, RatePid, RatePidGains};

/// `SET_ATTITUDE_TARGET.type_mask`: attitude ignored.
const MASK_ATTITUDE_IGNORE: u8 = 128;
/// `SET_ATTITUDE_TARGET.type_mask`: the three body rates ignored.
const MASK_RATES_IGNORE: u8 = 7;
/// `MAV_CMD_COMPONENT_ARM_DISARM`.
const ARM_DISARM: u32 = 400;

/// Parameters of the simulated MAVLink flight controller.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MavFcConfig {
    /// The companion's system id.
    pub companion_system: u32,
    /// Collective thrust at normalised thrust 1, m/s².
    pub thrust_max_mps2: f64,
    /// Setpoints missing this long is offboard loss, ms (PX4 `COM_OF_LOSS_T`).
    pub offboard_loss_ms: u32,
    /// Thrust while landing after offboard loss, m/s².
    pub land_thrust_mps2: f64,
    /// Attitude gain, 1/s.
    pub level_gain_per_s: f64,
    /// The rate controller's gains.
    pub pid: RatePidGains,
}

/// What the flight controller is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MavFcMode {
    /// No setpoint yet (motors off).
    WaitingForSetpoints,
    /// Flying the companion's setpoints.
    Offboard,
    /// Setpoints lost: landing (level, reduced thrust), latched.
    Land,
    /// Disarmed by command, latched.
    Disarmed,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum SetpointRx {
    Rates { rate_flu_rad_s: [f64; 3], thrust_mps2: f64 },
    Attitude { q_ned_wxyz: [f64; 4], thrust_mps2: f64 },
}

/// The simulated MAVLink flight controller.
pub struct SimulatedMavFc {
    cfg: MavFcConfig,
    decoder: MavDecoder,
    setpoint: Option<SetpointRx>,
    last_setpoint_ms: Option<u32>,
    disarm: bool,
    mode: MavFcMode,
    commands: u32,
    rate: RatePid,
}

impl SimulatedMavFc {
    /// A flight controller waiting for setpoints.
    pub fn new(cfg: MavFcConfig) -> Self {
        Self {
            cfg,
            decoder: MavDecoder::new(),
            setpoint: None,
            last_setpoint_ms: None,
            disarm: false,
            mode: MavFcMode::WaitingForSetpoints,
            commands: 0,
            rate: RatePid::new(cfg.pid),
        }
    }

    /// Setpoints and commands received so far (heartbeats and other messages not counted).
    pub fn commands_received(&self) -> u32 {
        self.commands
    }

    /// Current mode.
    pub fn mode(&self) -> MavFcMode {
        self.mode
    }

    /// Frames decoded and dropped so far.
    pub fn rx_stats(&self) -> MavStats {
        self.decoder.stats()
    }

    /// Feeds bytes received at `now_ms`.
    pub fn receive(&mut self, bytes: &[u8], now_ms: u32) {
        for &b in bytes {
            let Some(Ok(rx)) = self.decoder.push(b) else { continue };
            if rx.system_id != self.cfg.companion_system {
                continue;
            }
            match rx.message {
                MavMessage::SET_ATTITUDE_TARGET(m) => {
                    let thrust_mps2 = f64::from(m.thrust.clamp(0.0, 1.0)) * self.cfg.thrust_max_mps2;
                    let sp = match m.type_mask.bits() {
                        MASK_ATTITUDE_IGNORE => SetpointRx::Rates {
                            rate_flu_rad_s: [m.body_roll_rate, -m.body_pitch_rate, -m.body_yaw_rate].map(f64::from),
                            thrust_mps2,
                        },
                        MASK_RATES_IGNORE => SetpointRx::Attitude { q_ned_wxyz: m.q.map(f64::from), thrust_mps2 },
                        _ => continue,
                    };
                    self.setpoint = Some(sp);
                    self.last_setpoint_ms = Some(now_ms);
                    self.commands += 1;
                }
                MavMessage::COMMAND_LONG(c) if c.command as u32 == ARM_DISARM && c.param1 == 0.0 => {
                    self.disarm = true;
                    self.commands += 1;
                }
                _ => {}
            }
        }
    }

    /// Body rates that turn the body's thrust axis onto `z_des_world` at the configured gain.
    fn align(&self, quad: &QuadState<f64>, z_des_world: Vec3<f64>) -> Vec3<f64> {
        let z_des_body = quad.att_world_body.rotate_inv(z_des_world);
        let err = Vec3::new(0.0, 0.0, 1.0).cross(z_des_body);
        let k = self.cfg.level_gain_per_s;
        Vec3::new(k * err.x, k * err.y, 0.0)
    }

    /// The command the flight controller applies at `now_ms` to a vehicle in state `quad`.
    pub fn update(&mut self, now_ms: u32, quad: &QuadState<f64>) -> Ctbr<f64> {
        let out = self.setpoint_at(now_ms, quad);
        self.rate.follow(&out);
        out
    }

    fn setpoint_at(&mut self, now_ms: u32, quad: &QuadState<f64>) -> Ctbr<f64> {
        let fresh = self.last_setpoint_ms.is_some_and(|t| now_ms.saturating_sub(t) <= self.cfg.offboard_loss_ms);
        self.mode = match self.mode {
            _ if self.disarm => MavFcMode::Disarmed,
            MavFcMode::WaitingForSetpoints if fresh => MavFcMode::Offboard,
            MavFcMode::Offboard if !fresh => MavFcMode::Land,
            m => m,
        };
        let up = Vec3::new(0.0, 0.0, 1.0);
        match (self.mode, self.setpoint) {
            (MavFcMode::WaitingForSetpoints | MavFcMode::Disarmed, _) | (MavFcMode::Offboard, None) => MOTORS_OFF,
            (MavFcMode::Land, _) => {
                Ctbr { thrust_mps2: self.cfg.land_thrust_mps2, rate_body_rad_s: self.align(quad, up) }
            }
            (MavFcMode::Offboard, Some(SetpointRx::Rates { rate_flu_rad_s: [x, y, z], thrust_mps2 })) => {
                Ctbr { thrust_mps2, rate_body_rad_s: Vec3::new(x, y, z) }
            }
            (MavFcMode::Offboard, Some(SetpointRx::Attitude { q_ned_wxyz: [w, x, y, z], thrust_mps2 })) => {
                // NED/FRD → world/FLU: F R F with F = diag(1, −1, −1) is the quaternion (w, x, −y, −z).
                let q_world = Quat::new(w, x, -y, -z).normalized();
                Ctbr { thrust_mps2, rate_body_rad_s: self.align(quad, q_world.rotate(up)) }
            }
        }
    }
}

impl InnerLoop for SimulatedMavFc {
    fn rotors_rad_s(&mut self, model: &QuadModel, cmd: &Ctbr<f64>, quad: &QuadState<f64>) -> [f64; 4] {
        self.rate.rotors_rad_s(model, cmd, quad, model.substep_s)
    }
}
