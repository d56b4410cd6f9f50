//! The simulated flight controllers' parameters: the run config's `[fc]` section ([`FcSettings`],
//! every field optional), checked with errors that name the field, and resolved against the platform
//! into the MSP FC's [`FcConfig`] with the companion's matching [`RcMapper`], and the MAVLink FC's
//! [`MavFcConfig`].

use evpilot_core::rc::{ActualRates, RcMapper, ThrottleMap};
use evpilot_sim::EnvModel;
use serde::{Deserialize, Serialize};

use crate::HilError;
use crate::fc::FcConfig;
use crate::mav_fc::MavFcConfig;
use crate::rate_pid::RatePidGains;

/// The `[fc]` section: the Betaflight-style FC (MSP) and the PX4-style FC (MAVLink) of the SIL loops.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FcSettings {
    /// Betaflight ACTUAL rates, center sensitivity per axis (roll, pitch, yaw), °/s.
    pub rates_center_deg_s: [f32; 3],
    /// ACTUAL rates at full stick, °/s (≥ center).
    pub rates_max_deg_s: [f32; 3],
    /// ACTUAL rates expo, in [0, 1].
    pub rates_expo: [f32; 3],
    /// Throttle at zero motor command, µs.
    pub throttle_min_us: u16,
    /// Throttle at full motor command, µs.
    pub throttle_max_us: u16,
    /// Quadratic share of the throttle → thrust model, in [0, 1].
    pub throttle_quadratic: f32,
    /// Signal loss after this long without a valid frame, ms (Betaflight: 150).
    pub rx_loss_ms: u32,
    /// Failsafe stage 1 (level) before stage 2 (disarm), ms.
    pub failsafe_delay_ms: u32,
    /// Stage 1's thrust as a fraction of hover thrust.
    pub failsafe_hover_fraction: f64,
    /// Self-level gain (angle mode, stage 1, MAVLink attitude setpoints), 1/s.
    pub level_gain_per_s: f64,
    /// Rate PID proportional gain per axis, 1/s (absent: the simulator's low-level rate gain).
    pub pid_p_per_s: Option<[f64; 3]>,
    /// Rate PID integral gain per axis, 1/s².
    pub pid_i_per_s2: [f64; 3],
    /// Rate PID derivative gain (on the gyro) per axis.
    pub pid_d: [f64; 3],
    /// Largest angular acceleration the integral may command, rad/s².
    pub pid_i_limit_rad_s2: f64,
    /// MAVLink FC: setpoints missing this long is offboard loss, ms (PX4 `COM_OF_LOSS_T`).
    pub offboard_loss_ms: u32,
    /// MAVLink FC: landing thrust after offboard loss, as a fraction of hover thrust.
    pub land_hover_fraction: f64,
}

impl Default for FcSettings {
    /// Linear ACTUAL rates at 670 °/s, throttle 1050–2000 µs linear in thrust, Betaflight's 150 ms
    /// signal loss and a 1.5 s stage 1 at 90 % of hover thrust, the simulator's rate loop, PX4's 1 s
    /// offboard loss and landing at 90 % of hover thrust.
    fn default() -> Self {
        Self {
            rates_center_deg_s: [670.0; 3],
            rates_max_deg_s: [670.0; 3],
            rates_expo: [0.0; 3],
            throttle_min_us: 1050,
            throttle_max_us: 2000,
            throttle_quadratic: 0.0,
            rx_loss_ms: 150,
            failsafe_delay_ms: 1500,
            failsafe_hover_fraction: 0.9,
            level_gain_per_s: 6.0,
            pid_p_per_s: None,
            pid_i_per_s2: [0.0; 3],
            pid_d: [0.0; 3],
            pid_i_limit_rad_s2: 50.0,
            offboard_loss_ms: 1000,
            land_hover_fraction: 0.9,
        }
    }
}

impl FcSettings {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), HilError> {
        let bad = |field: &str, want: &str| Err(HilError::Config(format!("fc.{field} must be {want}")));
        for axis in 0..3 {
            let (c, m, e) = (self.rates_center_deg_s[axis], self.rates_max_deg_s[axis], self.rates_expo[axis]);
            if !(c > 0.0 && c.is_finite()) {
                return bad("rates_center_deg_s", "finite and > 0");
            }
            if !(m >= c && m.is_finite()) {
                return bad("rates_max_deg_s", "finite and ≥ rates_center_deg_s");
            }
            if !(0.0..=1.0).contains(&e) {
                return bad("rates_expo", "in [0, 1]");
            }
        }
        if !(1000..=2000).contains(&self.throttle_min_us) || self.throttle_min_us >= self.throttle_max_us {
            return bad("throttle_min_us", "in [1000, throttle_max_us)");
        }
        if self.throttle_max_us > 2000 {
            return bad("throttle_max_us", "≤ 2000");
        }
        if !(0.0..=1.0).contains(&self.throttle_quadratic) {
            return bad("throttle_quadratic", "in [0, 1]");
        }
        for (field, v) in [("rx_loss_ms", self.rx_loss_ms), ("offboard_loss_ms", self.offboard_loss_ms)] {
            if v == 0 {
                return bad(field, "> 0");
            }
        }
        for (field, v) in [
            ("failsafe_hover_fraction", self.failsafe_hover_fraction),
            ("land_hover_fraction", self.land_hover_fraction),
        ] {
            if !(v > 0.0 && v <= 2.0) {
                return bad(field, "in (0, 2]");
            }
        }
        let gains_ok = |g: &[f64]| g.iter().all(|v| v.is_finite() && *v >= 0.0);
        if !(self.level_gain_per_s.is_finite() && self.level_gain_per_s >= 0.0) {
            return bad("level_gain_per_s", "finite and ≥ 0");
        }
        if self.pid_p_per_s.is_some_and(|p| !gains_ok(&p)) {
            return bad("pid_p_per_s", "finite and ≥ 0");
        }
        if !gains_ok(&self.pid_i_per_s2) {
            return bad("pid_i_per_s2", "finite and ≥ 0");
        }
        if !gains_ok(&self.pid_d) {
            return bad("pid_d", "finite and ≥ 0");
        }
        if !(self.pid_i_limit_rad_s2 > 0.0 && self.pid_i_limit_rad_s2.is_finite()) {
            return bad("pid_i_limit_rad_s2", "finite and > 0");
        }
        Ok(())
    }

    /// The rate PID's gains on `model`'s platform.
    fn pid(&self, model: &EnvModel) -> RatePidGains {
        RatePidGains {
            p_per_s: self.pid_p_per_s.unwrap_or_else(|| model.quad.rate_gain_per_s()),
            i_per_s2: self.pid_i_per_s2,
            d: self.pid_d,
            i_limit_rad_s2: self.pid_i_limit_rad_s2,
        }
    }

    /// The MSP FC on `model`'s platform, and the companion's matching mapper (AETR channel order,
    /// the same rates and throttle map).
    pub fn msp(&self, model: &EnvModel) -> (FcConfig, RcMapper) {
        let q = &model.quad;
        let throttle = ThrottleMap {
            mass_kg: q.mass_kg as f32,
            thrust_max_total_n: (4.0 * q.thrust_max_n()) as f32,
            quadratic: self.throttle_quadratic,
            min_us: self.throttle_min_us,
            max_us: self.throttle_max_us,
        };
        let rates = ActualRates {
            center_deg_s: self.rates_center_deg_s,
            max_deg_s: self.rates_max_deg_s,
            expo: self.rates_expo,
        };
        let mapper = RcMapper::aetr(rates, throttle);
        let hover_fraction = q.mass_kg * q.gravity_mps2 / (4.0 * q.thrust_max_n());
        let (lo, hi) = (f64::from(self.throttle_min_us), f64::from(self.throttle_max_us));
        let cfg = FcConfig {
            rates,
            throttle,
            order: mapper.order,
            rx_loss_ms: self.rx_loss_ms,
            failsafe_delay_ms: self.failsafe_delay_ms,
            failsafe_throttle_us: (lo + (hi - lo) * self.failsafe_hover_fraction * hover_fraction).round() as u16,
            level_gain_per_s: self.level_gain_per_s,
            pid: self.pid(model),
        };
        (cfg, mapper)
    }

    /// The MAVLink FC on `model`'s platform: thrust normalised by the maximum collective thrust (as
    /// `evpilot_core::mav` sends it).
    pub fn mavlink(&self, model: &EnvModel) -> MavFcConfig {
        let q = &model.quad;
        MavFcConfig {
            companion_system: 1,
            thrust_max_mps2: f64::from(q.scaling.thrust_mean_mps2 + q.scaling.thrust_half_range_mps2),
            offboard_loss_ms: self.offboard_loss_ms,
            land_thrust_mps2: self.land_hover_fraction * q.gravity_mps2,
            level_gain_per_s: self.level_gain_per_s,
            pid: self.pid(model),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_sim::SimConfig;

    #[test]
    fn an_empty_section_is_the_default_and_bad_fields_are_named() {
        let s: FcSettings = toml::from_str("").unwrap();
        assert_eq!(s, FcSettings::default());
        s.validate().unwrap();
        let s: FcSettings = toml::from_str("rx_loss_ms = 300\npid_i_per_s2 = [10.0, 10.0, 5.0]").unwrap();
        assert_eq!((s.rx_loss_ms, s.pid_i_per_s2), (300, [10.0, 10.0, 5.0]));
        assert!(toml::from_str::<FcSettings>("rx_los_ms = 300").is_err(), "unknown fields are refused");
        for (text, field) in [
            ("rates_max_deg_s = [600.0, 670.0, 670.0]", "fc.rates_max_deg_s"),
            ("rates_expo = [0.0, 1.5, 0.0]", "fc.rates_expo"),
            ("throttle_min_us = 2000", "fc.throttle_min_us"),
            ("rx_loss_ms = 0", "fc.rx_loss_ms"),
            ("failsafe_hover_fraction = 0.0", "fc.failsafe_hover_fraction"),
            ("pid_d = [0.0, -0.1, 0.0]", "fc.pid_d"),
            ("pid_i_limit_rad_s2 = 0.0", "fc.pid_i_limit_rad_s2"),
        ] {
            let err = toml::from_str::<FcSettings>(text).unwrap().validate().unwrap_err().to_string();
            assert!(err.contains(field), "{text}: {err}");
        }
    }

    #[test]
    fn the_settings_reach_the_flight_controllers() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let s = FcSettings { rx_loss_ms: 300, pid_p_per_s: Some([1.0, 2.0, 3.0]), ..FcSettings::default() };
        let (msp, mapper) = s.msp(&model);
        assert_eq!((msp.rx_loss_ms, msp.pid.p_per_s), (300, [1.0, 2.0, 3.0]));
        assert_eq!((mapper.rates, mapper.throttle), (msp.rates, msp.throttle));
        assert_eq!(s.mavlink(&model).pid, msp.pid);
        // By default the rate PID is the simulator's controller.
        assert_eq!(FcSettings::default().msp(&model).0.pid, RatePidGains::of_simulator(&model.quad));
    }
}
