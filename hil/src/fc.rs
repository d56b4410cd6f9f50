//! A simulated Betaflight-style flight controller on the receiving end of `MSP_SET_RAW_RC`.
//!
//! - **RX:** the streaming MSP decoder of `evpilot-core`; only well-formed `SET_RAW_RC` frames update
//!   the channels. No valid frame for `rx_loss_ms` (Betaflight: 150 ms) is signal loss.
//! - **Failsafe (Betaflight's two stages):** stage 1 holds level (angle mode, centred sticks) at
//!   `failsafe_throttle_us` for `failsafe_delay_ms`; stage 2 disarms. Fresh frames end stage 1.
//! - **Sticks → setpoints:** Betaflight's ACTUAL rates curve (`evpilot_core::rc::ActualRates`) with
//!   the yaw stick negated; in angle mode, a proportional self-level on roll and pitch.
//! - **Throttle → thrust:** the motor command `u` from the throttle channel and the thrust model of
//!   `evpilot_core::rc::ThrottleMap`.
//! - **Rate PID and mixer:** every dynamics substep, [`crate::rate_pid`] turns the period's rate
//!   setpoint and the gyro into rotor speeds for the simulator's motors (gains in [`FcConfig::pid`]);
//!   with the motors off (disarmed, or zero thrust and rates), its integral is cleared.

use evpilot_core::msp::{self, Decoder, MAX_RC_CHANNELS, MSP_SET_RAW_RC};
use evpilot_core::rc::{ActualRates, Channel, ThrottleMap, deflection_of_us};
use evpilot_sim::dynamics::{Ctbr, QuadModel, QuadState};
use evpilot_sim::math::Vec3;

use crate::rate_pid::{InnerLoop, MOTORS_OFF, RatePid, RatePidGains};

/// Parameters of the simulated flight controller.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FcConfig {
    /// Rate profile.
    pub rates: ActualRates,
    /// Thrust model of throttle.
    pub throttle: ThrottleMap,
    /// Raw channel order of the receiver.
    pub order: [Channel; 8],
    /// Signal loss after this long without a valid frame, ms.
    pub rx_loss_ms: u32,
    /// Duration of failsafe stage 1, ms.
    pub failsafe_delay_ms: u32,
    /// Throttle during failsafe stage 1, µs.
    pub failsafe_throttle_us: u16,
    /// Self-level gain in angle mode, 1/s.
    pub level_gain_per_s: f64,
    /// The rate PID's gains.
    pub pid: RatePidGains,
}

/// Receiver and failsafe state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FcMode {
    /// No valid frame yet (disarmed).
    WaitingForRx,
    /// Flying from RC.
    Rc,
    /// Signal lost: level at failsafe throttle.
    FailsafeStage1,
    /// Signal lost for longer than the delay: disarmed, latched.
    FailsafeStage2,
}

/// The simulated flight controller.
pub struct SimulatedFc {
    cfg: FcConfig,
    decoder: Decoder<64>,
    channels: [u16; MAX_RC_CHANNELS],
    last_frame_ms: Option<u32>,
    mode: FcMode,
    stage1_since_ms: u32,
    rate: RatePid,
}

impl SimulatedFc {
    /// A flight controller waiting for its first frame.
    pub fn new(cfg: FcConfig) -> Self {
        Self {
            cfg,
            decoder: Decoder::new(),
            channels: [1500; MAX_RC_CHANNELS],
            last_frame_ms: None,
            mode: FcMode::WaitingForRx,
            stage1_since_ms: 0,
            rate: RatePid::new(cfg.pid),
        }
    }

    /// Current mode.
    pub fn mode(&self) -> FcMode {
        self.mode
    }

    /// Frames decoded and dropped so far.
    pub fn rx_stats(&self) -> msp::DecoderStats {
        self.decoder.stats()
    }

    /// Feeds bytes received at `now_ms`.
    pub fn receive(&mut self, bytes: &[u8], now_ms: u32) {
        for &b in bytes {
            if let Some(Ok(f)) = self.decoder.push(b)
                && f.command == MSP_SET_RAW_RC
                && msp::parse_raw_rc(f.payload, &mut self.channels).is_some()
            {
                self.last_frame_ms = Some(now_ms);
            }
        }
    }

    /// Takes a whole set of channels received at `now_ms` from a receiver that is not MSP (the SITL's
    /// `rc_packet`); channels past the FC's count are ignored.
    pub fn receive_channels(&mut self, channels_us: &[u16], now_ms: u32) {
        let n = channels_us.len().min(MAX_RC_CHANNELS);
        self.channels[..n].copy_from_slice(&channels_us[..n]);
        self.last_frame_ms = Some(now_ms);
    }

    fn channel(&self, which: Channel) -> u16 {
        self.cfg.order.iter().position(|&c| c == which).map_or(1500, |i| self.channels[i])
    }

    /// The command the flight controller applies from `now_ms` on to a vehicle in state `quad`: the
    /// setpoint its rate loop flies for the period ([`InnerLoop`]).
    pub fn update(&mut self, now_ms: u32, quad: &QuadState<f64>) -> Ctbr<f64> {
        let out = self.setpoint_at(now_ms, quad);
        self.rate.follow(&out);
        out
    }

    fn setpoint_at(&mut self, now_ms: u32, quad: &QuadState<f64>) -> Ctbr<f64> {
        let fresh = self.last_frame_ms.is_some_and(|t| now_ms.saturating_sub(t) <= self.cfg.rx_loss_ms);
        self.mode = match (self.mode, fresh) {
            (FcMode::WaitingForRx, true) | (FcMode::Rc, true) | (FcMode::FailsafeStage1, true) => FcMode::Rc,
            (FcMode::WaitingForRx, false) => FcMode::WaitingForRx,
            (FcMode::Rc, false) => {
                self.stage1_since_ms = now_ms;
                FcMode::FailsafeStage1
            }
            (FcMode::FailsafeStage1, false)
                if now_ms.wrapping_sub(self.stage1_since_ms) >= self.cfg.failsafe_delay_ms =>
            {
                FcMode::FailsafeStage2
            }
            (m, _) => m,
        };
        let high = |us: u16| us > 1700;
        match self.mode {
            FcMode::WaitingForRx | FcMode::FailsafeStage2 => MOTORS_OFF,
            FcMode::FailsafeStage1 => self.level(quad, self.cfg.failsafe_throttle_us),
            FcMode::Rc if !high(self.channel(Channel::Arm)) => MOTORS_OFF,
            FcMode::Rc if high(self.channel(Channel::Angle)) => self.level(quad, self.channel(Channel::Throttle)),
            FcMode::Rc => {
                let r = &self.cfg.rates;
                let deg = |axis: usize, us: u16| f64::from(r.rate_deg_s(axis, deflection_of_us(us))).to_radians();
                Ctbr {
                    thrust_mps2: self.thrust_mps2(self.channel(Channel::Throttle)),
                    rate_body_rad_s: Vec3::new(
                        deg(0, self.channel(Channel::Roll)),
                        deg(1, self.channel(Channel::Pitch)),
                        -deg(2, self.channel(Channel::Yaw)),
                    ),
                }
            }
        }
    }

    fn thrust_mps2(&self, throttle_us: u16) -> f64 {
        f64::from(self.cfg.throttle.thrust_mps2(throttle_us))
    }

    /// Angle mode with centred sticks: body rates that rotate the thrust axis back to vertical.
    fn level(&self, quad: &QuadState<f64>, throttle_us: u16) -> Ctbr<f64> {
        let up_body = quad.att_world_body.rotate_inv(Vec3::new(0.0, 0.0, 1.0));
        // Rotation taking body z to world up, as a rate: ω = k · (z_b × up_b).
        let err = Vec3::new(0.0, 0.0, 1.0).cross(up_body);
        let k = self.cfg.level_gain_per_s;
        Ctbr { thrust_mps2: self.thrust_mps2(throttle_us), rate_body_rad_s: Vec3::new(k * err.x, k * err.y, 0.0) }
    }
}

impl InnerLoop for SimulatedFc {
    fn rotors_rad_s(&mut self, model: &QuadModel, cmd: &Ctbr<f64>, quad: &QuadState<f64>) -> [f64; 4] {
        self.rate.rotors_rad_s(model, cmd, quad, model.substep_s)
    }
}
