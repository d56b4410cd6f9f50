//! The flight controller's inner loop, run once per dynamics substep (its PID loop rate): a body-rate
//! PID on the gyro, then the platform's mixer and motor map ([`QuadModel::mix_rad_s`]), whose rotor
//! speeds go to the ESCs (the simulator's motor lag).
//!
//! Per axis, the commanded angular acceleration is `P·e + I·∫e dt − D·dω/dt`, with `e` the rate
//! setpoint minus the gyro rate (Betaflight's form: D on the measurement, so a setpoint step does not
//! kick it; the integral clamped to `±i_limit_rad_s2 / I`). The mixer turns it into torque with the
//! vehicle's inertia and compensates the gyroscopic torque. With `I = D = 0` and `P` the simulator's
//! rate gain (the default), it is the simulator's own low-level controller, so a policy flies
//! through the FC as it was trained.

use evpilot_sim::dynamics::{Ctbr, QuadModel, QuadState};
use evpilot_sim::math::Vec3;

/// A flight controller's inner loop between its control-period updates.
pub trait InnerLoop {
    /// The rotor speed setpoints, rad/s, that fly the setpoint `cmd` over the substep of `model` that
    /// starts in `quad`.
    fn rotors_rad_s(&mut self, model: &QuadModel, cmd: &Ctbr<f64>, quad: &QuadState<f64>) -> [f64; 4];
}

/// Gains of the rate PID, per axis (roll, pitch, yaw; body frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RatePidGains {
    /// Proportional gain, (rad/s²) per (rad/s) of rate error: 1/s.
    pub p_per_s: [f64; 3],
    /// Integral gain, (rad/s²) per (rad) of integrated rate error: 1/s².
    pub i_per_s2: [f64; 3],
    /// Derivative gain on the gyro, (rad/s²) per (rad/s²): dimensionless.
    pub d: [f64; 3],
    /// The largest angular acceleration the integral term may command, rad/s².
    pub i_limit_rad_s2: f64,
}

impl RatePidGains {
    /// The simulator's own low-level controller: `P` its rate gain, no `I`, no `D`.
    pub fn of_simulator(model: &QuadModel) -> Self {
        Self { p_per_s: model.rate_gain_per_s(), i_per_s2: [0.0; 3], d: [0.0; 3], i_limit_rad_s2: 50.0 }
    }
}

/// A flight controller's output with the motors off (disarmed, or zero thrust and rates).
pub const MOTORS_OFF: Ctbr<f64> = Ctbr { thrust_mps2: 0.0, rate_body_rad_s: Vec3 { x: 0.0, y: 0.0, z: 0.0 } };

/// The rate PID's state between substeps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RatePid {
    gains: RatePidGains,
    /// `∫e dt` per axis, rad.
    integral_rad: [f64; 3],
    /// The gyro rate of the previous substep, rad/s.
    prev_gyro_rad_s: Option<[f64; 3]>,
    /// The motors are off: nothing is integrated or remembered.
    idle: bool,
}

impl RatePid {
    /// A PID with `gains`, at rest.
    pub fn new(gains: RatePidGains) -> Self {
        Self { gains, integral_rad: [0.0; 3], prev_gyro_rad_s: None, idle: false }
    }

    /// Takes the FC's output `out` for the coming period: with the motors off ([`MOTORS_OFF`]) the
    /// PID stays at rest (no integral, no derivative history) until they run again.
    pub fn follow(&mut self, out: &Ctbr<f64>) {
        self.idle = *out == MOTORS_OFF;
        if self.idle {
            self.reset();
        }
    }

    fn reset(&mut self) {
        self.integral_rad = [0.0; 3];
        self.prev_gyro_rad_s = None;
    }

    /// The rotor speed setpoints, rad/s, for the setpoint `cmd` over one substep of `dt_s` that starts
    /// in `quad`; terms with a zero gain are left out.
    pub fn rotors_rad_s(&mut self, model: &QuadModel, cmd: &Ctbr<f64>, quad: &QuadState<f64>, dt_s: f64) -> [f64; 4] {
        let g = &self.gains;
        let rate = cmd.rate_body_rad_s;
        let gyro = quad.omega_body_rad_s;
        let (setpoint, measured) = ([rate.x, rate.y, rate.z], [gyro.x, gyro.y, gyro.z]);
        let mut alpha = [0.0; 3];
        for axis in 0..3 {
            let e = setpoint[axis] - measured[axis];
            alpha[axis] = g.p_per_s[axis] * e;
            if g.i_per_s2[axis] != 0.0 {
                let limit_rad = g.i_limit_rad_s2 / g.i_per_s2[axis].abs();
                // `max`/`min` rather than `clamp`, which panics on a negative or NaN limit.
                self.integral_rad[axis] = (self.integral_rad[axis] + e * dt_s).max(-limit_rad).min(limit_rad);
                alpha[axis] += g.i_per_s2[axis] * self.integral_rad[axis];
            }
            if g.d[axis] != 0.0
                && let Some(prev) = self.prev_gyro_rad_s
            {
                alpha[axis] -= g.d[axis] * (measured[axis] - prev[axis]) / dt_s;
            }
        }
        self.prev_gyro_rad_s = Some(measured);
        if self.idle {
            self.reset();
        }
        model.mix_rad_s(quad, cmd.thrust_mps2, Vec3::new(alpha[0], alpha[1], alpha[2]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_sim::SimConfig;
    use evpilot_sim::env::EnvModel;

    fn model() -> EnvModel {
        EnvModel::new(SimConfig::default()).unwrap()
    }

    /// Flies `substeps` substeps from hover with the PID on `cmd`; returns the body rates after each.
    fn fly(m: &QuadModel, gains: RatePidGains, cmd: &Ctbr<f64>, substeps: usize) -> Vec<Vec3<f64>> {
        let mut pid = RatePid::new(gains);
        let mut q = m.hover_state([0.0, 0.0, 50.0], 0.0);
        (0..substeps)
            .map(|_| {
                let omega = pid.rotors_rad_s(m, cmd, &q, m.substep_s);
                m.substep_rotors(&mut q, omega);
                q.omega_body_rad_s
            })
            .collect()
    }

    #[test]
    fn with_the_default_gains_it_is_the_simulators_controller() {
        let env = model();
        let m = &env.quad;
        let cmd = Ctbr { thrust_mps2: 11.0, rate_body_rad_s: Vec3::new(1.5, -0.7, 0.4) };
        let mut pid = RatePid::new(RatePidGains::of_simulator(m));
        let (mut a, mut b) = (m.hover_state([0.0, 0.0, 50.0], 0.3), m.hover_state([0.0, 0.0, 50.0], 0.3));
        for _ in 0..200 {
            let omega = pid.rotors_rad_s(m, &cmd, &a, m.substep_s);
            m.substep_rotors(&mut a, omega);
            m.substep(&mut b, &cmd);
            assert_eq!(a, b, "the same bits");
        }
    }

    #[test]
    fn the_integral_removes_the_lag_behind_a_ramp_and_stays_bounded() {
        let env = model();
        let m = &env.quad;
        // A yaw-rate ramp of 2 rad/s²: a P loop on this rate integrator lags it by about 2 / P.
        let p_only = RatePidGains { p_per_s: [5.0; 3], ..RatePidGains::of_simulator(m) };
        let with_i = RatePidGains { i_per_s2: [20.0; 3], ..p_only };
        let lag_after_2_s = |gains| {
            let mut pid = RatePid::new(gains);
            let mut q = m.hover_state([0.0, 0.0, 50.0], 0.0);
            let n = (2.0 / m.substep_s) as usize;
            for k in 0..n {
                let cmd =
                    Ctbr { thrust_mps2: 9.81, rate_body_rad_s: Vec3::new(0.0, 0.0, 2.0 * k as f64 * m.substep_s) };
                let omega = pid.rotors_rad_s(m, &cmd, &q, m.substep_s);
                m.substep_rotors(&mut q, omega);
            }
            2.0 * n as f64 * m.substep_s - q.omega_body_rad_s.z
        };
        let (lag_p, lag_pi) = (lag_after_2_s(p_only), lag_after_2_s(with_i));
        assert!(lag_p > 0.3 && lag_pi.abs() < 0.25 * lag_p, "yaw lag after 2 s: P {lag_p}, PI {lag_pi}");
        // A setpoint the vehicle cannot follow: the integral's command stops at its limit.
        let mut pid = RatePid::new(RatePidGains { i_limit_rad_s2: 3.0, ..with_i });
        let q = m.hover_state([0.0, 0.0, 50.0], 0.0);
        let huge = Ctbr { thrust_mps2: 9.81, rate_body_rad_s: Vec3::new(1e3, 0.0, 0.0) };
        for _ in 0..1000 {
            pid.rotors_rad_s(m, &huge, &q, m.substep_s);
        }
        assert!((pid.integral_rad[0] * 20.0 - 3.0).abs() < 1e-9, "{:?}", pid.integral_rad);
    }

    #[test]
    fn with_the_motors_off_nothing_winds_up() {
        let env = model();
        let m = &env.quad;
        let mut pid = RatePid::new(RatePidGains { i_per_s2: [20.0; 3], d: [0.1; 3], ..RatePidGains::of_simulator(m) });
        let q = m.hover_state([0.0, 0.0, 50.0], 0.0);
        let mut tilted = q;
        tilted.omega_body_rad_s = Vec3::new(1.0, 0.0, 0.0);
        pid.follow(&MOTORS_OFF);
        for s in [&q, &tilted, &q] {
            pid.rotors_rad_s(m, &MOTORS_OFF, s, m.substep_s);
        }
        assert_eq!((pid.integral_rad, pid.prev_gyro_rad_s), ([0.0; 3], None), "at rest after a period off");
        let fly = Ctbr { thrust_mps2: 9.81, rate_body_rad_s: Vec3::new(0.5, 0.0, 0.0) };
        pid.follow(&fly);
        pid.rotors_rad_s(m, &fly, &q, m.substep_s);
        assert!(pid.integral_rad[0] > 0.0 && pid.prev_gyro_rad_s.is_some(), "armed again, it integrates");
    }

    #[test]
    fn the_derivative_acts_on_the_gyro_not_on_setpoint_steps() {
        let env = model();
        let m = &env.quad;
        let gains = RatePidGains { d: [0.05; 3], ..RatePidGains::of_simulator(m) };
        let q = m.hover_state([0.0, 0.0, 50.0], 0.0);
        // At rest, a setpoint step gives the same rotors with and without D (the gyro has not moved).
        let step = Ctbr { thrust_mps2: 9.81, rate_body_rad_s: Vec3::new(3.0, 0.0, 0.0) };
        let (mut with_d, mut without) = (RatePid::new(gains), RatePid::new(RatePidGains::of_simulator(m)));
        let hover = Ctbr { thrust_mps2: 9.81, rate_body_rad_s: Vec3::default() };
        with_d.rotors_rad_s(m, &hover, &q, m.substep_s);
        assert_eq!(with_d.rotors_rad_s(m, &step, &q, m.substep_s), without.rotors_rad_s(m, &step, &q, m.substep_s));
        // D damps: a rate step overshoots less with it.
        let cmd = Ctbr { thrust_mps2: 9.81, rate_body_rad_s: Vec3::new(3.0, 0.0, 0.0) };
        let peak = |g| fly(m, g, &cmd, 200).iter().map(|w| w.x).fold(f64::MIN, f64::max);
        let stiff = RatePidGains { p_per_s: [60.0; 3], ..RatePidGains::of_simulator(m) };
        let damped = RatePidGains { d: [0.3; 3], ..stiff };
        assert!(peak(damped) < peak(stiff), "peaks {} vs {}", peak(damped), peak(stiff));
    }
}
